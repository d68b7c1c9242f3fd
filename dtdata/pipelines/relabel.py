"""`dtdata relabel`: recompute rewards by replaying recorded states, check the replay against the recording.

Writes `reward.<name>` and `success` steps columns and `fidelity.*` episodes columns, and records each reward's
definition in the manifest, in one transaction. A reward already recorded with the same definition is not
recomputed.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Iterable, Iterator
from dataclasses import dataclass, field
from itertools import groupby, islice
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa

from dtdata import rewards as R
from dtdata import schemas as S
from dtdata.engines import ENGINES
from dtdata.errors import ConfigError, DtdataError, InputError, SimulationError
from dtdata.io.manifest import FileEntry
from dtdata.io.shards import ShardSet
from dtdata.io.store import Store, Transaction, column_to_numpy, episode_runs
from dtdata.progress import Progress
from dtdata.sim.replay import FIDELITY_KEYS, EpisodeInput, EpisodeSignals

log = logging.getLogger(__name__)
T = TypeVar("T")

MAX_BATCH = 16  # episodes per pool task at most (about 2k states, 0.2 s of replay)
DIVERGED_TOL = 1e-3  # an episode whose recomputed obs differ from the recorded ones by more is flagged
FIDELITY_PREFIX = "fidelity."


@dataclass(frozen=True)
class RelabelConfig:
    store: Path
    rewards: tuple[str, ...] = tuple(R.REWARDS)
    params: R.RewardParams = field(default_factory=R.RewardParams)
    workers: int = 1
    engine: str = "local"
    address: str | None = None
    strict: float | None = None  # fail when any episode's obs deviate by more than this
    fidelity: bool = True
    tasks: tuple[str, ...] | None = None
    shard_episodes: int = 64  # episodes per resumable shard

    def __post_init__(self) -> None:
        if not self.rewards:
            raise ConfigError("no reward to compute")
        for name in self.rewards:
            R.get(name)
        if self.workers < 1:
            raise ConfigError(f"--workers must be >= 1, got {self.workers}")
        if self.engine not in ENGINES:
            raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}, got {self.engine!r}")
        if self.shard_episodes < 1:
            raise ConfigError(f"shard_episodes must be >= 1, got {self.shard_episodes}")
        if self.strict is not None and self.strict < 0:
            raise ConfigError(f"--strict must be >= 0, got {self.strict}")


@dataclass(frozen=True)
class TaskSummary:
    task: str
    rewards: list[str]
    up_to_date: bool
    episodes: int = 0
    resumed_shards: int = 0
    states: int = 0
    seconds: float = 0.0
    diverged: int = 0
    max_obs_err: dict[str, float] = field(default_factory=dict)
    reward_mismatch_episodes: int = 0
    done_mismatch_episodes: int = 0

    @property
    def states_per_s(self) -> float:
        return self.states / self.seconds if self.seconds else 0.0


@dataclass(frozen=True)
class RelabelResult:
    store: Path
    tasks: list[TaskSummary]


def parse_rewards(spec: str) -> tuple[str, ...]:
    """`all`, one name, or a comma-separated list."""
    if spec == "all":
        return tuple(R.REWARDS)
    names = tuple(s.strip() for s in spec.split(",") if s.strip())
    for n in names:
        R.get(n)
    return names




def run(config: RelabelConfig, progress: Progress | None = None) -> RelabelResult:
    store = Store.open(config.store)
    tasks = list(config.tasks) if config.tasks else store.tasks
    summaries, shard_sets = [], []
    with store.transaction("relabel") as txn:
        for task in tasks:
            summary, shards = _relabel_task(store, txn, task, config, progress)
            summaries.append(summary)
            shard_sets += [shards] if shards else []
        if any(not s.up_to_date for s in summaries):
            txn.commit()
    for shards in shard_sets:  # committed: the partial results have served their purpose
        shards.clear()
    return RelabelResult(store.path, summaries)


@dataclass(frozen=True)
class Shard:
    """A resumable unit of work: consecutive episodes of one row group of one steps part."""

    id: str
    part: str
    row_group: int
    episodes: tuple[int, ...]


def _relabel_task(store: Store, txn: Transaction, task: str, config: RelabelConfig,
                  progress: Progress | None) -> tuple[TaskSummary, ShardSet | None]:
    meta = store.meta(task)
    src_kwargs = meta.env_args().get("env_kwargs", {})
    defs = {name: R.definition(name, config.params, src_kwargs) for name in config.rewards}
    have_cols = set(store.steps_schema(task).names)
    if all(meta.reward(n) == d and S.reward_column(n) in have_cols for n, d in defs.items()):
        return TaskSummary(task, list(defs), up_to_date=True), None
    eps = store.episodes(task, ["episode", "source_file", "demo", "length", "model_sha256"])  # read once
    txn.reads(task, files=[f.part for f in meta.files()])
    _check_inputs(store, task, eps)
    t0 = time.perf_counter()
    signals = R.signals_needed(list(defs), config.params)
    names = {r["episode"]: (r["source_file"], r["demo"]) for r in eps.iter_rows(named=True)}
    shards = ShardSet(store.path, "relabel", _shard_key(store, task, defs, signals, config))
    resumed = shards.count()
    plans = [(entry, plan_shards(store, entry, config.shard_episodes)) for entry in meta.files()]
    todo = [(entry, sh) for entry, plan in plans for sh in plan if not shards.done(sh.id)]
    done = eps.height - sum(len(sh.episodes) for _, sh in todo)
    # one map over every file: the workers and their envs are built once per task, not once per file
    from dtdata.engines import get_engine

    engine = get_engine(config.engine, workers=config.workers, address=config.address,  # usage errors first
                        inherit=config.workers > 1)
    if config.engine == "local":
        # build each env once here: workers forked from this process start with it (~3 s saved per worker)
        from dtdata.sim.replay import prewarm

        for entry in {e.source: e for e, _ in todo}.values():
            try:
                prewarm(task, meta.env_args(entry.source), signals, config.fidelity)
            except DtdataError as exc:
                raise SimulationError(exc.message, file=entry.name, field=exc.field) from exc
    shas = dict(eps.select("episode", "model_sha256").iter_rows())
    results = _replay_all(store, task, todo, signals, config, engine, shas)
    for entry, sh in todo:
        try:
            batch = [next(results) for _ in sh.episodes]
        except DtdataError as exc:
            file, demo = names.get(exc.episode, (entry.name, None)) if isinstance(exc.episode, int) \
                else (entry.name, None)
            raise SimulationError(exc.message, file=file, episode=demo, field=exc.field) from exc
        shards.write(sh.id, *_shard_result(batch, defs, config.params))
        done += len(sh.episodes)
        if progress:
            progress(f"relabel {task}", done, eps.height)
    results.close()  # a worker pool shuts down here
    if config.engine == "local":
        from dtdata.sim.replay import release_workers

        release_workers()  # the envs this process built: the merge and the writes need none of them
    fidelity_rows: list[dict[str, Any]] = []
    for entry, plan in plans:  # the aggregate step: in plan order, so deterministic
        tables = [shards.read(sh.id) for sh in plan]
        fidelity_rows += [row for _, meta in tables for row in meta["fidelity"]]
        merged = pa.concat_tables([t for t, _ in tables])
        txn.set_step_columns(entry.part, {c: merged[c] for c in merged.column_names})
    summary = _summarise(task, list(defs), fidelity_rows, eps, time.perf_counter() - t0, config, names, resumed)
    txn.set_episode_columns(task, _fidelity_table(fidelity_rows))
    # quality was computed from the rewards being replaced: it goes with them (`dtdata quality` recomputes it)
    txn.invalidate_quality(task)
    txn.set_rewards(task, defs)
    txn.set_replay(task, _provenance(signals))
    return summary, shards


def _shard_key(store: Store, task: str, defs: dict, signals: frozenset[str], config: RelabelConfig) -> dict:
    """Everything a shard's contents depend on: change any of it and old shards are not reused."""
    files = [(f.name, f.part, f.episodes, f.steps) for f in store.meta(task).files()]
    return {"task": task, "defs": defs, "params": [config.params.horizon, config.params.base],
            "signals": sorted(signals), "fidelity": config.fidelity, "files": files,
            "shard_episodes": config.shard_episodes, "converted_at": store.converted_at}


def plan_shards(store: Store, entry: FileEntry, size: int) -> list[Shard]:
    out = []
    for rg, group in enumerate(store.iter_part_row_groups(entry.part, [S.EPISODE])):
        ids = group[S.EPISODE].to_numpy()
        order = [int(ids[lo]) for lo, _ in episode_runs(ids)]
        for k in range(0, len(order), size):
            out.append(Shard(f"{Path(entry.part).stem}-{entry.source}-{rg}-{k // size}", entry.part, rg,
                             tuple(order[k : k + size])))
    return out


def _shard_result(results: list[EpisodeSignals], defs: dict, params: R.RewardParams) -> tuple[pa.Table, dict]:
    cols = {S.reward_column(n): pa.array(np.concatenate([R.get(n).compute(r.signals, params) for r in results]))
            for n in defs}
    cols[S.SUCCESS] = pa.array(np.concatenate([r.signals["success"] for r in results]))
    return pa.table(cols), {"fidelity": [{"episode": r.episode, **r.fidelity} for r in results]}


def _check_inputs(store: Store, task: str, eps) -> None:
    specs = store.column_specs(task)
    for entry in store.meta(task).files():
        for col, ds in ((S.STATE, "states"), (S.ACTION, "actions")):
            if col not in specs or col not in store.part_columns(entry.part):
                raise InputError("missing dataset: relabelling replays recorded states", file=entry.name, field=ds)
    missing = eps.filter(eps["model_sha256"].is_null())
    if missing.height:
        row = missing.row(0, named=True)
        raise InputError("missing attribute: relabelling needs the recorded model", file=row["source_file"],
                         episode=row["demo"], field="model_file")


def shard_inputs(store: Store, task: str, shards: list[Shard],
                  shas: dict[int, str]) -> Iterator[tuple[Shard, EpisodeInput]]:
    """The episodes of the shards in order, each row group read once, with only the columns replay needs."""
    specs = store.column_specs(task)
    cached: tuple[tuple[str, int], dict[str, np.ndarray], np.ndarray] | None = None
    for sh in shards:
        if cached is None or cached[0] != (sh.part, sh.row_group):
            cached = ((sh.part, sh.row_group), *_read_group(store, sh, specs))
        _, arrays, ids = cached
        models = store.model_xmls(task, (shas[e] for e in sh.episodes))
        for ep in sh.episodes:
            lo, hi = np.searchsorted(ids, ep, "left"), np.searchsorted(ids, ep, "right")
            yield sh, EpisodeInput(
                episode=ep,
                model_xml=models[shas[ep]],
                states=arrays[S.STATE][lo:hi].astype(np.float64, copy=False),
                actions=arrays[S.ACTION][lo:hi],
                recorded_obs={k: arrays[f"obs.{k}"][lo:hi] for k in FIDELITY_KEYS if f"obs.{k}" in arrays},
                recorded_reward=arrays[S.REWARD][lo:hi] if S.REWARD in arrays else None,
                recorded_done=arrays[S.DONE][lo:hi] if S.DONE in arrays else None,
            )


def _read_group(store: Store, sh: Shard, specs: dict[str, S.ColumnSpec]) -> tuple[dict[str, np.ndarray], np.ndarray]:
    want = [S.STATE, S.ACTION, *(f"obs.{k}" for k in FIDELITY_KEYS), S.REWARD, S.DONE]
    group = store.read_row_group(sh.part, sh.row_group, want)
    cols = group.column_names[1:]
    return {c: column_to_numpy(group[c], specs[c].shape) for c in cols}, group[S.EPISODE].to_numpy()


def _replay_all(store: Store, task: str, todo: list[tuple[FileEntry, Shard]], signals: frozenset[str],
                config: RelabelConfig, engine: Any, shas: dict[int, str]) -> Iterator[EpisodeSignals]:
    from dtdata.sim import replay as RP

    meta = store.meta(task)
    env_of = {sh.id: meta.env_args(entry.source) for entry, sh in todo}
    inputs = shard_inputs(store, task, [sh for _, sh in todo], shas)
    size = batch_episodes(sum(len(sh.episodes) for _, sh in todo), config.workers)
    batches = ((env_of[sh_id], batch) for sh_id, group in groupby(inputs, lambda x: x[0].id)
               for batch in batched((ep for _, ep in group), size))
    # passed to the workers, not looked up there: a replacement set in this process (the tests' fault
    # injection) reaches spawned and Ray workers too, by its own name
    per_episode = RP.replay_in_worker
    for batch in engine.map(RP.replay_batch, batches, args=(per_episode, task, signals, config.fidelity)):
        yield from batch


def batched(items: Iterable[T], size: int) -> Iterator[list[T]]:
    it = iter(items)
    while batch := list(islice(it, size)):
        yield batch


def batch_episodes(episodes: int, workers: int) -> int:
    """Episodes per pool task (within one shard): at most MAX_BATCH, and at least 8 tasks per worker.

    One task per episode spends the pool's per-task costs (pickling, queues, futures) in this process, on a
    core the workers need; one task per 64-episode shard leaves a worker idle while the other runs the last
    shard (300 episodes are 5 shards: 3 for one worker, 2 for the other). Small tasks keep the workers
    finishing together.
    """
    return max(1, min(MAX_BATCH, episodes // (8 * max(1, workers))))


def _fidelity_table(rows: list[dict[str, Any]]) -> pa.Table:
    keys = sorted({k for r in rows for k in r if k != "episode"})
    cols: dict[str, Any] = {"episode": pa.array([r["episode"] for r in rows], pa.int64())}
    for k in keys:
        cols[FIDELITY_PREFIX + k] = pa.array([r.get(k) for r in rows])
    errs = [max((v for k, v in r.items() if k.startswith("obs_err.")), default=0.0) for r in rows]
    cols[FIDELITY_PREFIX + "diverged"] = pa.array([e > DIVERGED_TOL for e in errs])
    return pa.table(cols)


def _summarise(task: str, rewards: list[str], rows: list[dict[str, Any]], eps, seconds: float,
               config: RelabelConfig, names: dict[int, tuple[str, str]], resumed: int) -> TaskSummary:
    obs_keys = sorted({k for r in rows for k in r if k.startswith("obs_err.")})
    max_err = {k.removeprefix("obs_err."): max(r.get(k, 0.0) for r in rows) for k in obs_keys}
    worst = {r["episode"]: max((v for k, v in r.items() if k.startswith("obs_err.")), default=0.0) for r in rows}
    if config.strict is not None:
        over = [(e, v) for e, v in worst.items() if v > config.strict]
        if over:
            ep, v = max(over, key=lambda x: x[1])
            row = next(r for r in rows if r["episode"] == ep)
            key = max((k for k in row if k.startswith("obs_err.")), key=lambda k: row[k])
            file, demo = names[ep]
            raise SimulationError(
                f"replay deviates from the recording by {v:.3g} > --strict {config.strict:g} "
                f"({len(over)} episodes over)", file=file, episode=demo, field="obs/" + key.removeprefix("obs_err.")
            )
    return TaskSummary(
        task=task, rewards=rewards, up_to_date=False, episodes=len(rows), resumed_shards=resumed,
        states=int(eps["length"].sum()),
        seconds=seconds, diverged=sum(v > DIVERGED_TOL for v in worst.values()), max_obs_err=max_err,
        reward_mismatch_episodes=sum(1 for r in rows if r.get("reward_mismatch", 0) > 0),
        done_mismatch_episodes=sum(1 for r in rows if r.get("done_mismatch", 0) > 0),
    )


def _provenance(signals: frozenset[str]) -> dict[str, Any]:
    import dtdata
    from dtdata.sim.env import versions

    return {"dtdata": dtdata.__version__, **versions(),
            "signals": sorted(signals), "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
