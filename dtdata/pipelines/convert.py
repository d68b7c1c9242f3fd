"""`dtdata convert`: robomimic HDF5 files into the store, losslessly, in one all-or-nothing transaction.

A file already converted with the same content (its sha256, kept in the manifest) is skipped, keeping its
episode ids, relabelled rewards, quality and selections; `force` converts it again. A changed file replaces
the episodes it brought before.
"""

from __future__ import annotations

import hashlib
import json
import logging
import re
import time
import uuid
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.errors import ConfigError, InputError
from dtdata.io import robomimic as rm
from dtdata.io.layout import FRAMES_CODEC, GroupWriter, to_blob
from dtdata.io.store import Store, Transaction, new_task_manifest, to_arrow, write_table_atomic

log = logging.getLogger(__name__)

Progress = Callable[[str, int, int], None]  # (file name, demos done, demos in file)

#: demo attributes that the store holds in columns or tables of their own rather than in h5_attrs
_MODEL_ATTR = "model_file"


@dataclass(frozen=True)
class ConvertConfig:
    files: tuple[Path, ...]
    out: Path
    source: str = "auto"
    batch_rows: int = 65_536  # a row group holds whole episodes, about this many rows at most
    row_group_bytes: int = S.ROW_GROUP_BYTES  # ... and at most this many bytes, unless one episode is larger
    force: bool = False  # convert files again even when the store holds them unchanged

    def __post_init__(self) -> None:
        if not self.files:
            raise ConfigError("no input files given")
        if self.source != "auto" and self.source not in S.SOURCES:
            raise ConfigError(f"--source must be auto or one of {', '.join(S.SOURCES)}, got {self.source!r}")
        if self.batch_rows < 1:
            raise ConfigError(f"batch_rows must be >= 1, got {self.batch_rows}")
        if self.row_group_bytes < 1:
            raise ConfigError(f"row_group_bytes must be >= 1, got {self.row_group_bytes}")
        names = [Path(f).name for f in self.files]
        dup = {n for n in names if names.count(n) > 1}
        if dup:
            raise ConfigError(f"two input files share the name {sorted(dup)[0]!r}; the store keys files by name")


@dataclass(frozen=True)
class FileSummary:
    file: str
    task: str
    source: str
    episodes: int
    steps: int
    bytes_read: int
    seconds: float
    replaced: bool
    skipped: bool = False  # already in the store with the same sha256


@dataclass(frozen=True)
class ConvertResult:
    store: Path
    files: list[FileSummary] = field(default_factory=list)

    @property
    def seconds(self) -> float:
        return sum(f.seconds for f in self.files)


def detect_source(path: Path, meta: rm.FileMeta) -> str | None:
    """The tier from the file's path (robomimic: `lift/ph/low_dim.hdf5`; generated: `lift_ph.hdf5`) or masks."""
    tokens: set[str] = set()
    for part in path.resolve().parts[-3:]:
        tokens.update(re.split(r"[^a-z0-9]+", part.lower()))
    found = tokens & set(S.SOURCES)
    if len(found) == 1:
        return found.pop()
    if {"better", "okay", "worse"} & set(meta.masks):
        return "mh"
    return None


def run(config: ConvertConfig, progress: Progress | None = None) -> ConvertResult:

    store = Store.open_or_create(config.out)
    summaries: list[FileSummary] = []
    with store.transaction("convert") as txn:
        for path in config.files:
            path = Path(path)
            t0 = time.perf_counter()
            # the content hash decides a skip only when the store holds a file of this name; otherwise it is
            # computed beside the conversion (hashing releases the GIL) and recorded after it
            hashing = _hash_beside(path) if path.is_file() and (config.force or not _named(store, path)) else None
            sha = None if hashing is not None or not path.is_file() else file_sha256(path)
            same = None if config.force or sha is None else _unchanged(store, path, sha)
            if same is not None:
                log.info("%s is in the store unchanged (sha256 %s): skipped", path.name, sha[:12])
                summaries.append(FileSummary(path.name, same[0], same[1]["source"], same[1]["episodes"],
                                             same[1]["steps"], 0, time.perf_counter() - t0, False, True))
                continue
            with rm.RobomimicReader(path) as reader:
                source = config.source if config.source != "auto" else detect_source(path, reader.meta)
                if source is None:
                    raise InputError(
                        "cannot tell the source tier (ph, mh or mg) from the file name or its masks; pass --source",
                        file=path,
                    )
                task = S.task_of(reader.meta.env_args["env_name"])
                summaries.append(_convert_file(txn, reader, task, source, config, progress, t0))
                txn.manifest["tasks"][task]["files"][-1]["sha256"] = sha if hashing is None else hashing.result()
        if all(s.skipped for s in summaries):
            return ConvertResult(store=store.path, files=summaries)
        txn.manifest["provenance"]["converted_at"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
        txn.commit()
    return ConvertResult(store=store.path, files=summaries)


def file_sha256(path: Path, chunk: int = 1 << 22) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            digest.update(block)
    return digest.hexdigest()


def _named(store: Store, path: Path) -> bool:
    return any(entry["name"] == path.name for task in store.tasks for entry in store.files(task))


def _hash_beside(path: Path) -> Future[str]:
    """file_sha256 of `path` in a thread of its own (it holds only its read buffer)."""
    pool = ThreadPoolExecutor(1, thread_name_prefix="dtdata-sha256")
    try:
        return pool.submit(file_sha256, path)
    finally:
        pool.shutdown(wait=False)


def _unchanged(store: Store, path: Path, sha: str) -> tuple[str, dict[str, Any]] | None:
    """(task, file entry) of a file the store holds with this content, under this name."""
    for task in store.tasks:
        for entry in store.files(task):
            if entry["name"] == path.name and entry.get("sha256") == sha:
                return task, entry
    return None


def _convert_file(
    txn: Transaction,
    reader: rm.RobomimicReader,
    task: str,
    source: str,
    config: ConvertConfig,
    progress: Progress | None,
    t0: float,
) -> FileSummary:
    meta, path = reader.meta, reader.path
    tasks = txn.manifest["tasks"]
    tm = tasks.setdefault(task, new_task_manifest(meta.env_args["env_name"]))
    tm["sources"].setdefault(source, {"env_args": meta.env_args})
    # relabelled rewards and quality are dropped below: a relabel committed meanwhile must not slip past that
    txn.reads(task, rows=False, files=[f["part"] for f in tm["files"]])
    old = next((f for f in tm["files"] if f["name"] == path.name), None)
    if old is not None:
        tm["files"].remove(old)
        txn.remove(old["part"])
        if old.get("frames"):
            txn.remove(old["frames"]["part"])
    part = txn.pending_part(task, source)
    tm["rows"] = uuid.uuid4().hex[:12]  # the episodes changed: selections made before are stale
    if tm["rewards"]:
        log.warning("task %s gained episodes: its relabelled rewards and quality are dropped; re-run relabel", task)
        tm["rewards"] = {}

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
                _merge_columns(tm, specs, path, demo.name)
                writers = _Writers(txn, part, specs, config)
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
    txn.manifest["next_episode"] = next_id
    tm["files"].append(_file_entry(meta, path, source, part, len(ep_rows), steps))
    if writers is not None and writers.heavy:
        tm["files"][-1]["frames"] = {"part": S.frames_part_path(part), "columns": writers.heavy}
        txn.manifest["format_version"] = S.FORMAT_VERSION  # an older store now holds a frames part
    _write_episodes(txn, task, path.name, ep_rows)
    _write_models(txn, task, models)
    return FileSummary(
        path.name, task, source, len(ep_rows), steps, path.stat().st_size, time.perf_counter() - t0, old is not None
    )


def _specs_of(demo: rm.Demo) -> dict[str, S.ColumnSpec]:
    specs = {}
    for ds_path, arr in demo.datasets.items():
        col = S.column_for_dataset(ds_path)
        specs[col] = S.ColumnSpec(col, ds_path, arr.dtype.str, tuple(int(x) for x in arr.shape[1:]))
    order = [S.ACTION, S.STATE, S.REWARD, S.DONE]
    return dict(sorted(specs.items(), key=lambda kv: (order.index(kv[0]) if kv[0] in order else len(order), kv[0])))


def _merge_columns(tm: dict[str, Any], specs: dict[str, S.ColumnSpec], path: Path, demo: str) -> None:
    """One dataset root cannot mix widths or types of a column: files of one task must agree."""
    for col, spec in specs.items():
        have = tm["columns"].get(col)
        if have is None:
            tm["columns"][col] = spec.to_dict()
        elif S.ColumnSpec.from_dict(have) != spec:
            raise InputError(
                f"dtype/shape {spec.dtype}{list(spec.shape)} differs from {have['dtype']}{have['shape']} "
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

    def __init__(self, txn: Transaction, part: str, specs: dict[str, S.ColumnSpec], config: ConvertConfig) -> None:
        self.heavy = [c for c, s in specs.items() if S.is_heavy(s.dtype, s.shape)]
        schema = _schema(specs)
        self.light_names = [n for n in schema.names if n not in self.heavy]
        # each part written by a thread of its own while the next episodes are read
        bounds = {"max_bytes": config.row_group_bytes, "max_rows": config.batch_rows, "background": True}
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
        for w in (self.light, self.frames):
            if w is not None:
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


def _file_entry(meta: rm.FileMeta, path: Path, source: str, part: str, episodes: int, steps: int) -> dict[str, Any]:
    return {
        "name": path.name,
        "source": source,
        "part": part,
        "episodes": episodes,
        "steps": steps,
        "bytes": path.stat().st_size,
        "root_attrs": rm.encode_attrs(meta.root_attrs),
        "data_attrs": rm.encode_attrs(meta.data_attrs),
        "masks": {k: rm.encode_attr(v) for k, v in meta.masks.items()},
        "extra": {k: rm.encode_attr(v) for k, v in meta.extra.items()},
        "extra_attrs": {k: rm.encode_attrs(v) for k, v in meta.extra_attrs.items()},
    }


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
