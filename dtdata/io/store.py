"""The Parquet store: manifest, episodes, models and steps tables, and all-or-nothing transactions.

Every change goes through a `Transaction`: the task folders it touches are built in a staging folder beside
them (unchanged files hard-linked, never rewritten), then, under the store's lock, re-based onto whatever
other commands committed meanwhile and swapped in as new snapshots, the manifest naming them written last
(io/commit.py). A `COMMITTED` marker in the staging folder makes the swap restartable: opening a store rolls an
interrupted commit forward, and discards a staging folder whose writer is gone.
"""

from __future__ import annotations

import copy
import json
import logging
import os
import shutil
import uuid
from collections.abc import Iterable, Iterator, Sequence
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.errors import StoreError
from dtdata.io import commit as C
from dtdata.io import rebase as RB
from dtdata.io.atomic import link_or_copy, partial_path, write_json_atomic, write_table_atomic
from dtdata.io.layout import STEPS_WRITE_OPTIONS, iter_file_steps
from dtdata.io.manifest import FileEntry, ManifestEdits, TaskMeta, converted_at, new_manifest, snapshot_name

log = logging.getLogger(__name__)

PENDING_PART = RB.PENDING_PART


class Store:
    """A dtdata store on disk. Cheap to open: reads the manifest only."""

    def __init__(self, path: Path, manifest: dict[str, Any]) -> None:
        self.path = path
        self.manifest = manifest

    # --- opening ---------------------------------------------------------------------------------------

    @classmethod
    def open(cls, path: str | Path) -> Store:
        path = Path(path)
        C.recover(path)
        mf = path / S.MANIFEST
        if not mf.is_file():
            raise StoreError(f"not a dtdata store (no {S.MANIFEST})", file=path)
        try:
            manifest = json.loads(mf.read_text())
        except json.JSONDecodeError as exc:
            raise StoreError(f"manifest is not valid JSON ({exc})", file=mf) from exc
        if manifest.get("format") != S.FORMAT_NAME:
            raise StoreError("manifest is not a dtdata manifest", file=mf, field="format")
        if manifest.get("format_version", 0) > S.FORMAT_VERSION:
            raise StoreError(
                f"format version {manifest['format_version']} is newer than this dtdata reads ({S.FORMAT_VERSION})",
                file=mf,
                field="format_version",
            )
        return cls(path, manifest)

    @classmethod
    def open_or_create(cls, path: str | Path) -> Store:
        path = Path(path)
        if path.exists() and not path.is_dir():
            raise StoreError("exists and is not a folder", file=path)
        C.recover(path)
        if (path / S.MANIFEST).exists():
            return cls.open(path)
        if path.exists() and any(p for p in path.iterdir() if not p.name.startswith(".")):
            raise StoreError("folder is not empty and is not a dtdata store", file=path)
        return cls(path, new_manifest())

    # --- reading ---------------------------------------------------------------------------------------

    @property
    def tasks(self) -> list[str]:
        return list(self.manifest["tasks"])

    def meta(self, task: str) -> TaskMeta:
        """The task's manifest entry, typed (io/manifest.py); raises naming the tasks there are."""
        return TaskMeta(task, self.task(task))

    @property
    def converted_at(self) -> str | None:
        """When a file was last converted into the store (None: never)."""
        return converted_at(self.manifest)

    def task(self, task: str) -> dict[str, Any]:
        """The task's raw manifest entry (the store's own layer; elsewhere `meta`)."""
        try:
            return self.manifest["tasks"][task]
        except KeyError:
            raise StoreError(f"has no task {task!r} (tasks: {', '.join(self.tasks) or 'none'})", file=self.path) from None

    def only_task(self) -> str:
        if len(self.tasks) != 1:
            raise StoreError(f"holds {len(self.tasks)} tasks ({', '.join(self.tasks)}); name one", file=self.path)
        return self.tasks[0]

    def task_dir(self, task: str) -> Path:
        """The folder of the task's snapshot this store object reads (the manifest it opened names it)."""
        return C.task_dir(self.path, self.manifest, task)

    def resolve(self, rel: str | Path) -> Path:
        """A store-relative path (`<task>/...`) in the snapshot this store object reads."""
        task, _, rest = Path(rel).as_posix().partition("/")
        return self.task_dir(task) / rest if rest else self.task_dir(task)

    def column_specs(self, task: str) -> dict[str, S.ColumnSpec]:
        return self.meta(task).columns

    def steps_schema(self, task: str) -> pa.Schema:
        """The union schema of a task's steps parts (pass it to readers: inference from one file drops columns)."""
        fields = [pa.field(S.EPISODE, pa.int64()), pa.field(S.STEP, pa.int32())]
        fields += [pa.field(c, spec.arrow_type) for c, spec in self.column_specs(task).items()]
        rewards = self.meta(task).rewards
        for name in rewards:
            fields.append(pa.field(S.reward_column(name), pa.float64()))
        if rewards:
            fields.append(pa.field(S.SUCCESS, pa.bool_()))
        for name in self.meta(task).current_returns():  # stale return columns are not offered to readers
            fields += S.returns_fields(name)
        return pa.schema(fields)

    def files(self, task: str, sources: Sequence[str] | None = None) -> list[FileEntry]:
        return self.meta(task).files(sources)

    def part_paths(self, task: str, sources: Sequence[str] | None = None) -> list[Path]:
        return [self.resolve(f.part) for f in self.files(task, sources)]

    def episodes(self, task: str, columns: Sequence[str] | None = None):
        """The episodes table of a task as a polars DataFrame."""
        import polars as pl

        path = self.task_dir(task) / S.EPISODES_FILE
        if not path.exists():
            raise StoreError("missing episodes table", file=self.path / task / S.EPISODES_FILE)
        return pl.read_parquet(path, columns=list(columns) if columns else None)

    def model_xml(self, task: str, sha256: str) -> str:
        return self.model_xmls(task, [sha256])[sha256]

    def model_xmls(self, task: str, shas: Iterable[str]) -> dict[str, str]:
        """Model XMLs by sha256, in one filtered read (Lift has one model per episode)."""
        want = sorted(set(shas))
        path = self.path / task / S.MODELS_FILE
        table = pq.read_table(self.task_dir(task) / S.MODELS_FILE, filters=[("model_sha256", "in", want)])
        found = dict(zip(table["model_sha256"].to_pylist(), table["model_xml"].to_pylist(), strict=True))
        missing = [s for s in want if s not in found]
        if missing:
            raise StoreError(f"no model with sha256 {missing[0][:12]}", file=path)
        return found

    def read_steps(
        self,
        task: str,
        columns: Sequence[str],
        *,
        episodes: Sequence[int] | None = None,
        sources: Sequence[str] | None = None,
    ) -> pa.Table:
        """Steps of a task: only the named columns (plus episode and step), only the named episodes.

        Any column may be named, heavy ones too: they are read from the frames parts and put beside the
        light columns row for row.
        """
        schema = self.steps_schema(task)
        missing = [c for c in columns if c not in schema.names]
        if missing:
            raise StoreError(f"has no steps column {missing[0]!r}", file=self.path / task, field=missing[0])
        entries = self.files(task, sources)
        cols = list(dict.fromkeys([S.EPISODE, S.STEP, *columns]))
        if not entries:
            return schema.empty_table().select(cols)
        if any(set(cols) & set(e.frames_columns) for e in entries):
            tables = [t for e in entries for t in self.iter_file_steps(e, cols[2:], episodes=episodes)]
            return pa.concat_tables(tables) if tables else schema.empty_table().select(cols)
        target = pa.schema([schema.field(c) for c in cols])
        wanted = None if episodes is None else np.unique(np.asarray(episodes, dtype=np.int64))
        tables = []
        # One ParquetFile a part, not a pyarrow dataset over all of them: pyarrow 25's multi-file dataset scan
        # leaves threads that abort the interpreter at exit ("terminate called without an active exception",
        # about one process in three; tests/test_store_exit.py).
        for entry in entries:
            table = _read_part(self.resolve(entry.part), cols, wanted)
            if table is not None:
                tables.append(_conform(table, target))
        return pa.concat_tables(tables) if tables else target.empty_table()

    def part_columns(self, part: str | Path) -> list[str]:
        """The columns a steps part holds (its Parquet schema's names)."""
        return pq.read_schema(self.resolve(part)).names

    def read_row_group(self, part: str | Path, index: int, columns: Sequence[str]) -> pa.Table:
        """One row group of a steps part (whole episodes): `episode` and those of `columns` the part holds."""
        pf = pq.ParquetFile(self.resolve(part))
        have = [c for c in columns if c in pf.schema_arrow.names and c != S.EPISODE]
        return pf.read_row_group(index, columns=[S.EPISODE, *have])

    def iter_part_row_groups(self, part: str | Path, columns: Sequence[str] | None = None) -> Iterator[pa.Table]:
        """A file's steps in order, given its steps part; each table holds whole episodes.

        Light columns only: the steps part's row groups, one table each. With heavy columns (or all columns,
        `columns=None`, of a file with frames): `iter_file_steps`.
        """
        entry = self._entry_of(str(part))
        heavy = entry.frames_columns if entry is not None else ()
        if heavy and (columns is None or set(columns) & set(heavy)):
            yield from self.iter_file_steps(entry, columns)
            return
        pf = pq.ParquetFile(self.resolve(part))
        for i in range(pf.num_row_groups):
            yield pf.read_row_group(i, columns=list(columns) if columns else None)

    def iter_file_steps(self, entry: FileEntry, columns: Sequence[str] | None = None, *,
                        episodes: Sequence[int] | None = None) -> Iterator[pa.Table]:
        """One file's steps in order, in tables of whole episodes, the named columns from wherever they live.

        Holds at most one row group of each part (of the columns asked for): see `layout.iter_file_steps`.
        """
        specs = self.column_specs(entry.task) if entry.frames_columns else {}
        yield from iter_file_steps(self.resolve, entry, specs, columns, episodes)

    def _entry_of(self, part: str) -> FileEntry | None:
        return next((f for t in self.tasks for f in self.meta(t).files() if f.part == part), None)

    # --- writing ---------------------------------------------------------------------------------------

    def transaction(self, command: str = "a command") -> Transaction:
        return Transaction(self, command)


class Transaction(ManifestEdits):
    """Stage changes to some task folders and the manifest; `commit()` swaps them in, all or nothing.

    `command` names the writer in the manifest's history, so a conflicting command can say who changed what.
    """

    def __init__(self, store: Store, command: str = "a command") -> None:
        self.store = store
        self.command = command
        self.base = copy.deepcopy(store.manifest)
        self.manifest = copy.deepcopy(store.manifest)
        self.id = uuid.uuid4().hex[:12]
        self.staging = store.path / f"{C.STAGING_PREFIX}{self.id}"
        self.touched: set[str] = set()
        self.read: dict[str, RB.Reads] = {}
        self._base_index: dict[str, dict[str, tuple[int, int]]] = {}
        self._new_store = not store.path.exists()
        self._reserved: list[tuple[int, int]] = []
        store.path.mkdir(parents=True, exist_ok=True)
        self._lock: Any = C.staging_lock(self.staging)  # held while this transaction lives: its folder is in use
        self._lock.acquire()
        C.pin_bases(self.staging, self.base)

    def __enter__(self) -> Transaction:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        self.abort()

    def touch(self, task: str) -> Path:
        """Stage a task folder for changes: its current files are hard-linked into the staging copy."""
        dst = self.staging / task
        if task not in self.touched:
            src = C.task_dir(self.store.path, self.base, task)
            self.staging.mkdir(parents=True, exist_ok=True)
            if src.exists():
                shutil.copytree(src, dst, copy_function=link_or_copy, ignore=shutil.ignore_patterns(".*"))
                if (src / S.EPISODES_FILE).exists():  # the base the episodes table is re-based from
                    link_or_copy(str(src / S.EPISODES_FILE), str(self._base_episodes(task)))
            else:
                dst.mkdir(parents=True)
            self._base_index[task] = RB.index(dst)
            self.touched.add(task)
        return dst

    def reads(self, task: str, *, rows: bool = True, columns: Iterable[str] = (), files: Iterable[str] = ()) -> None:
        """Declare what this transaction's result was computed from: a change there by another command
        committed meanwhile makes the commit fail instead of re-basing. `files` are store-relative paths."""
        r = self.read.setdefault(task, RB.Reads())
        r.rows |= rows
        r.columns |= set(columns)
        r.files |= {Path(f).as_posix().partition("/")[2] for f in files}

    def pending_part(self, task: str, source: str) -> str:
        """A new steps part's path; it gets its final name (the first free part number) at commit."""
        return S.steps_part_path(task, source, 0).replace("part-00000", f"{PENDING_PART}{uuid.uuid4().hex[:12]}")

    def reserve_episode_ids(self, n: int) -> int:
        """The first of `n` new store-wide episode ids, held for this transaction (given back if it aborts)."""
        first = C.reserve_episode_ids(self.store.path, int(self.manifest.get("next_episode", 0)), n)
        self._reserved.append((first, first + n))
        return first

    def _base_episodes(self, task: str) -> Path:
        return self.staging / f".base-{task}-{S.EPISODES_FILE}"

    def base_of(self, task: str) -> RB.TaskBase:
        """What this transaction staged `task` from (a task it touched), for re-basing it at commit."""
        episodes = self._base_episodes(task)
        return RB.TaskBase(self._base_index[task], episodes if episodes.exists() else None)

    def path_for(self, rel: str) -> Path:
        """A staged path to write to. An existing (hard-linked) file there is unlinked first, never truncated."""
        task = rel.split("/", 1)[0]
        self.touch(task)
        path = self.staging / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        if path.exists():
            path.unlink()
        return path

    def remove(self, rel: str) -> None:
        self.touch(rel.split("/", 1)[0])
        (self.staging / rel).unlink(missing_ok=True)

    def staged(self, rel: str) -> Path:
        return self.staging / rel

    def current(self, rel: str) -> Path:
        """Where a file is now: its staged copy once the task is touched, else the base snapshot's."""
        task, _, rest = rel.partition("/")
        return self.staging / rel if task in self.touched else C.task_dir(self.store.path, self.base, task) / rest

    def set_step_columns(self, part: str, columns: dict[str, pa.ChunkedArray | pa.Array]) -> None:
        """Rewrite one steps part with these columns added (or replaced), aligned row for row with the part.

        Works a row group at a time, keeping the row groups as they were (each holds whole episodes); the next
        group is read and decoded by a thread while this one is encoded and written (both release the GIL).
        """
        src = pq.ParquetFile(self.current(part))
        n = src.metadata.num_rows
        for name, col in columns.items():
            if len(col) != n:
                raise StoreError(f"new column has {len(col)} rows, the part has {n}", file=part, field=name)
        chunks = {k: (v if isinstance(v, pa.ChunkedArray) else pa.chunked_array([v])) for k, v in columns.items()}
        keep = [f for f in src.schema_arrow if f.name not in columns]
        schema = pa.schema(keep + [pa.field(k, v.type) for k, v in chunks.items()])
        tmp = partial_path(self.staging / "steps.parquet")
        self.touch(part.split("/", 1)[0])
        lo = 0
        names = [f.name for f in keep]
        with pq.ParquetWriter(tmp, schema, **STEPS_WRITE_OPTIONS) as writer, \
                ThreadPoolExecutor(1, thread_name_prefix="dtdata-read") as reader:
            ahead = reader.submit(src.read_row_group, 0, columns=names) if src.num_row_groups else None
            for i in range(src.num_row_groups):
                group = ahead.result()
                if i + 1 < src.num_row_groups:
                    ahead = reader.submit(src.read_row_group, i + 1, columns=names)
                for name, col in chunks.items():
                    group = group.append_column(name, col.slice(lo, group.num_rows))
                writer.write_table(group, row_group_size=max(1, group.num_rows))
                lo += group.num_rows
        os.replace(tmp, self.path_for(part))

    def set_episode_columns(self, task: str, table: pa.Table) -> None:
        """Add or replace episodes columns; `table` has an `episode` column and one row per episode."""
        rel = f"{task}/{S.EPISODES_FILE}"
        eps = pq.read_table(self.current(rel))
        new = [c for c in table.column_names if c != S.EPISODE]
        base = eps.drop_columns([c for c in new if c in eps.column_names])
        ids = table.column(S.EPISODE).combine_chunks()
        if pc.count_distinct(ids).as_py() != len(ids):
            raise StoreError("episode ids are not unique in the new columns", file=rel, field=S.EPISODE)
        # aligned by position, not Table.join: Acero's joins refuse list columns such as filter_keys
        pos = pc.index_in(eps.column(S.EPISODE), value_set=ids)
        joined = base
        for c in new:
            joined = joined.append_column(table.schema.field(c), table.column(c).take(pos))
        joined = joined.sort_by(S.EPISODE)
        order = [c for c in eps.column_names if c not in new] + new
        write_table_atomic(joined.select(order), self.path_for(rel))

    def episode_column_names(self, task: str) -> list[str]:
        """The episodes columns as staged so far."""
        return pq.read_schema(self.current(f"{task}/{S.EPISODES_FILE}")).names

    def drop_episode_columns(self, task: str, names: Sequence[str]) -> None:
        rel = f"{task}/{S.EPISODES_FILE}"
        eps = pq.read_table(self.current(rel))
        drop = [c for c in names if c in eps.column_names]
        if drop:
            write_table_atomic(eps.drop_columns(drop), self.path_for(rel))

    def commit(self) -> Store:
        """Under the store's lock: re-base onto commits made meanwhile, then swap in (see io/commit.py)."""
        root = self.store.path
        lock = C.acquire_store_lock(root)
        try:
            C.recover_locked(root)
            theirs = C.read_manifest(root) or self.base
            final = RB.rebase_transaction(self, theirs)
            self.staging.mkdir(parents=True, exist_ok=True)
            write_json_atomic(self.staging / S.MANIFEST, final)
            marker = {"tasks": {t: snapshot_name(final, t) for t in sorted(self.touched)}}
            (self.staging / C.COMMITTED).write_text(json.dumps(marker) + "\n")
            C.roll_forward(root, self.staging)
            shutil.rmtree(self.staging, ignore_errors=True)
            C.collect(root, final)
        finally:
            lock.release()
        self.store.manifest = final
        self._close()
        return self.store

    def abort(self) -> None:
        if self._lock is None:
            return
        if not (self.staging / C.COMMITTED).exists():
            shutil.rmtree(self.staging, ignore_errors=True)
        self._close()
        for first, end in reversed(self._reserved):
            C.release_episode_ids(self.store.path, first, end)
        if self._new_store:
            C.cleanup_new_store(self.store.path)

    def _close(self) -> None:
        if self._lock is None:
            return
        if not (self.staging / C.COMMITTED).exists():
            shutil.rmtree(self.staging, ignore_errors=True)
            Path(self._lock.lock_file).unlink(missing_ok=True)
        self._lock.release()
        self._lock = None


def to_arrow(arr: np.ndarray, width: int | None) -> pa.Array:
    """(N, *shape) numpy -> Arrow: scalars as they are, anything wider as a fixed-size list (zero-copy)."""
    if width is None:
        return pa.array(arr)
    flat = np.ascontiguousarray(arr).reshape(-1)
    return pa.FixedSizeListArray.from_arrays(pa.array(flat), width)


def column_to_numpy(col: pa.ChunkedArray | pa.Array, shape: tuple[int, ...] | None = None) -> np.ndarray:
    """A steps column back to numpy: scalars as [N], fixed-size lists as [N, *shape] (default [N, width])."""
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) else col
    if not pa.types.is_fixed_size_list(arr.type):
        return arr.to_numpy(zero_copy_only=False)
    return arr.flatten().to_numpy(zero_copy_only=False).reshape(len(arr), *(shape or (arr.type.list_size,)))


def episode_runs(ids: np.ndarray) -> list[tuple[int, int]]:
    """(start, end) row ranges of the runs of equal episode ids in a steps table (whole episodes in order)."""
    if len(ids) == 0:
        return []
    cuts = (np.flatnonzero(np.diff(ids)) + 1).tolist()
    return list(zip([0, *cuts], [*cuts, len(ids)], strict=True))


def _read_part(path: Path, columns: Sequence[str], episodes: np.ndarray | None) -> pa.Table | None:
    """A steps part's `columns` (those it holds), only the rows of `episodes` (sorted ids; None: all): the row
    groups whose episode statistics cannot hold one are not read. None when nothing is left."""
    pf = pq.ParquetFile(path)
    have = set(pf.schema_arrow.names)
    groups = list(range(pf.num_row_groups))
    if episodes is not None:
        index = pf.schema_arrow.get_field_index(S.EPISODE)
        groups = [g for g in groups if _may_hold(pf.metadata.row_group(g).column(index).statistics, episodes)]
    if not groups:
        return None
    table = pf.read_row_groups(groups, columns=[c for c in columns if c in have])
    if episodes is not None:
        table = table.filter(pc.is_in(table[S.EPISODE], value_set=pa.array(episodes)))
    return table if table.num_rows else None


def _may_hold(stats: Any, episodes: np.ndarray) -> bool:
    """Whether a row group with these episode statistics may hold one of `episodes` (sorted)."""
    if stats is None or not stats.has_min_max:
        return True
    i = int(np.searchsorted(episodes, stats.min, side="left"))
    return i < len(episodes) and episodes[i] <= stats.max


def _conform(table: pa.Table, schema: pa.Schema) -> pa.Table:
    """`table` as `schema`: its columns in the schema's order and types, a column it lacks as nulls."""
    arrays = [table[f.name] if f.name in table.column_names else pa.nulls(table.num_rows, f.type) for f in schema]
    return pa.Table.from_arrays(arrays, schema=schema) if table.schema != schema else table
