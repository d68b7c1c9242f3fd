"""`dtdata generate`: robomimic-layout files recorded from real robosuite rollouts of scripted policies.

One file per source, each as robomimic ships them:
- `<task>_ph.hdf5`: a fast, clean expert. Recording stops a few steps after success, as people stop it.
- `<task>_mh.hdf5`: six operators, two each of better, okay and worse skill, with robomimic's MH filter keys.
- `<task>_mg.hdf5`: many policies from near-random to decent; fixed horizon, stopped at success; done marks
  success only. `<task>_mg_dense.hdf5` holds the same episodes with shaped rewards.

Each episode runs on the model compiled from its recorded `model_file`, so replaying a file's states through
its own model reproduces its dynamics. `states[t]` precede `actions[t]`. Everything else is what robomimic's
dataset_states_to_obs.py writes from those states (`sim.recorder.extract`): `obs[t]` and `next_obs[t]` are its low-dim
observations of states[t] and s_{t+1} in its single-pass semantics (sim.env OBS_MODES "robomimic": fresh
sim data, zero ctrl, Can's lagging object-to-eef reads included); `rewards` are env.reward() of the forwarded
s_{t+1} (sparse, or shaped as `--shaped` gives them in `*_mg_dense.hdf5`), dones its done mode 2 for PH and
MH (success, or the last step) and 0 for MG (success only), and each demo carries its `camera_info` attribute.
One difference, on the final step only: robomimic steps actions[N-1] from a restored states[N-1] with a stale
controller; here s_N is the state the rollout reached, so that step's next_obs, reward and done are the true
ones. Each file holds `MODEL_VARIANTS` distinct models (Lift: cube sizes). Everything is seeded per episode,
so a seed gives byte-identical files whatever the worker count.
"""

from __future__ import annotations

import contextlib
import json
import logging
import time
from collections.abc import Callable, Iterator
from dataclasses import KW_ONLY, dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtdata.engines.local import process_pool
from dtdata.errors import ConfigError
from dtdata.progress import Progress
from dtdata.sim import scripted
from dtdata.sim.recorder import SOURCE_CODE, Episode, EpisodeSpec, Recorder, init_worker, record_in_worker
from dtdata.sim.scripted import OPERATORS, TIERS

log = logging.getLogger(__name__)

SOURCES = ("ph", "mh", "mg")
# Longest recording per source: PH and MH operators give up there; MG rollouts have this fixed horizon.
MAX_STEPS = {"lift": {"ph": 200, "mh": 250, "mg": 150}, "can": {"ph": 400, "mh": 400, "mg": 250}}
SUPPORTED_TASKS = tuple(MAX_STEPS)
N_OPERATORS = 6
MODEL_VARIANTS = 5  # distinct model XMLs (object sizes) per file
VALID_RATIO = 0.1
PERCENT_SUBSETS = (20, 50)


@dataclass(frozen=True)
class GenerateConfig:
    """What to generate. `mh` must be a multiple of six: the operators record equal numbers of demos."""

    out_dir: Path
    _: KW_ONLY  # the options are keyword-only
    task: str = "lift"
    ph: int = 20
    mh: int = 30
    mg: int = 40
    seed: int = 0
    workers: int = 1

    def __post_init__(self) -> None:
        from dtdata.sim.env import TASKS

        object.__setattr__(self, "out_dir", Path(self.out_dir))
        if self.task not in TASKS:
            raise ConfigError(f"unknown task {self.task!r} (known: {', '.join(TASKS)})", field="task")
        if self.task not in SUPPORTED_TASKS:
            raise ConfigError(
                f"generate has no reliable scripted policy for {self.task!r}; it supports "
                f"{', '.join(SUPPORTED_TASKS)}",
                field="task",
            )
        for name in (*SOURCES, "seed"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int | np.integer) or value < 0:
                raise ConfigError(f"must be an integer >= 0, got {value!r}", field=name)
        if self.ph + self.mh + self.mg == 0:
            raise ConfigError("at least one of ph, mh, mg must be > 0", field="ph")
        if self.mh % N_OPERATORS:
            raise ConfigError(f"must be a multiple of {N_OPERATORS} (one share per operator), got {self.mh}",
                              field="mh")
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ConfigError(f"must be an integer >= 1, got {self.workers!r}", field="workers")


@dataclass(frozen=True)
class GenerateResult:
    files: dict[str, Path]  # "ph", "mh", "mg", "mg_dense" -> written file
    rows: list[dict]  # per file: source, file, episodes, successes, success_rate, mean_length, steps, seconds


def run(config: GenerateConfig, progress: Progress | None = None) -> GenerateResult:
    """Roll out, record and write every file of `config`; returns the files and a summary row per file.

    Sources are recorded and written one after the other, so memory holds one source's episodes at a time.
    `progress(source, done, total)` is called after each episode. A row's `seconds` is the wall time spent
    recording and writing that file.
    """
    from dtdata.sim.env import default_env_args

    files: dict[str, Path] = {}
    rows: list[dict] = []
    with _episode_runner(config) as record_many:
        for src in SOURCES:
            if getattr(config, src) == 0:
                continue
            started = time.perf_counter()
            specs = _specs(config, src)
            eps: list[Episode] = []
            for ep in record_many(specs):
                eps.append(ep)
                if progress is not None:
                    progress(src, len(eps), len(specs))
            for name, dense in [(src, False)] + ([("mg_dense", True)] if src == "mg" else []):
                path = config.out_dir / f"{config.task}_{name}.hdf5"
                _write(path, default_env_args(config.task, reward_shaping=dense), eps, src, dense, config.seed)
                files[name] = path
                rows.append(_summary(name, path, eps, time.perf_counter() - started))
                log.info("wrote %s: %d episodes, %d steps", path, len(eps), rows[-1]["steps"])
                started = time.perf_counter()
    return GenerateResult(files=files, rows=rows)


def _specs(config: GenerateConfig, source: str) -> list[EpisodeSpec]:
    n = getattr(config, source)
    limit = MAX_STEPS[config.task][source]
    out = []
    for i in range(n):
        if source == "ph":
            skill, after = scripted.EXPERT, scripted.EXPERT.linger
        elif source == "mh":
            names = list(scripted.OPERATORS)
            skill = scripted.OPERATORS[names[i // (n // N_OPERATORS)]]
            after = skill.linger
        else:
            skill_rng = np.random.default_rng([config.seed, SOURCE_CODE[source], i, 2])
            skill, after = scripted.sample_mg_skill(skill_rng, i), 0
        variant = i * MODEL_VARIANTS // n  # contiguous blocks: one model load per block
        out.append(EpisodeSpec(config.task, source, i, config.seed, skill, limit, after, variant))
    return out


@contextlib.contextmanager
def _episode_runner(config: GenerateConfig) -> Iterator[Callable[[list[EpisodeSpec]], Iterator[Episode]]]:
    """A function that records specs in order: in this process, or over a pool of `workers` processes."""
    workers = min(config.workers, config.ph + config.mh + config.mg)  # an idle worker still builds an env
    if workers == 1:
        recorder = Recorder(config.task)
        yield lambda specs: (recorder.record(spec) for spec in specs)
        return
    # spawned: MuJoCo state and forked parents do not mix well
    with process_pool(workers, start_method="spawn", initializer=init_worker, initargs=(config.task,)) as pool:
        yield lambda specs: pool.map(record_in_worker, specs, chunksize=1)


def _demo(ep: Episode, name: str, dense: bool) -> Any:
    from dtdata.io.robomimic import Demo

    n = ep.actions.shape[0]
    dones = ep.success.astype(np.int64)  # done_mode 0 (MG): success
    if ep.spec.source != "mg":  # done_mode 2 (PH, MH): success, or the end of a human recording
        dones[-1] = 1
    datasets: dict[str, np.ndarray] = {
        "actions": ep.actions,
        "states": ep.states,
        "rewards": ep.rewards_dense if dense else ep.rewards,
        "dones": dones,
    }
    for key, arr in ep.obs.items():
        datasets[f"obs/{key}"] = arr[:n]
    for key, arr in ep.obs.items():
        datasets[f"next_obs/{key}"] = arr[1:]
    # camera_info: dataset_states_to_obs.py writes the cameras' intrinsics and extrinsics, {} without cameras
    attrs = {"model_file": ep.model_file, "num_samples": np.int64(n), "camera_info": json.dumps({}, indent=4)}
    return Demo(name=name, attrs=attrs, datasets=datasets)


def _write(path: Path, env_args: dict, eps: list[Episode], source: str, dense: bool, seed: int) -> None:
    from dtdata.io.robomimic import FileMeta, write_file

    names = [f"demo_{i}" for i in range(len(eps))]
    meta = FileMeta(
        root_attrs={},
        data_attrs={"total": np.int64(sum(e.actions.shape[0] for e in eps)),
                    "env_args": json.dumps(env_args, indent=4)},
        masks=_masks(names, eps, source, seed),
        demo_names=names,
    )
    write_file(path, meta, (_demo(ep, name, dense) for ep, name in zip(eps, names, strict=True)))


def _masks(names: list[str], eps: list[Episode], source: str, seed: int) -> dict[str, np.ndarray]:
    """robomimic's filter keys: train/valid everywhere; percent subsets in PH and MH; operator keys in MH."""
    from dtdata.io.robomimic import make_mask

    rng = np.random.default_rng([seed, SOURCE_CODE[source], 99])
    keys: dict[str, list[str]] = dict(zip(("train", "valid"), _split(names, rng), strict=True))
    if source in ("ph", "mh"):
        for pct in PERCENT_SUBSETS:
            k = max(1, int(round(pct / 100 * len(names))))
            subset = [names[i] for i in sorted(rng.choice(len(names), size=k, replace=False))]
            keys[f"{pct}_percent"] = subset
            keys[f"{pct}_percent_train"], keys[f"{pct}_percent_valid"] = _split(subset, rng)
    if source == "mh":
        for op in OPERATORS:
            keys[op] = [n for n, e in zip(names, eps, strict=True) if e.spec.skill.name == op]
        for tier in TIERS:
            keys[tier] = [n for op in OPERATORS if op.startswith(f"{tier}_") for n in keys[op]]
    return {name: make_mask(members) for name, members in keys.items()}


def _split(names: list[str], rng: np.random.Generator) -> tuple[list[str], list[str]]:
    """split_train_val.py's split: int(0.1 n) validation demos chosen at random (none below ten demos)."""
    is_valid = np.zeros(len(names), dtype=bool)
    is_valid[: int(VALID_RATIO * len(names))] = True
    rng.shuffle(is_valid)
    return [n for n, v in zip(names, is_valid, strict=True) if not v], [n for n, v in zip(names, is_valid, strict=True) if v]


def _summary(name: str, path: Path, eps: list[Episode], seconds: float) -> dict:
    lengths = np.array([e.actions.shape[0] for e in eps])
    successes = int(sum(bool(e.success.any()) for e in eps))
    return {
        "source": name,
        "file": str(path),
        "episodes": len(eps),
        "successes": successes,
        "success_rate": successes / len(eps),
        "mean_length": float(lengths.mean()),
        "steps": int(lengths.sum()),
        "seconds": round(seconds, 3),
    }
