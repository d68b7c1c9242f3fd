"""The sharded, resumable replay loop that every replay-derived verb shares (relabel, obs).

A verb gives a `ReplayJob`: the function a worker runs on one episode's recorded states, what its shards depend
on, and how one shard's episodes become a table. The runner does the rest, the same for every verb:

- plans each steps part of a task into shards (consecutive episodes of one row group, `Shard`);
- skips the shards a previous, interrupted run finished (`dtdata.io.shards.ShardSet`, keyed by everything the
  results depend on);
- reads each row group once, with only the columns replay needs (`shard_inputs`);
- runs the per-episode work on the chosen engine in small batches (`batch_episodes`), results in input order;
- writes each finished shard to disk, reports progress, and re-raises a worker's error naming the episode's
  source file and demo.

What happens to the finished shards (the one transaction's writes) is the verb's: `ReplayRun` hands back the
plans, in order, and the shard set to read them from.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from itertools import groupby, islice
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import polars as pl
import pyarrow as pa

from dtdata import schemas as S
from dtdata.engines import get_engine
from dtdata.errors import DtdataError, InputError
from dtdata.io.manifest import FileEntry
from dtdata.io.shards import ShardSet
from dtdata.io.store import Store, column_to_numpy, episode_runs
from dtdata.progress import Progress
from dtdata.sim.replay import FIDELITY_KEYS, EpisodeInput

T = TypeVar("T")

MAX_BATCH = 16  # episodes per pool task at most (about 2k states, 0.2 s of replay)
#: the episodes columns the runner reads once per task
EPISODE_COLUMNS = [S.EPISODE, "source_file", "demo", "length", "model_sha256"]


@dataclass(frozen=True)
class Shard:
    """A resumable unit of work: consecutive episodes of one row group of one steps part."""

    id: str
    part: str
    row_group: int
    episodes: tuple[int, ...]


@dataclass(frozen=True)
class ReplayJob:
    """What a verb gives the runner.

    `per_episode(*args, (env_args, item))` runs in a worker on one episode (`item` is `to_item(EpisodeInput)`);
    it is passed to the workers, not looked up there, so a replacement set in this process reaches spawned and
    Ray workers too. `shard_result(results, shard)` turns one shard's results, in episode order, into the table
    and metadata kept for it. `prepare(sources)`, given one FileEntry per env source still to do, runs in this
    process before the work (usage errors, envs built for forked workers to inherit); `finish()` after it.
    """

    kind: str  # the shard folder's and the progress line's name: "relabel", "obs"
    key: dict[str, Any]  # everything a shard's contents depend on (`shard_key`)
    per_episode: Callable[..., Any]
    args: tuple[Any, ...]
    shard_result: Callable[[list[Any], Shard], tuple[pa.Table, dict[str, Any]]]
    shard_episodes: int
    engine: str = "local"
    workers: int = 1
    address: str | None = None
    inherit: bool = False  # fork local workers from this process (plain memory only: no GL, no torch)
    to_item: Callable[[EpisodeInput], Any] | None = None  # None: the EpisodeInput itself
    prepare: Callable[[list[FileEntry]], None] | None = None
    finish: Callable[[], None] | None = None
    error: type[DtdataError] | None = None  # a worker's DtdataError re-raised as this kind (None: its own)


@dataclass
class ReplayRun:
    plans: list[tuple[FileEntry, list[Shard]]]  # every part's shards, in the order their rows are written
    shards: ShardSet
    resumed: int  # shards a previous run had finished
    names: dict[int, tuple[str, str]] = field(default_factory=dict)  # episode -> (source file, demo)


def shard_key(store: Store, task: str, shard_episodes: int, **job: Any) -> dict[str, Any]:
    """Everything a shard's contents depend on: the task's files, the shard size, the store's conversion and
    what the job adds (its definitions, parameters, request). Change any of it and old shards are not reused."""
    files = [(f.name, f.part, f.episodes, f.steps) for f in store.meta(task).files()]
    return {**job, "task": task, "files": files, "shard_episodes": shard_episodes,
            "converted_at": store.converted_at}


def check_inputs(store: Store, task: str, eps: pl.DataFrame, why: str) -> None:
    """Every part has states and actions and every episode its recorded model; `why` ends the message."""
    specs = store.column_specs(task)
    for entry in store.meta(task).files():
        for col, ds in ((S.STATE, "states"), (S.ACTION, "actions")):
            if col not in specs or col not in store.part_columns(entry.part):
                raise InputError(f"missing dataset: {why}", file=entry.name, field=ds)
    missing = eps.filter(eps["model_sha256"].is_null())
    if missing.height:
        row = missing.row(0, named=True)
        raise InputError("missing attribute: replay needs the recorded model", file=row["source_file"],
                         episode=row["demo"], field="model_file")


def replay_task(store: Store, task: str, eps: pl.DataFrame, job: ReplayJob,
                progress: Progress | None = None) -> ReplayRun:
    """Run `job` over every episode of `task` not in a finished shard; `eps` holds EPISODE_COLUMNS."""
    meta = store.meta(task)
    names = {r[S.EPISODE]: (r["source_file"], r["demo"]) for r in eps.iter_rows(named=True)}
    shards = ShardSet(store.path, job.kind, job.key)
    resumed = shards.count()
    plans = [(entry, plan_shards(store, entry, job.shard_episodes)) for entry in meta.files()]
    todo = [(entry, sh) for entry, plan in plans for sh in plan if not shards.done(sh.id)]
    done = eps.height - sum(len(sh.episodes) for _, sh in todo)
    # one map over every file: the workers and their envs are built once per task, not once per file
    engine = get_engine(job.engine, workers=job.workers, address=job.address, inherit=job.inherit)  # usage first
    if job.prepare is not None:
        job.prepare(list({e.source: e for e, _ in todo}.values()))
    shas = dict(eps.select(S.EPISODE, "model_sha256").iter_rows())
    results = _run_all(store, task, todo, job, engine, shas)
    for entry, sh in todo:
        try:
            batch = [next(results) for _ in sh.episodes]
        except DtdataError as exc:
            file, demo = names.get(exc.episode, (entry.name, None)) if isinstance(exc.episode, int) \
                else (entry.name, None)
            raise (job.error or type(exc))(exc.message, file=file, episode=demo, field=exc.field) from exc
        shards.write(sh.id, *job.shard_result(batch, sh))
        done += len(sh.episodes)
        if progress:
            progress(f"{job.kind} {task}", done, eps.height)
    results.close()  # a worker pool shuts down here
    if job.finish is not None:
        job.finish()
    return ReplayRun(plans, shards, resumed, names)


def plan_shards(store: Store, entry: FileEntry, size: int) -> list[Shard]:
    out = []
    for rg, group in enumerate(store.iter_part_row_groups(entry.part, [S.EPISODE])):
        ids = group[S.EPISODE].to_numpy()
        order = [int(ids[lo]) for lo, _ in episode_runs(ids)]
        for k in range(0, len(order), size):
            out.append(Shard(f"{Path(entry.part).stem}-{entry.source}-{rg}-{k // size}", entry.part, rg,
                             tuple(order[k : k + size])))
    return out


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


def _run_all(store: Store, task: str, todo: list[tuple[FileEntry, Shard]], job: ReplayJob, engine: Any,
             shas: dict[int, str]) -> Iterator[Any]:
    meta = store.meta(task)
    env_of = {sh.id: meta.env_args(entry.source) for entry, sh in todo}
    inputs = shard_inputs(store, task, [sh for _, sh in todo], shas)
    to_item = job.to_item or (lambda ep: ep)
    size = batch_episodes(sum(len(sh.episodes) for _, sh in todo), job.workers)
    batches = ((env_of[sh_id], batch) for sh_id, group in groupby(inputs, lambda x: x[0].id)
               for batch in batched((to_item(ep) for _, ep in group), size))
    for batch in engine.map(run_batch, batches, args=(job.per_episode, job.args)):
        yield from batch


def run_batch(per_episode: Callable[..., T], args: tuple[Any, ...], item: tuple[dict[str, Any], list[Any]]) -> list[T]:
    """Consecutive episodes of one env_args (a shard or part of one), each through `per_episode`, in one call:
    one pool task for several episodes."""
    env_args, eps = item
    return [per_episode(*args, (env_args, ep)) for ep in eps]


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
