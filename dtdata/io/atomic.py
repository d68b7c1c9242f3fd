"""Writing a file so that readers see the old one or the new one, never half of either.

Every file dtdata writes in place goes through `atomic_path`: the content is written to a partial file beside
the target (`.<name>.<8 hex>.partial`, one scheme everywhere, so a crash leaves only dot-files that nothing
reads), then renamed over the target. Imports nothing heavy: pyarrow only inside `write_table_atomic`.
"""

from __future__ import annotations

import json
import os
import shutil
import uuid
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any


def partial_path(path: Path) -> Path:
    """The partial file a write to `path` goes through."""
    return path.with_name(f".{path.name}.{uuid.uuid4().hex[:8]}.partial")


@contextmanager
def atomic_path(path: str | Path) -> Iterator[Path]:
    """A path to write `path`'s new content to; renamed over `path` when the block ends, removed if it raises."""
    path = Path(path)
    tmp = partial_path(path)
    try:
        yield tmp
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def link_or_copy(src: str, dst: str) -> None:
    """A hard link (a committed file is shared, never rewritten), or a copy where links are not possible."""
    try:
        os.link(src, dst)
    except OSError:
        shutil.copy2(src, dst)


def write_json_atomic(path: str | Path, obj: Any) -> None:
    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(obj, indent=1, sort_keys=False) + "\n")


def write_table_atomic(table: Any, path: str | Path, **kwargs: Any) -> None:
    """A pyarrow Table as a zstd Parquet file (kwargs go to `pyarrow.parquet.write_table`)."""
    import pyarrow.parquet as pq

    with atomic_path(path) as tmp:
        pq.write_table(table, tmp, compression="zstd", **kwargs)


def swap_dir(staging: Path, out: Path) -> None:
    """Move a finished folder into place; an existing one is replaced only once the new one is whole."""
    if not out.exists():
        staging.rename(out)
        return
    old = out.parent / f".{out.name}.old-{uuid.uuid4().hex[:8]}"
    out.rename(old)
    staging.rename(out)
    shutil.rmtree(old, ignore_errors=True)
