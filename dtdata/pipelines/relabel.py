"""`dtdata relabel`: recompute rewards by replaying recorded states, check the replay against the recording.

Writes `reward.<name>` and `success` steps columns and `fidelity.*` episodes columns, and records each reward's
definition in the manifest, in one transaction. A reward already recorded with the same definition is not
recomputed. The replay itself runs on dtdata.runner (shards, resume, engines, progress); this module gives it
the per-episode work (dtdata.sim.replay) and turns the results into columns.
"""

from __future__ import annotations

import logging
import time
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pyarrow as pa

import dtdata
from dtdata import rewards as R
from dtdata import runner
from dtdata import schemas as S
from dtdata.engines import EngineOptions
from dtdata.errors import ConfigError, DtdataError, SimulationError
from dtdata.io.manifest import FileEntry
from dtdata.io.shards import ShardSet
from dtdata.io.store import Store, Transaction
from dtdata.progress import Progress
from dtdata.sim import replay as RP
from dtdata.sim import workers
from dtdata.sim.env import versions
from dtdata.sim.replay import EpisodeSignals, Fidelity

log = logging.getLogger(__name__)
T = TypeVar("T")

DIVERGED_TOL = 1e-3  # an episode whose recomputed obs differ from the recorded ones by more is flagged


@dataclass(frozen=True)
class RelabelConfig:
    store: Path
    _: KW_ONLY  # the options are keyword-only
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
        EngineOptions(self.engine, self.workers, self.address)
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


def _relabel_task(store: Store, txn: Transaction, task: str, config: RelabelConfig,
                  progress: Progress | None) -> tuple[TaskSummary, ShardSet | None]:
    meta = store.meta(task)
    src_kwargs = meta.env_args().get("env_kwargs", {})
    defs = {name: R.definition(name, config.params, src_kwargs) for name in config.rewards}
    have_cols = set(store.steps_schema(task).names)
    if all(meta.reward(n) == d and S.reward_column(n) in have_cols for n, d in defs.items()):
        return TaskSummary(task, list(defs), up_to_date=True), None
    eps = store.episodes(task, runner.EPISODE_COLUMNS)  # read once
    txn.reads(task, files=[f.part for f in meta.files()])
    runner.check_inputs(store, task, eps, "relabelling replays recorded states")
    t0 = time.perf_counter()
    signals = R.signals_needed(list(defs), config.params)
    local = config.engine == "local"

    def prepare(sources: list[FileEntry]) -> None:
        # build each env once here: workers forked from this process start with it (~3 s saved per worker)
        if not local:
            return
        for entry in sources:
            try:
                RP.prewarm(task, meta.env_args(entry.source), signals, config.fidelity)
            except DtdataError as exc:
                raise SimulationError(exc.message, file=entry.name, field=exc.field) from exc

    def finish() -> None:
        if local:
            workers.release()  # the envs this process built: the merge and the writes need none of them

    job = runner.ReplayJob(
        kind="relabel",
        key=runner.shard_key(store, task, config.shard_episodes, defs=defs, signals=sorted(signals),
                             params=[config.params.horizon, config.params.base], fidelity=config.fidelity),
        per_episode=RP.replay_in_worker, args=(task, signals, config.fidelity),
        shard_result=lambda batch, _sh: _shard_result(batch, defs, config.params),
        shard_episodes=config.shard_episodes, engine=config.engine, workers=config.workers,
        address=config.address, inherit=config.workers > 1, prepare=prepare, finish=finish,
        error=SimulationError,
    )
    done = runner.replay_task(store, task, eps, job, progress)
    fidelity_rows: list[dict[str, Any]] = []
    for entry, plan in done.plans:  # the aggregate step: in plan order, so deterministic
        tables = [done.shards.read(sh.id) for sh in plan]
        fidelity_rows += [row for _, meta in tables for row in meta["fidelity"]]
        merged = pa.concat_tables([t for t, _ in tables])
        txn.set_step_columns(entry.part, {c: merged[c] for c in merged.column_names})
    found = {int(r["episode"]): Fidelity.of_row(r) for r in fidelity_rows}  # each row parsed once
    summary = _summarise(task, list(defs), found, eps, time.perf_counter() - t0, config, done.names,
                         done.resumed)
    txn.set_episode_columns(task, _fidelity_table(fidelity_rows, found))
    # quality was computed from the rewards being replaced: it goes with them (`dtdata quality` recomputes it)
    txn.invalidate_quality(task)
    txn.set_rewards(task, defs)
    txn.set_replay(task, _provenance(signals))
    return summary, done.shards


def _shard_result(results: list[EpisodeSignals], defs: dict, params: R.RewardParams) -> tuple[pa.Table, dict]:
    cols = {S.reward_column(n): pa.array(np.concatenate([R.get(n).compute(r.signals, params) for r in results]))
            for n in defs}
    cols[S.SUCCESS] = pa.array(np.concatenate([r.signals["success"] for r in results]))
    return pa.table(cols), {"fidelity": [{"episode": r.episode, **r.fidelity.to_row()} for r in results]}


def _fidelity_table(rows: list[dict[str, Any]], found: dict[int, Fidelity]) -> pa.Table:
    keys = sorted({k for r in rows for k in r if k != "episode"})
    cols: dict[str, Any] = {"episode": pa.array([r["episode"] for r in rows], pa.int64())}
    for k in keys:
        cols[S.FIDELITY_PREFIX + k] = pa.array([r.get(k) for r in rows])
    errs = [found[int(r["episode"])].worst_obs_err for r in rows]
    cols[S.FIDELITY_PREFIX + "diverged"] = pa.array([e > DIVERGED_TOL for e in errs])
    return pa.table(cols)


def _summarise(task: str, rewards: list[str], found: dict[int, Fidelity], eps, seconds: float,
               config: RelabelConfig, names: dict[int, tuple[str, str]], resumed: int) -> TaskSummary:
    obs_keys = sorted({k for f in found.values() for k in f.obs_err})
    max_err = {k: max(f.obs_err.get(k, 0.0) for f in found.values()) for k in obs_keys}
    worst = {ep: f.worst_obs_err for ep, f in found.items()}
    if config.strict is not None:
        over = [(e, v) for e, v in worst.items() if v > config.strict]
        if over:
            ep, v = max(over, key=lambda x: x[1])
            errs = found[ep].obs_err
            key = max(errs, key=lambda k: errs[k])
            file, demo = names[ep]
            raise SimulationError(
                f"replay deviates from the recording by {v:.3g} > --strict {config.strict:g} "
                f"({len(over)} episodes over)", file=file, episode=demo, field="obs/" + key
            )
    return TaskSummary(
        task=task, rewards=rewards, up_to_date=False, episodes=len(found), resumed_shards=resumed,
        states=int(eps["length"].sum()),
        seconds=seconds, diverged=sum(v > DIVERGED_TOL for v in worst.values()), max_obs_err=max_err,
        reward_mismatch_episodes=sum(1 for f in found.values() if (f.reward_mismatch or 0) > 0),
        done_mismatch_episodes=sum(1 for f in found.values() if (f.done_mismatch or 0) > 0),
    )


def _provenance(signals: frozenset[str]) -> dict[str, Any]:
    return {"dtdata": dtdata.__version__, **versions(),
            "signals": sorted(signals), "at": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
