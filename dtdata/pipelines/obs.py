"""`dtdata obs`: observations from recorded states by replay, as robomimic's dataset_states_to_obs.py makes them.

Adds or replaces `obs.<key>` (and with `next_obs`, `next_obs.<key>`) steps columns: low-dim keys in the steps
parts, camera frames (`<camera>_image`, uint8 [H, W, 3], row 0 the top of the picture) in the frames parts.
Runs on dtdata.runner, as relabel does (its shards, resume after a lost worker, progress): per-episode work on
an engine, each finished shard kept on disk, one deterministic aggregate step into one transaction at the end. The manifest records
what was extracted (`tasks.<task>.obs`: semantics, keys, cameras, size, orientation, renderer).

Checks on what it writes: every episode of the input comes back, row for row; a frame whose pixels are all
equal (a black render) is reported by episode and step.
"""

from __future__ import annotations

import logging
import time
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

import dtdata
from dtdata import runner
from dtdata import schemas as S
from dtdata.engines import EngineOptions
from dtdata.errors import ConfigError, DtdataError, SimulationError, StoreError
from dtdata.io.frames import write_frames_part
from dtdata.io.layout import to_blob
from dtdata.io.manifest import FileEntry, TaskMeta
from dtdata.io.shards import ShardSet
from dtdata.io.store import Store, Transaction, to_arrow
from dtdata.progress import Progress
from dtdata.runner import Shard
from dtdata.sim import observe as O
from dtdata.sim.observe import ORIENTATION, EpisodeObs, EpisodeStates, ObsRequest
from dtdata.sim.replay import FIDELITY_KEYS, OBS_ERR

log = logging.getLogger(__name__)

MODES = ("robomimic", "fresh")
LOW_DIM = "low-dim"


@dataclass(frozen=True)
class ObsConfig:
    store: Path
    _: KW_ONLY  # the options are keyword-only
    keys: tuple[str, ...] | None = None  # None: every low-dim key robomimic records; (): none
    cameras: tuple[str, ...] = ()
    size: int = 84
    mode: str = "robomimic"
    next_obs: bool = False
    workers: int = 1
    engine: str = "local"
    address: str | None = None
    tasks: tuple[str, ...] | None = None
    shard_episodes: int = 16  # episodes per resumable shard

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ConfigError(f"--mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if not 8 <= self.size <= 2048:
            raise ConfigError(f"--size must be in [8, 2048], got {self.size}")
        if self.keys == () and not self.cameras:
            raise ConfigError("nothing to extract: --keys none and no --cameras")
        for name, values in (("--keys", self.keys or ()), ("--cameras", self.cameras)):
            if len(set(values)) != len(values):
                raise ConfigError(f"{name} names a value twice")
        if any(k.endswith("_image") for k in self.keys or ()):
            raise ConfigError("--keys takes low-dim keys; camera frames come from --cameras")
        EngineOptions(self.engine, self.workers, self.address)
        if self.shard_episodes < 1:
            raise ConfigError(f"shard_episodes must be >= 1, got {self.shard_episodes}")

    def request(self, next_obs: bool) -> ObsRequest:
        return ObsRequest(self.keys, self.cameras, self.size, self.mode, next_obs)


@dataclass(frozen=True)
class TaskObs:
    task: str
    episodes: int
    states: int
    seconds: float
    columns: list[str]
    resumed_shards: int = 0
    renderer: str | None = None
    blank_frames: list[dict[str, Any]] = field(default_factory=list)  # file, demo, episode, column, step

    @property
    def states_per_s(self) -> float:
        return self.states / self.seconds if self.seconds else 0.0


@dataclass(frozen=True)
class ObsResult:
    store: Path
    tasks: list[TaskObs]


def parse_keys(spec: str) -> tuple[str, ...] | None:
    """`low-dim` (every low-dim key: None), `none` (()), or a comma-separated list of keys."""
    if spec.strip() == LOW_DIM:
        return None
    if spec.strip() == "none":
        return ()
    keys = tuple(s.strip() for s in spec.split(",") if s.strip())
    if not keys:
        raise ConfigError("--keys is empty (low-dim, none, or KEY,...)")
    return keys


def parse_cameras(spec: str | None) -> tuple[str, ...]:
    return tuple(s.strip() for s in (spec or "").split(",") if s.strip())


def run(config: ObsConfig, progress: Progress | None = None) -> ObsResult:
    store = Store.open(config.store)
    tasks = list(config.tasks) if config.tasks else store.tasks
    summaries, shard_sets = [], []
    with store.transaction("obs") as txn:
        for task in tasks:
            summary, shards = _observe_task(store, txn, task, config, progress)
            summaries.append(summary)
            shard_sets.append(shards)
        txn.commit()
    for shards in shard_sets:  # committed: the partial results have served their purpose
        shards.clear()
    return ObsResult(store.path, summaries)


def _observe_task(store: Store, txn: Transaction, task: str, config: ObsConfig,
                  progress: Progress | None) -> tuple[TaskObs, ShardSet]:
    meta = store.meta(task)
    eps = store.episodes(task, runner.EPISODE_COLUMNS)
    files = meta.files()
    txn.reads(task, files=[f.part for f in files] + [f.frames_part for f in files if f.frames_part])
    runner.check_inputs(store, task, eps, "observations are computed from the recorded states")
    # a store holding next_obs keeps it consistent with the obs it gets
    request = config.request(config.next_obs or any(c.startswith("next_obs.") for c in meta.columns))
    t0 = time.perf_counter()
    renderer = O.render_backend() if config.cameras else None
    job = runner.ReplayJob(
        kind="obs", key=_shard_key(store, task, config, request), per_episode=O.observe_in_worker, args=(request,),
        shard_result=_shard_result, shard_episodes=config.shard_episodes, engine=config.engine,
        workers=config.workers, address=config.address, inherit=config.workers > 1 and not config.cameras,
        to_item=lambda ep: EpisodeStates(ep.episode, ep.model_xml, ep.states, ep.actions),
        prepare=lambda sources: _prepare(meta, sources, config, request),
    )
    done = runner.replay_task(store, task, eps, job, progress)
    columns, blanks = _aggregate(store, txn, task, done.plans, done.shards, done.names)
    _record(txn, task, request, columns, renderer)
    return TaskObs(task, eps.height, int(eps["length"].sum()), time.perf_counter() - t0, sorted(columns),
                   done.resumed, renderer, blanks), done.shards


def _shard_key(store: Store, task: str, config: ObsConfig, request: ObsRequest) -> dict[str, Any]:
    return runner.shard_key(store, task, config.shard_episodes, request=request.__dict__)


def _prepare(meta: TaskMeta, sources: list[FileEntry], config: ObsConfig, request: ObsRequest) -> None:
    """Usage errors (unknown keys or cameras) before any work; builds the env here where workers can inherit
    it (low-dim only: a forked process must not inherit a GL context)."""
    if config.engine != "local":
        return
    for entry in sources:
        env_args = meta.env_args(entry.source)
        try:
            if not config.cameras or config.workers == 1:
                O.prewarm(env_args, request)
            else:  # the workers render; here only the names are checked
                O.Observer(env_args, request, render=False)
        except DtdataError as exc:
            if exc.field in ("--keys", "--cameras"):
                raise ConfigError(exc.message, field=exc.field) from exc
            raise SimulationError(exc.message, file=entry.name, field=exc.field) from exc


def _shard_result(batch: list[EpisodeObs], sh: Shard) -> tuple[pa.Table, dict[str, Any]]:
    """One shard's rows: `episode`, `step`, low-dim columns as fixed-size lists, frames as fixed-size binary;
    the meta holds each column's spec and the blank frames."""
    n = [next(iter(r.obs.values())).shape[0] for r in batch]
    cols: dict[str, pa.Array] = {
        S.EPISODE: pa.array(np.repeat([r.episode for r in batch], n).astype(np.int64)),
        S.STEP: pa.array(np.concatenate([np.arange(k, dtype=np.int32) for k in n])),
    }
    specs: dict[str, dict[str, Any]] = {}
    for group in ("obs", "next_obs"):
        for key in getattr(batch[0], group):
            arr = np.concatenate([getattr(r, group)[key] for r in batch])
            spec = S.ColumnSpec(f"{group}.{key}", f"{group}/{key}", arr.dtype.str, tuple(arr.shape[1:]))
            flat = to_arrow(arr, spec.width)
            cols[spec.column] = to_blob(flat, arr[0].nbytes) if S.is_heavy(spec.dtype, spec.shape) else flat
            specs[spec.column] = spec.to_dict()
    blank = [{"episode": r.episode, "column": f"{g}.{k}", "step": t} for r in batch for g, k, t in r.blank]
    return pa.table(cols), {"specs": specs, "blank": blank, "shard": sh.id}


def _aggregate(store: Store, txn: Transaction, task: str, plans: list[tuple[FileEntry, list[Shard]]],
               shards: ShardSet, names: dict[int, tuple[str, str]]) -> tuple[dict[str, dict], list[dict]]:
    """Commit every shard into its file's parts, in plan order; checks that each part gets all its rows."""
    specs: dict[str, dict] = {}
    blanks: list[dict] = []
    for entry, plan in plans:
        for sh in plan:  # the specs and the blank frames, from the shards' metadata alone
            meta = shards.read(sh.id, columns=[S.EPISODE])[1]
            specs.update(meta["specs"])
            blanks += meta["blank"]
        heavy = [c for c, d in specs.items() if S.is_heavy(d["dtype"], tuple(d["shape"]))]
        light = [c for c in specs if c not in heavy]
        merged = pa.concat_tables([shards.read(sh.id, columns=[S.EPISODE, *light])[0] for sh in plan])
        want = pq.read_table(store.resolve(entry.part), columns=[S.EPISODE])[S.EPISODE]
        if not merged[S.EPISODE].equals(want):
            missing = sorted(set(want.to_pylist()) - set(merged[S.EPISODE].to_pylist()))
            raise StoreError(f"observations cover {merged.num_rows} of the file's {len(want)} rows "
                             f"(episodes missing: {missing[:5]})", file=entry.name, field="obs")
        if light:
            txn.set_step_columns(entry.part, {c: merged[c] for c in light})
        if heavy:
            _write_heavy(store, txn, task, entry, plan, shards, heavy)
    for b in blanks:
        b["file"], b["demo"] = names[b["episode"]]
        log.warning("%s: %s: %s: frame at step %d has every pixel equal", b["file"], b["demo"], b["column"], b["step"])
    return specs, blanks


def _write_heavy(store: Store, txn: Transaction, task: str, entry: FileEntry, plan: list[Shard],
                 shards: ShardSet, heavy: list[str]) -> None:
    had = list(entry.frames_columns) if entry.frames_part else []
    keep = [c for c in had if c not in heavy]
    old = store.resolve(entry.frames_part) if had else None
    rel = entry.frames_part if had else S.frames_part_path(entry.part)
    tables = (shards.read(sh.id, columns=[*S.STEP_KEY_COLUMNS, *heavy])[0] for sh in plan)
    columns = write_frames_part(txn, rel, old, keep, tables)
    txn.set_file_frames(task, entry.name, rel, columns)


def _record(txn: Transaction, task: str, request: ObsRequest, specs: dict[str, dict], renderer: str | None) -> None:
    """The manifest's side of the change: column specs, the store format, what was extracted and how."""
    import mujoco
    import robosuite


    for spec in specs.values():
        txn.set_column_spec(task, S.ColumnSpec.from_dict(spec))
    how = {"mode": request.mode, "dtdata": dtdata.__version__, "robosuite": robosuite.__version__,
           "mujoco": mujoco.__version__}
    # columns extracted earlier and not replaced keep their own record
    txn.record_obs(task, ORIENTATION, {col: {**how, "renderer": renderer} if len(spec["shape"]) == 3 else how
                                       for col, spec in specs.items()})
    keys = sorted({c.split(".", 1)[1] for c in specs if not c.endswith("_image")})
    _update_fidelity(txn, task, request, keys)


def _update_fidelity(txn: Transaction, task: str, config: ObsRequest, keys: list[str]) -> None:
    """The episodes' recorded observation semantics (relabel's `fidelity.obs_mode`, which evaluation follows)
    now are the extracted ones; the replaced keys' recorded-vs-replay errors are zero by construction."""

    if not set(FIDELITY_KEYS) & set(keys):
        return
    eps = pq.read_table(txn.current(f"{task}/{S.EPISODES_FILE}"))
    n = eps.num_rows
    cols: dict[str, pa.Array] = {S.EPISODE: eps[S.EPISODE], S.FIDELITY_PREFIX + "obs_mode": pa.array([config.mode] * n)}
    for key in set(FIDELITY_KEYS) & set(keys):
        if S.FIDELITY_PREFIX + OBS_ERR + key in eps.column_names:
            cols[S.FIDELITY_PREFIX + OBS_ERR + key] = pa.array(np.zeros(n))
    if config.mode == "fresh" and S.FIDELITY_PREFIX + "obs_lag" in eps.column_names:
        cols[S.FIDELITY_PREFIX + "obs_lag"] = pa.array(np.zeros(n))
    if S.FIDELITY_PREFIX + "diverged" in eps.column_names:
        cols[S.FIDELITY_PREFIX + "diverged"] = pa.array(np.zeros(n, dtype=bool))
    txn.set_episode_columns(task, pa.table(cols))
