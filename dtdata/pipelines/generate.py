"""`dtdata generate`: robomimic-layout files recorded from real robosuite rollouts of scripted policies.

One file per source, each as robomimic ships them:
- `<task>_ph.hdf5`: a fast, clean expert. Recording stops a few steps after success, as people stop it.
- `<task>_mh.hdf5`: six operators, two each of better, okay and worse skill, with robomimic's MH filter keys.
- `<task>_mg.hdf5`: many policies from near-random to decent; fixed horizon, stopped at success; done marks
  success only. `<task>_mg_dense.hdf5` holds the same episodes with shaped rewards.

Each episode runs on the model compiled from its recorded `model_file`, so replaying a file's states through
its own model reproduces its dynamics. `states[t]` precede `actions[t]`. Everything else is what robomimic's
dataset_states_to_obs.py writes from those states (`extract`): `obs[t]` and `next_obs[t]` are its low-dim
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
import os
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dtdata.errors import ConfigError

log = logging.getLogger(__name__)

SOURCES = ("ph", "mh", "mg")
# Longest recording per source: PH and MH operators give up there; MG rollouts have this fixed horizon.
MAX_STEPS = {"lift": {"ph": 200, "mh": 250, "mg": 150}, "can": {"ph": 400, "mh": 400, "mg": 250}}
SUPPORTED_TASKS = tuple(MAX_STEPS)
N_OPERATORS = 6
MODEL_VARIANTS = 5  # distinct model XMLs (object sizes) per file
VALID_RATIO = 0.1
PERCENT_SUBSETS = (20, 50)
_SOURCE_CODE = {"ph": 0, "mh": 1, "mg": 2}  # folded into every episode's seed


@dataclass(frozen=True)
class GenerateConfig:
    """What to generate. `mh` must be a multiple of six: the operators record equal numbers of demos."""

    out_dir: Path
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


@dataclass(frozen=True)
class EpisodeSpec:
    """Everything one episode depends on: it is recorded identically in any process, in any order."""

    task: str
    source: str
    index: int
    seed: int
    skill: Any  # dtdata.sim.scripted.Skill
    max_steps: int
    stop_after_success: int  # steps recorded after the first success; -1 records to max_steps
    variant: int = 0  # which of the file's model variants (object sizes) the episode runs on


@dataclass
class Episode:
    spec: EpisodeSpec
    model_file: str
    states: np.ndarray  # [N, 1+nq+nv] float64, before actions[t]
    actions: np.ndarray  # [N, 7] float64 in [-1, 1]
    final_state: np.ndarray  # [1+nq+nv] the state after the last action, s_N
    # what extract() reads from the states, as robomimic's dataset_states_to_obs.py does:
    rewards: np.ndarray | None = None  # [N] float64, env.reward() at s_{t+1}, reward_shaping False
    rewards_dense: np.ndarray | None = None  # [N] float64, the same with reward_shaping True (--shaped)
    success: np.ndarray | None = None  # [N] bool, the task's check at s_{t+1}
    obs: dict[str, np.ndarray] = field(default_factory=dict)  # key -> [N+1, ...]: states[0..N-1] and s_N
    seconds: float = 0.0


def run(config: GenerateConfig, progress: Callable[[str, int, int], None] | None = None) -> GenerateResult:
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
    from dtdata.sim import scripted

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
            skill_rng = np.random.default_rng([config.seed, _SOURCE_CODE[source], i, 2])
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
    import multiprocessing

    ctx = multiprocessing.get_context("spawn")  # MuJoCo state and forked parents do not mix well
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_init_worker,
                             initargs=(config.task,)) as pool:
        yield lambda specs: pool.map(_record_in_worker, specs, chunksize=1)


_WORKER: Recorder | None = None


def _init_worker(task: str) -> None:
    global _WORKER
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    _WORKER = Recorder(task)


def _record_in_worker(spec: EpisodeSpec) -> Episode:
    assert _WORKER is not None
    return _WORKER.record(spec)


class Recorder:
    """One env and the model variants it has built; records episodes from their specs alone.

    Building an episode's own model XML costs two compiles (robosuite's, then the recorded XML's), about
    0.3 s: more than a fast expert episode. So each file draws its object sizes for `MODEL_VARIANTS` models
    and episodes reuse them; placement and joint noise are drawn per episode on a soft reset.
    """

    def __init__(self, task: str) -> None:
        from dtdata.sim.env import default_env_args, make_env

        self.task = task
        # The make-time seed only fixes the env's start-up draws: every model and episode reseeds.
        self.env = make_env(default_env_args(task, reward_shaping=False), seed=0)
        self._xml: dict[tuple[int, str, int], str] = {}
        self._loaded: tuple[int, str, int] | None = None

    def _reseed(self, *key: int) -> None:
        # Reseeding the env's generator in place reaches every sampler holding it (object size, placement,
        # joint noise), whatever happened in this env before.
        self.env.rng.bit_generator.state = np.random.default_rng(list(key)).bit_generator.state

    def load_variant(self, spec: EpisodeSpec) -> str:
        """Load the model of `spec`'s variant (built on first use) and return its recorded XML."""
        from dtdata.sim.env import restore_model

        key = (spec.seed, spec.source, spec.variant)
        if key not in self._xml:
            self._reseed(spec.seed, _SOURCE_CODE[spec.source], spec.variant, 3)
            self.env.hard_reset = True
            self.env.reset()  # a hard reset builds the model from freshly drawn object sizes
            self._xml[key] = self.env.sim.model.get_xml()
            self._loaded = None
        if self._loaded != key:
            # Run on the model compiled from the recorded XML: it differs from the live one in the last
            # digits, enough to change contact-heavy steps, and a file should replay its own dynamics.
            restore_model(self.env, self._xml[key])
            self._loaded = key
        return self._xml[key]

    def record(self, spec: EpisodeSpec) -> Episode:
        from dtdata.sim import env as sim

        started = time.perf_counter()
        env = self.env
        model_file = self.load_variant(spec)
        self._reseed(spec.seed, _SOURCE_CODE[spec.source], spec.index, 0)
        env.hard_reset = False
        env.reset()  # soft: fresh sim data, controllers and gripper; object placement and joint noise drawn
        sim.refresh_controllers(env)
        ep = rollout(env, spec, model_file)
        extract(env, ep)
        ep.seconds = time.perf_counter() - started
        return ep


def rollout(env: Any, spec: EpisodeSpec, model_file: str) -> Episode:
    """Run `spec`'s policy from the env's current state until it stops; what is read from states is extract's."""
    from dtdata.sim import env as sim
    from dtdata.sim import scripted

    code = _SOURCE_CODE[spec.source]
    policy = scripted.PickPolicy(spec.skill, np.random.default_rng([spec.seed, code, spec.index, 1]),
                                 scripted.task_geometry(env, spec.task))
    states, actions = [], []
    first_success: int | None = None
    for t in range(spec.max_steps):
        states.append(sim.get_state(env))
        action = policy.act(*scripted.task_inputs(env, spec.task))
        env.step(action)
        actions.append(action)
        if first_success is None and env._check_success():
            first_success = t
        if first_success is not None and t - first_success >= spec.stop_after_success >= 0:
            break
    return Episode(spec, model_file, np.array(states), np.array(actions, dtype=np.float64),
                   final_state=sim.get_state(env))


def extract(env: Any, ep: Episode) -> None:
    """Observations, rewards and success of every recorded state, as dataset_states_to_obs.py reads them.

    From freshly reset sim data (zero ctrl) with the observation cache a model load leaves, each state is set
    and forwarded and read once (sim.env OBS_MODES "robomimic"); the rewards are env.reward() of s_{t+1}, the
    final one of the true s_N.
    """
    from dtdata.sim import env as sim

    states = np.concatenate([ep.states, ep.final_state[None]])
    env.sim.reset()
    sim.prime_observations(env)
    rows, sparse, dense, success = [], [], [], []
    for k, state in enumerate(states):
        sim.set_state(env, state)
        rows.append(sim.observe(env, "robomimic"))
        if k > 0:
            sparse.append(sim.read_reward(env, shaped=False))
            dense.append(sim.read_reward(env, shaped=True))
            success.append(bool(env._check_success()))
    ep.obs = {key: np.stack([r[key] for r in rows]) for key in rows[0]}
    ep.rewards, ep.rewards_dense, ep.success = np.array(sparse), np.array(dense), np.array(success)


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

    rng = np.random.default_rng([seed, _SOURCE_CODE[source], 99])
    keys: dict[str, list[str]] = dict(zip(("train", "valid"), _split(names, rng), strict=True))
    if source in ("ph", "mh"):
        for pct in PERCENT_SUBSETS:
            k = max(1, int(round(pct / 100 * len(names))))
            subset = [names[i] for i in sorted(rng.choice(len(names), size=k, replace=False))]
            keys[f"{pct}_percent"] = subset
            keys[f"{pct}_percent_train"], keys[f"{pct}_percent_valid"] = _split(subset, rng)
    if source == "mh":
        from dtdata.sim.scripted import OPERATORS, TIERS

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
