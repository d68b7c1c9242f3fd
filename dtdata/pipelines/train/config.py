"""The configuration of `dtdata train` (its own module, so the stages and the pipeline both import it).

Every default of `dtdata train` is declared here; the CLI restates the ones `--help` shows (it does not import
this module, which loads numpy and pyarrow) and tests/test_cli_defaults.py holds the two equal. Options the
learn side checks (model sizes,
learning rate, device) are validated by building its configs, and its ValueErrors come back as one ConfigError
naming the CLI option.
"""

from __future__ import annotations

import math
from dataclasses import KW_ONLY, asdict, dataclass, replace
from pathlib import Path
from typing import Any

from dtdata import rewards as R
from dtdata import schemas as S
from dtdata.engines import EngineOptions
from dtdata.errors import ConfigError, OptionError
from dtdata.quality import episodes as Q
from dtdata.quality.store import check_rank_by

DEFAULT_STEPS = 3000  # gradient steps when neither --steps nor --epochs is given


@dataclass(frozen=True)
class TrainPipelineConfig:
    inputs: tuple[Path, ...]  # one store folder, or robomimic HDF5 files
    out: Path  # the run folder
    _: KW_ONLY  # the options are keyword-only
    model: str = "dt"  # a key of dtdata.learn.baselines.MODELS
    context: int | None = None  # None: the model's default (DT 20, BC 1)
    head: str = "gmm"
    tokens: str = "stacked"
    size: str = "small"
    dropout: float = 0.1
    prev_action: bool | None = None  # None: the model's own (no model but bc-action takes the previous action)
    reward: str = S.DEFAULT_REWARD
    select: str | None = None  # a selection or filter key to train on (%BC)
    top: float | None = None  # make a top-X selection first (a fraction in (0, 1]) and train on it
    top_by: str = "trajectories"
    score: str | None = None  # --top ranks by this quality score (dtdata.quality.scores) instead of the return
    sources: tuple[str, ...] | None = None
    task: str | None = None
    store: Path | None = None  # where HDF5 inputs are converted to; None: RUN_DIR/store
    obs_keys: tuple[str, ...] = S.DEFAULT_OBS_KEYS
    steps: int | None = None  # gradient steps; None: from `epochs` if given, else DEFAULT_STEPS
    epochs: float | None = None  # training length in passes over the training steps: ceil(E * steps / batch)
    min_steps: int = 1  # bounds of the gradient steps --epochs gives
    max_steps: int | None = None
    batch_size: int = 64
    # above the DT reference's 1e-4 (tuned for 100k steps): measured best for runs of a few thousand steps
    lr: float = 5e-4
    warmup_steps: int = 100
    seed: int = 0
    device: str = "auto"
    rtg_scale: float | None = None  # None: 1 / the largest absolute training return
    eval_episodes: int = 50  # 0: do not evaluate
    eval_horizon: int | None = None
    eval_seed: int = 0  # evaluation episode i is played with env seed eval_seed + i
    workers: int = 1
    # batches mixed from several sources at fixed ratios (pipelines/train/mixing_data.py): ((name, ratio), ...)
    mix: tuple[tuple[str, float], ...] | None = None
    priority: str | None = None  # an episodes or steps column the windows are drawn by (PER, p^alpha)
    alpha: float = 0.6  # the importance weights (beta) are not applied to a DT's or BC's loss
    prompt: int = 0  # Prompt-DT: steps of a demonstration prepended to every window (0: none)
    prompt_from: str | None = None  # where prompts come from (a --mix source name); None: the training data

    def __post_init__(self) -> None:
        object.__setattr__(self, "inputs", tuple(Path(p) for p in self.inputs))
        object.__setattr__(self, "out", Path(self.out))
        if not self.inputs:
            raise ConfigError("give a store folder or robomimic HDF5 files to train on")
        if len(self.inputs) > 1 and any(p.is_dir() for p in self.inputs):
            raise ConfigError("give one store folder, or HDF5 files, not both")
        R.get(self.reward)
        if self.select is not None and self.top is not None:
            raise ConfigError("--select and --top both choose the episodes; give one")
        if self.top is not None and not 0 < self.top <= 1:
            raise ConfigError(f"--top must be in (0, 100%], got {self.top!r}")
        if self.score is not None:
            check_rank_by(self.score, self.top, "--score")
        if self.top_by not in Q.TOP_BY:
            raise ConfigError(f"--by must be one of {', '.join(Q.TOP_BY)}, got {self.top_by!r}")
        if self.sources is not None and not self.sources:
            raise ConfigError("--sources is empty")
        if not self.obs_keys:
            raise ConfigError("--obs-keys is empty")
        for name in ("eval_episodes",):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 0:
                raise ConfigError(f"--{name.replace('_', '-')} must be an integer >= 0, got {getattr(self, name)!r}")
        EngineOptions(workers=self.workers)  # relabel's and evaluation's local workers
        if self.eval_horizon is not None and self.eval_horizon < 1:
            raise ConfigError(f"--horizon must be >= 1, got {self.eval_horizon}")
        if self.steps is not None and self.epochs is not None:
            raise ConfigError("--steps and --epochs both set the training length; give one")
        if self.epochs is not None and not (isinstance(self.epochs, int | float) and math.isfinite(self.epochs)
                                            and self.epochs > 0):
            raise ConfigError(f"--epochs must be a number > 0, got {self.epochs!r}")
        if (self.min_steps != 1 or self.max_steps is not None) and self.epochs is None:
            raise ConfigError("--min-steps and --max-steps bound --epochs; give --epochs too")
        if not isinstance(self.min_steps, int) or self.min_steps < 1 or (
                self.max_steps is not None and (not isinstance(self.max_steps, int) or self.max_steps < self.min_steps)):
            raise ConfigError(f"need 1 <= --min-steps <= --max-steps, got {self.min_steps!r} and {self.max_steps!r}")
        if isinstance(self.eval_seed, bool) or not isinstance(self.eval_seed, int) or self.eval_seed < 0:
            raise ConfigError(f"--eval-seed must be an integer >= 0, got {self.eval_seed!r}")
        if self.rtg_scale is not None and not self.rtg_scale > 0:
            raise ConfigError(f"rtg_scale must be > 0, got {self.rtg_scale}")
        if self.mix is not None:
            object.__setattr__(self, "mix", tuple((str(n), float(r)) for n, r in self.mix))
            if abs(sum(r for _, r in self.mix) - 1.0) > 1e-6 or any(not r > 0 for _, r in self.mix):
                raise ConfigError(f"--mix: ratios must be > 0 and sum to 1, got {self.mix}")
        if not (math.isfinite(self.alpha) and self.alpha >= 0):
            raise ConfigError(f"--alpha must be >= 0, got {self.alpha}")
        if isinstance(self.prompt, bool) or not isinstance(self.prompt, int) or self.prompt < 0:
            raise ConfigError(f"--prompt must be an integer >= 0, got {self.prompt!r}")
        if self.prompt and self.model != "dt":
            raise ConfigError(f"--prompt conditions a DT on a demonstration; --model {self.model} takes none")
        if self.prompt_from is not None and not self.prompt:
            raise ConfigError("--prompt-from needs --prompt K (the prompt's steps)")
        if self.prompt and (self.mix is not None or self.priority is not None):
            raise ConfigError("--prompt cannot be combined with --mix or --priority yet")
        self.model_config(state_dim=1, act_dim=1)
        self.train_config()

    def model_config(self, state_dim: int, act_dim: int) -> Any:
        from dtdata.learn.baselines import MODELS, ModelOptions, build_model_config

        if self.model not in MODELS:
            raise ConfigError(f"--model must be one of {', '.join(MODELS)}, got {self.model!r}")
        try:
            options = ModelOptions(self.context, self.head, self.tokens, self.size, self.dropout, self.prev_action)
            config = build_model_config(self.model, state_dim, act_dim, options)
            return replace(config, prompt=self.prompt) if self.prompt else config
        except ValueError as exc:
            raise usage_error(exc) from None

    def gradient_steps(self, data_steps: int | None = None) -> int:
        """The training length: --steps, or --epochs passes over `data_steps` training steps (within
        --min-steps and --max-steps), or the default."""
        if self.steps is not None:
            return self.steps
        if self.epochs is not None and data_steps is not None:
            steps = max(self.min_steps, math.ceil(self.epochs * data_steps / self.batch_size))
            return steps if self.max_steps is None else min(steps, self.max_steps)
        return DEFAULT_STEPS

    def train_config(self, data_steps: int | None = None) -> Any:
        from dtdata.learn.trainer import TrainConfig

        steps = self.gradient_steps(data_steps)
        try:
            return TrainConfig(steps=steps, batch_size=self.batch_size, lr=self.lr,
                               warmup_steps=self.warmup_steps, seed=self.seed, device=self.device,
                               log_every=max(1, min(100, steps // 50)))
        except ValueError as exc:
            raise usage_error(exc) from None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(inputs=[str(p) for p in self.inputs], out=str(self.out),
                 store=None if self.store is None else str(self.store),
                 mix=None if self.mix is None else [list(m) for m in self.mix])
        if self.mix is None and self.priority is None:  # unmixed runs record what they always did (compare)
            for key in ("mix", "priority", "alpha"):
                d.pop(key)
        if not self.prompt:
            for key in ("prompt", "prompt_from"):
                d.pop(key)
        return d


#: the learn-side configs' fields `dtdata train` sets from an option of its own (an OptionError's `field`)
OPTION_FIELDS = ("context", "head", "tokens", "size", "dropout", "steps", "batch_size", "lr", "warmup_steps",
                 "device", "prompt")


def usage_error(exc: ValueError) -> ConfigError:
    """A learn-side config's refusal as one usage error, naming the `dtdata train` option when it is one."""
    if isinstance(exc, OptionError) and exc.field in OPTION_FIELDS:
        return ConfigError(exc.message, field="--" + exc.field.replace("_", "-"))
    return ConfigError(str(exc))
