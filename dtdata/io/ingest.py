"""Adding a robomimic file to a store transaction: its steps (light columns in a steps part, camera frames in a
frames part), its episodes rows, its models and its manifest entry, losslessly.

`add_robomimic_file` is the one way a file gets into a store: `dtdata convert` calls it for dataset files (ph,
mh, mg) and `dtdata evaluate` for the rollouts it records (source `eval`). It holds one demo in memory at a
time, plus a row group of each part.
"""

from __future__ import annotations

import hashlib
import json
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.errors import InputError
from dtdata.io import robomimic as rm
from dtdata.io.atomic import write_table_atomic
from dtdata.io.layout import FRAMES_CODEC, GroupWriter, to_blob
from dtdata.io.manifest import FileEntry
from dtdata.io.store import Transaction, to_arrow
from dtdata.progress import Progress

log = logging.getLogger(__name__)


#: demo attributes that the store holds in columns or tables of their own rather than in h5_attrs
_MODEL_ATTR = "model_file"


@dataclass(frozen=True)
class AddedFile:
    """What `add_robomimic_file` staged: the file's task, counts, and the entry it recorded."""

    name: str
    task: str
    source: str
    episodes: int
    steps: int
    bytes_read: int
    replaced: bool  # the store held a file of this name before
    entry: FileEntry


def add_robomimic_file(txn: Transaction, reader: rm.RobomimicReader, source: str, *, task: str | None = None,
                       batch_rows: int = S.ROW_GROUP_ROWS, row_group_bytes: int = S.ROW_GROUP_BYTES,
                       progress: Progress | None = None) -> AddedFile:
    """Stage one robomimic file in a transaction as a file of `source` (any source: a tier, or `eval`).

    A file of the same name already there is replaced (its episodes, parts and models dropped). The task's
    relabelled rewards are dropped (the task gained episodes) and its selections go stale. `task` defaults to
    the store's task of the file's env. (convert records the file's content hash in the entry afterwards.)
    """
    meta, path = reader.meta, reader.path
    task = task or S.task_of(meta.env_args["env_name"])
    txn.ensure_task(task, meta.env_args["env_name"])
    txn.add_source(task, source, meta.env_args)
    # relabelled rewards and quality are dropped below: a relabel committed meanwhile must not slip past that
    txn.reads(task, rows=False, files=[f.part for f in txn.meta(task).files()])
    old = txn.forget_file(task, path.name)
    if old is not None:
        txn.remove(old.part)
        if old.frames_part:
            txn.remove(old.frames_part)
    part = txn.pending_part(task, source)
    txn.episodes_changed(task)
    if txn.meta(task).rewards:
        log.warning("task %s gained episodes: its relabelled rewards and quality are dropped; re-run relabel", task)
        txn.clear_rewards(task)

    specs: dict[str, S.ColumnSpec] | None = None
    writers: _Writers | None = None
    ep_rows: list[dict[str, Any]] = []
    models: dict[str, str] = {}
    steps = 0
    next_id = txn.reserve_episode_ids(len(meta.demo_names))
    membership = _mask_membership(meta)
    try:
        for i, demo in enumerate(reader.iter_demos()):  # one demo in memory, plus a row group of each part
            if specs is None:
                specs = _specs_of(demo)
                _merge_columns(txn, task, specs, path, demo.name)
                writers = _Writers(txn, part, specs, batch_rows, row_group_bytes)
            table = _demo_table(demo, specs, next_id, path)
            ep_rows.append(_episode_row(demo, next_id, task, source, path.name, i, membership, models))
            next_id += 1
            steps += table.num_rows
            writers.add(table)
            del demo, table
            if progress:
                progress(path.name, i + 1, len(meta.demo_names))
        if writers is not None:
            writers.close()
    except BaseException:
        if writers is not None:
            writers.discard()
        raise
    txn.set_next_episode(next_id)
    heavy = tuple(writers.heavy) if writers is not None else ()
    entry = _file_entry(meta, path, source, part, len(ep_rows), steps, heavy)
    txn.add_file(task, entry)
    _write_episodes(txn, task, path.name, ep_rows)
    _write_models(txn, task, models)
    return AddedFile(path.name, task, source, len(ep_rows), steps, path.stat().st_size, old is not None,
                     entry)


def _specs_of(demo: rm.Demo) -> dict[str, S.ColumnSpec]:
    specs = {}
    for ds_path, arr in demo.datasets.items():
        col = S.column_for_dataset(ds_path)
        specs[col] = S.ColumnSpec(col, ds_path, arr.dtype.str, tuple(int(x) for x in arr.shape[1:]))
    order = [S.ACTION, S.STATE, S.REWARD, S.DONE]
    return dict(sorted(specs.items(), key=lambda kv: (order.index(kv[0]) if kv[0] in order else len(order), kv[0])))


def _merge_columns(txn: Transaction, task: str, specs: dict[str, S.ColumnSpec], path: Path, demo: str) -> None:
    """One dataset root cannot mix widths or types of a column: files of one task must agree."""
    for col, spec in specs.items():
        have = txn.column_spec(task, col)
        if have is None:
            txn.set_column_spec(task, spec)
        elif have != spec:
            raise InputError(
                f"dtype/shape {spec.dtype}{list(spec.shape)} differs from {have.dtype}{list(have.shape)} "
                "already in the store for this task",
                file=path,
                episode=demo,
                field=spec.dataset,
            )


def _schema(specs: dict[str, S.ColumnSpec]) -> pa.Schema:
    fields = [pa.field(S.EPISODE, pa.int64()), pa.field(S.STEP, pa.int32())]
    return pa.schema(fields + [pa.field(c, s.arrow_type) for c, s in specs.items()])


def _demo_table(demo: rm.Demo, specs: dict[str, S.ColumnSpec], episode: int, path: Path) -> pa.Table:
    if set(demo.datasets) != {s.dataset for s in specs.values()}:
        extra = sorted(set(demo.datasets) - {s.dataset for s in specs.values()})
        missing = sorted({s.dataset for s in specs.values()} - set(demo.datasets))
        what = f"dataset not in the file's first demo: {extra[0]}" if extra else f"missing dataset {missing[0]}"
        raise InputError(what, file=path, episode=demo.name, field=(extra or missing)[0])
    n = demo.length
    cols = {S.EPISODE: pa.array(np.full(n, episode, np.int64)), S.STEP: pa.array(np.arange(n, dtype=np.int32))}
    for col, spec in specs.items():
        arr = demo.datasets[spec.dataset]
        if arr.dtype.str != spec.dtype or tuple(arr.shape[1:]) != spec.shape:
            raise InputError(
                f"dtype/shape {arr.dtype.str}{list(arr.shape[1:])} differs from the file's first demo "
                f"({spec.dtype}{list(spec.shape)})",
                file=path,
                episode=demo.name,
                field=spec.dataset,
            )
        cols[col] = to_arrow(arr, spec.width)
    return pa.table(cols, schema=_schema(specs))


class _Writers:
    """A file's steps part (light columns) and, when it has heavy columns, its frames part, written side by side."""

    def __init__(self, txn: Transaction, part: str, specs: dict[str, S.ColumnSpec], batch_rows: int,
                 row_group_bytes: int) -> None:
        self.heavy = [c for c, s in specs.items() if S.is_heavy(s.dtype, s.shape)]
        schema = _schema(specs)
        self.light_names = [n for n in schema.names if n not in self.heavy]
        # each part written by a thread of its own while the next episodes are read
        bounds = {"max_bytes": row_group_bytes, "max_rows": batch_rows, "background": True}
        self.light = GroupWriter(txn.path_for(part), pa.schema([schema.field(n) for n in self.light_names]),
                                 **bounds)
        self.frames = None
        if self.heavy:
            self.nbytes = {c: int(np.prod(specs[c].shape)) * np.dtype(specs[c].dtype).itemsize for c in self.heavy}
            fields = [schema.field(n) for n in S.STEP_KEY_COLUMNS]
            fields += [pa.field(c, pa.binary(self.nbytes[c])) for c in self.heavy]
            # frames: one binary value per step; no dictionary pages or statistics (pixels do not repeat by row)
            codecs = {**{c: "zstd" for c in S.STEP_KEY_COLUMNS}, **{c: FRAMES_CODEC for c in self.heavy}}
            self.frames = GroupWriter(txn.path_for(S.frames_part_path(part)), pa.schema(fields), **bounds,
                                      compression=codecs, use_dictionary=False, write_statistics=False)

    def add(self, table: pa.Table) -> None:
        self.light.add(table.select(self.light_names))
        if self.frames is not None:
            blobs = [to_blob(table[c], self.nbytes[c]) for c in self.heavy]
            self.frames.add(pa.table([table[S.EPISODE], table[S.STEP], *blobs],
                                     names=[*S.STEP_KEY_COLUMNS, *self.heavy]))

    def close(self) -> None:
        writers = [w for w in (self.light, self.frames) if w is not None]
        for w in writers:  # both parts' last row groups are written at once, each by its own thread
            w.flush()
        for w in writers:
            w.close()

    def discard(self) -> None:
        for w in (self.light, self.frames):
            if w is not None:
                w.discard()


def _mask_membership(meta: rm.FileMeta) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for mask, names in meta.masks.items():
        for name in rm.mask_names(names):
            out.setdefault(name, []).append(mask)
    return out


def _episode_row(
    demo: rm.Demo,
    episode: int,
    task: str,
    source: str,
    file_name: str,
    index: int,
    membership: dict[str, list[str]],
    models: dict[str, str],
) -> dict[str, Any]:
    attrs = dict(demo.attrs)
    model = attrs.pop(_MODEL_ATTR, None)
    sha = None
    model_kind = None
    if model is not None:
        model_kind = "bytes" if isinstance(model, bytes | np.bytes_) else "str"
        xml = bytes(model).decode() if model_kind == "bytes" else str(model)
        sha = hashlib.sha256(xml.encode()).hexdigest()
        models.setdefault(sha, xml)
    ep_meta = attrs.get("ep_meta")
    if isinstance(ep_meta, bytes | np.bytes_):
        ep_meta = bytes(ep_meta).decode(errors="replace")
    h5_attrs = {
        "attrs": rm.encode_attrs(attrs),
        "model_file": model_kind,
        "dataset_attrs": {k: rm.encode_attrs(v) for k, v in demo.dataset_attrs.items()},
        "group_attrs": {k: rm.encode_attrs(v) for k, v in demo.group_attrs.items()},
    }
    return {
        "episode": episode,
        "task": task,
        "source": source,
        "demo": demo.name,
        "demo_index": index,
        "source_file": file_name,
        "length": demo.length,
        "filter_keys": membership.get(demo.name, []),
        "model_sha256": sha,
        "ep_meta": None if ep_meta is None else str(ep_meta),
        "h5_attrs": json.dumps(h5_attrs, separators=(",", ":")),
    }


def _file_entry(meta: rm.FileMeta, path: Path, source: str, part: str, episodes: int, steps: int,
                heavy: tuple[str, ...]) -> FileEntry:
    """The manifest's entry for a converted file; `heavy`: the columns written to its frames part."""
    return FileEntry(
        path.name, source, part, episodes, steps, bytes=path.stat().st_size,
        frames_part=S.frames_part_path(part) if heavy else None, frames_columns=heavy,
        raw={
            "root_attrs": rm.encode_attrs(meta.root_attrs),
            "data_attrs": rm.encode_attrs(meta.data_attrs),
            "masks": {k: rm.encode_attr(v) for k, v in meta.masks.items()},
            "extra": {k: rm.encode_attr(v) for k, v in meta.extra.items()},
            "extra_attrs": {k: rm.encode_attrs(v) for k, v in meta.extra_attrs.items()},
        },
    )


def _write_episodes(txn: Transaction, task: str, file_name: str, rows: list[dict[str, Any]]) -> None:
    rel = f"{task}/{S.EPISODES_FILE}"
    new = pa.Table.from_pylist(rows, schema=S.EPISODES_BASE_SCHEMA)
    staged = txn.touch(task) / S.EPISODES_FILE
    if staged.exists():
        old = pq.read_table(staged).select(S.EPISODES_BASE_SCHEMA.names).cast(S.EPISODES_BASE_SCHEMA)
        import pyarrow.compute as pc

        old = old.filter(pc.not_equal(old["source_file"], file_name))
        new = pa.concat_tables([old, new])
    new = new.sort_by([("episode", "ascending")])
    write_table_atomic(new, txn.path_for(rel))


def _write_models(txn: Transaction, task: str, models: dict[str, str]) -> None:
    """Add the file's models; drop those no episode uses any more (a replaced file's)."""
    staged = txn.touch(task) / S.MODELS_FILE
    have: dict[str, str] = {}
    if staged.exists():
        t = pq.read_table(staged)
        have = dict(zip(t["model_sha256"].to_pylist(), t["model_xml"].to_pylist(), strict=True))
    used = set(pq.read_table(staged.with_name(S.EPISODES_FILE), columns=["model_sha256"])["model_sha256"].to_pylist())
    keep = {k: v for k, v in {**have, **models}.items() if k in used}
    if keep == have:
        return
    have = keep
    table = pa.table({"model_sha256": list(have), "model_xml": list(have.values())}, schema=S.MODELS_SCHEMA)
    write_table_atomic(table, txn.path_for(f"{task}/{S.MODELS_FILE}"))
