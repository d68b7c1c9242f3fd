"""`dtdata convert`: robomimic HDF5 files into the store, losslessly, in one all-or-nothing transaction.

A file already converted with the same content (its sha256, kept in the manifest) is skipped, keeping its
episode ids, relabelled rewards, quality and selections; `force` converts it again. A changed file replaces
the episodes it brought before.
"""

from __future__ import annotations

import logging
import re
import time
from dataclasses import KW_ONLY, dataclass, field
from pathlib import Path

from dtdata import schemas as S
from dtdata.errors import ConfigError, InputError
from dtdata.io import digest
from dtdata.io import robomimic as rm
from dtdata.io.ingest import add_robomimic_file
from dtdata.io.manifest import FileEntry
from dtdata.io.store import Store
from dtdata.progress import Progress

log = logging.getLogger(__name__)

__all__ = ["ConvertConfig", "ConvertResult", "FileSummary", "detect_source", "run"]


@dataclass(frozen=True)
class ConvertConfig:
    files: tuple[Path, ...]
    out: Path
    _: KW_ONLY  # the options are keyword-only
    source: str = "auto"
    batch_rows: int = S.ROW_GROUP_ROWS  # a row group holds whole episodes, about this many rows at most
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
            # the content hash (on digest's thread, perhaps started before this command's imports) decides a
            # skip only when the store holds a file of this name; otherwise the conversion goes on beside it and
            # it is recorded after. A path that is not a file is the reader's to report.
            hashing = digest.start(path) if path.is_file() else None
            sha = hashing.result() if hashing is not None and not config.force and _named(store, path) else None
            same = None if sha is None else _unchanged(store, path, sha)
            if same is not None:
                log.info("%s is in the store unchanged (sha256 %s): skipped", path.name, sha[:12])
                summaries.append(FileSummary(path.name, same.task, same.source, same.episodes, same.steps, 0,
                                             time.perf_counter() - t0, False, True))
                continue
            with rm.RobomimicReader(path) as reader:
                source = config.source if config.source != "auto" else detect_source(path, reader.meta)
                if source is None:
                    raise InputError(
                        "cannot tell the source tier (ph, mh or mg) from the file name or its masks; pass --source",
                        file=path,
                    )
                added = add_robomimic_file(txn, reader, source, batch_rows=config.batch_rows,
                                           row_group_bytes=config.row_group_bytes, progress=progress)
                if hashing is not None:  # done already when it decided the skip
                    txn.set_file_sha256(added.task, added.name, hashing.result())
                summaries.append(FileSummary(added.name, added.task, added.source, added.episodes, added.steps,
                                             added.bytes_read, time.perf_counter() - t0, added.replaced))
        if all(s.skipped for s in summaries):
            return ConvertResult(store=store.path, files=summaries)
        txn.stamp_converted()
        txn.commit()
    return ConvertResult(store=store.path, files=summaries)


def _named(store: Store, path: Path) -> bool:
    return any(store.meta(task).file(path.name) is not None for task in store.tasks)


def _unchanged(store: Store, path: Path, sha: str) -> FileEntry | None:
    """The entry of a file the store holds with this content, under this name."""
    for task in store.tasks:
        entry = store.meta(task).file(path.name)
        if entry is not None and entry.sha256 == sha:
            return entry
    return None
