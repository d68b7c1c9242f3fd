"""`dtdata train`: the one-shot pipeline convert -> relabel -> quality -> (select) -> train -> evaluate.

Given robomimic files, the store goes to RUN_DIR/store unless `store` names one; given a store, it is used as
it is. Finished stages are reused: a file already converted with the same name and size is not converted
again, a reward already relabelled is not recomputed, quality columns computed with the current reward
definition are kept, a `--top` selection with the same definition is not made again.

The run folder holds `run.json` (the config, the resolved model and training options, the data summary and
the env_args evaluation needs), `checkpoint.pt` and `metrics.parquet` (the trainer's, with the evaluation
added on the last step), then `eval.json` and `rollouts/` from `dtdata evaluate`.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from dtdata import quality as Q
from dtdata import rewards as R
from dtdata import schemas as S
from dtdata.errors import ConfigError, InputError
from dtdata.io.store import Store, write_json_atomic
from dtdata.pipelines._data import DEFAULT_OBS_KEYS, DataSpec, TrainingData, horizon_for
from dtdata.pipelines.evaluate import EVAL_FILE, ROLLOUTS_DIR, RUN_FILE, EvaluateResult

log = logging.getLogger(__name__)

CHECKPOINT = "checkpoint.pt"
METRICS = "metrics.parquet"
STORE_DIR = "store"
Progress = Callable[..., None]  # (description, done, total[, note])


@dataclass(frozen=True)
class TrainPipelineConfig:
    inputs: tuple[Path, ...]  # one store folder, or robomimic HDF5 files
    out: Path  # the run folder
    model: str = "dt"  # a key of dtdata.learn.baselines.MODELS
    context: int | None = None  # None: the model's default (DT 20, BC 1)
    head: str = "gmm"
    tokens: str = "stacked"
    size: str = "small"
    dropout: float = 0.1
    reward: str = "semi-sparse"
    select: str | None = None  # a selection or filter key to train on (%BC)
    top: float | None = None  # make a top-X selection first (a fraction in (0, 1]) and train on it
    top_by: str = "trajectories"
    score: str | None = None  # --top ranks by this quality score (dtdata.scores) instead of the return
    sources: tuple[str, ...] | None = None
    task: str | None = None
    store: Path | None = None  # where HDF5 inputs are converted to; None: RUN_DIR/store
    obs_keys: tuple[str, ...] = DEFAULT_OBS_KEYS
    steps: int = 3000
    batch_size: int = 64
    # above the DT reference's 1e-4 (tuned for 100k steps): measured best for runs of a few thousand steps
    lr: float = 5e-4
    warmup_steps: int = 100
    seed: int = 0
    device: str = "auto"
    rtg_scale: float | None = None  # None: 1 / the largest absolute training return
    eval_episodes: int = 50  # 0: do not evaluate
    eval_horizon: int | None = None
    workers: int = 1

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
            from dtdata.pipelines._scores import check_rank_by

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
        if not isinstance(self.workers, int) or self.workers < 1:
            raise ConfigError(f"--workers must be an integer >= 1, got {self.workers!r}")
        if self.eval_horizon is not None and self.eval_horizon < 1:
            raise ConfigError(f"--horizon must be >= 1, got {self.eval_horizon}")
        if self.rtg_scale is not None and not self.rtg_scale > 0:
            raise ConfigError(f"rtg_scale must be > 0, got {self.rtg_scale}")
        self.model_config(state_dim=1, act_dim=1)
        self.train_config()

    def model_config(self, state_dim: int, act_dim: int) -> Any:
        from dtdata.learn.baselines import MODELS, ModelOptions, build_model_config

        if self.model not in MODELS:
            raise ConfigError(f"--model must be one of {', '.join(MODELS)}, got {self.model!r}")
        try:
            options = ModelOptions(self.context, self.head, self.tokens, self.size, self.dropout)
            return build_model_config(self.model, state_dim, act_dim, options)
        except ValueError as exc:
            raise _usage_error(exc) from None

    def train_config(self) -> Any:
        from dtdata.learn.trainer import TrainConfig

        try:
            return TrainConfig(steps=self.steps, batch_size=self.batch_size, lr=self.lr,
                               warmup_steps=self.warmup_steps, seed=self.seed, device=self.device,
                               log_every=max(1, min(100, self.steps // 50)))
        except ValueError as exc:
            raise _usage_error(exc) from None

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d.update(inputs=[str(p) for p in self.inputs], out=str(self.out),
                 store=None if self.store is None else str(self.store))
        return d


#: learn-side option names (their ValueErrors start with one) -> the CLI option
_OPTIONS = {"context": "context", "head": "head", "tokens": "tokens", "size": "size", "dropout": "dropout",
            "steps": "steps", "batch_size": "batch-size", "lr": "lr", "warmup_steps": "warmup-steps",
            "device": "device"}


def _usage_error(exc: ValueError) -> ConfigError:
    message = str(exc)
    option = _OPTIONS.get(message.split(" ", 1)[0])
    return ConfigError(f"--{option}: {message}" if option else message)


@dataclass(frozen=True)
class StageSummary:
    stage: str
    status: str  # "done" or "reused"
    seconds: float
    detail: str = ""


@dataclass(frozen=True)
class TrainPipelineResult:
    run_dir: Path
    store: Path
    stages: list[StageSummary]
    data: dict[str, Any]
    train: dict[str, Any]
    evaluation: EvaluateResult | None = None
    selection: str | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "run_dir": str(self.run_dir), "store": str(self.store), "selection": self.selection,
            "stages": [asdict(s) for s in self.stages], "data": self.data, "train": self.train,
            "evaluation": None if self.evaluation is None else self.evaluation.to_dict(),
        }


@dataclass
class _Stages:
    done: list[StageSummary] = field(default_factory=list)

    @contextmanager
    def stage(self, name: str) -> Iterator[dict[str, str]]:
        """Times a stage; the body sets note["status"] to "reused" when it had nothing to do."""
        note = {"status": "done", "detail": ""}
        t0 = time.perf_counter()
        yield note
        self.done.append(StageSummary(name, note["status"], time.perf_counter() - t0, note["detail"]))
        log.info("stage %s: %s %s", name, note["status"], note["detail"])


def run(config: TrainPipelineConfig, progress: Progress | None = None) -> TrainPipelineResult:
    from dtdata.learn import distributed
    from dtdata.learn.trainer import resolve_device

    world = distributed.world_from_env()
    device = distributed.rank_device(resolve_device(config.device), world)
    stages = _Stages()
    run_dir = _check_run_dir(config.out)
    # Under torchrun only rank 0 prepares the store: the others join the process group first, which waits for
    # rank 0 to join after its stages, and then find every stage done (each is reused, not redone).
    follower = world.distributed and not world.is_main
    with distributed.process_group(device) if follower else contextlib.nullcontext():
        store, task, select, files = _prepare(config, stages, progress)
        with distributed.process_group(device) if not follower else contextlib.nullcontext():
            with stages.stage("load") as note:
                data = _load(config, store, task, select, files)
                note["detail"] = f"{data.arrays.n_episodes} episodes, {data.arrays.states.shape[0]} steps"
            with stages.stage("train") as note:
                trained, resolved = _train(config, data, run_dir, progress)
                note["detail"] = f"{trained.steps} steps, loss {trained.final_loss:.4f}, {trained.device}"
    if follower:  # rank 0 writes the run folder and evaluates
        return TrainPipelineResult(run_dir, store.path, stages.done, data.summary(), {}, None, select)
    train_info = {"steps": trained.steps, "final_loss": trained.final_loss, "elapsed_s": trained.elapsed_s,
                  "device": trained.device, "n_params": trained.n_params, "target_return": trained.target_return}
    resolved.update(store=str(store.path), task=task, selection=select,
                    eval_horizon=config.eval_horizon or horizon_for(data.sources))
    _write_run(run_dir, config, resolved, data, train_info, stages)
    evaluation = None
    if config.eval_episodes > 0:
        with stages.stage("evaluate") as note:
            evaluation = _evaluate(config, run_dir, progress)
            note["detail"] = f"{evaluation.successes}/{evaluation.episodes} succeeded"
        _write_run(run_dir, config, resolved, data, train_info, stages)
    return TrainPipelineResult(run_dir, store.path, stages.done, data.summary(), train_info, evaluation, select)


def _prepare(config: TrainPipelineConfig, stages: _Stages, progress: Progress | None):
    """convert -> relabel -> quality -> select, each reused when already done."""
    from dtdata.pipelines import _stages

    store_path, files = _stages.store_stage(config, stages, progress)
    store = Store.open(store_path)
    task = config.task or store.only_task()
    store = _stages.relabel_stage(config, store, task, stages, progress)
    store = _stages.quality_stage(config, store, task, stages)
    select, store = _stages.select_stage(config, store, task, stages)
    return store, task, select, files


def _check_run_dir(out: Path) -> Path:
    """The run folder: new, or one that holds a run (or only its store), never another kind of folder."""
    if out.exists() and not out.is_dir():
        raise ConfigError(f"--out {out} exists and is not a folder")
    if out.is_dir() and (out / S.MANIFEST).exists():
        raise ConfigError(f"--out {out} is a dtdata store; give a run folder")
    known = {RUN_FILE, CHECKPOINT, METRICS, EVAL_FILE, ROLLOUTS_DIR, STORE_DIR}
    if out.is_dir() and not (out / RUN_FILE).exists():
        strangers = [p.name for p in out.iterdir() if p.name not in known and not p.name.startswith(".")]
        if strangers:
            raise ConfigError(f"--out {out} is not empty and not a run folder (it holds {strangers[0]})")
    return out


def _load(config: TrainPipelineConfig, store: Store, task: str, select: str | None,
          files: tuple[str, ...] | None) -> TrainingData:
    from dtdata.pipelines import _data

    spec = DataSpec(reward=config.reward, obs_keys=config.obs_keys, task=task, sources=config.sources,
                    select=select, source_files=files)
    return _data.load(store, spec)


def _train(config: TrainPipelineConfig, data: TrainingData, run_dir: Path,
           progress: Progress | None) -> tuple[Any, dict[str, Any]]:
    import numpy as np

    from dtdata.learn.trainer import train
    from dtdata.learn.windows import episode_returns

    run_dir.mkdir(parents=True, exist_ok=True)
    # a previous run's evaluation would describe the old checkpoint
    (run_dir / EVAL_FILE).unlink(missing_ok=True)
    shutil.rmtree(run_dir / ROLLOUTS_DIR, ignore_errors=True)
    arrays = data.arrays
    model_config = config.model_config(int(arrays.states.shape[1]), int(arrays.actions.shape[1]))
    train_config = config.train_config()
    scale = config.rtg_scale
    if scale is None:
        largest = float(np.abs(episode_returns(arrays.rewards, arrays.offsets)).max())
        scale = 1.0 / max(largest, 1.0)
    steps = train_config.steps

    def report(step: int, loss: float) -> None:
        if progress:
            progress("train", step, steps, f"loss {loss:.4f}")

    if progress:
        progress("train", 0, steps, "")
    result = train(model_config, train_config, arrays, scale, run_dir, progress=report)
    from dtdata.learn import distributed

    if distributed.is_main():  # the checkpoint is rank 0's
        _annotate_checkpoint(result.checkpoint_path, data)
    distributed.barrier()
    resolved = {"model_config": asdict(model_config), "train_config": asdict(train_config), "rtg_scale": scale}
    return result, resolved


def _annotate_checkpoint(path: Path, data: TrainingData) -> None:
    """Add what feeding the policy needs besides its own metadata: the obs keys, the reward, the env."""
    import os

    import torch

    payload = torch.load(path, map_location="cpu", weights_only=True)
    payload["data"] = {"task": data.task, "obs_keys": list(data.obs_keys), "reward": data.reward,
                       "reward_definition": data.reward_definition, "sources": data.sources}
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    torch.save(payload, tmp)
    os.replace(tmp, path)


def _write_run(run_dir: Path, config: TrainPipelineConfig, resolved: dict[str, Any], data: TrainingData,
               train_info: dict[str, Any], stages: _Stages) -> None:
    import dtdata

    write_json_atomic(run_dir / RUN_FILE, {
        "name": run_dir.name,
        "model": config.model,
        "checkpoint": CHECKPOINT,
        "metrics": METRICS,
        "config": config.to_dict(),
        "resolved": resolved,
        "data": data.summary(),
        "env_args": data.env_args,
        "train": train_info,
        "stages": [asdict(s) for s in stages.done],
        "dtdata": dtdata.__version__,
    })


def _evaluate(config: TrainPipelineConfig, run_dir: Path, progress: Progress | None) -> EvaluateResult:
    from dtdata.pipelines import evaluate

    result = evaluate.run(evaluate.EvaluateConfig(run_dir, episodes=config.eval_episodes, workers=config.workers,
                                                  horizon=config.eval_horizon), progress)
    _add_eval_metrics(run_dir / METRICS, result)
    return result


def _add_eval_metrics(path: Path, result: EvaluateResult) -> None:
    """The evaluation as metrics.parquet columns, on the last training step (null before it)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    from dtdata.io.store import write_table_atomic

    table = pq.read_table(path)
    n = table.num_rows
    values = {"eval.success_rate": result.success_rate, "eval.success_ci95_low": result.success_ci95[0],
              "eval.success_ci95_high": result.success_ci95[1], "eval.return_mean": result.return_mean,
              "eval.episodes": float(result.episodes)}
    for name, value in values.items():
        column = pa.array([None] * (n - 1) + [value], pa.float64())
        table = table.drop_columns([name]) if name in table.column_names else table
        table = table.append_column(name, column)
    write_table_atomic(table, path)


def require_inputs(config: TrainPipelineConfig) -> None:
    """Every input exists: a store folder, or robomimic files."""
    for p in config.inputs:
        if not p.exists():
            raise InputError("no such file or folder", file=p)
        if p.is_file() and p.suffix.lower() not in (".hdf5", ".h5"):
            raise InputError("is neither a dtdata store folder nor a robomimic .hdf5 file", file=p)
