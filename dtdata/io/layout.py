"""How a file's steps lie on disk: light columns in its steps part, heavy ones (camera frames) in its frames part.

Both parts hold the same rows in the same order, keyed by `episode` and `step`; each cuts its row groups
between episodes only, at most `ROW_GROUP_BYTES` each (unless one episode alone is larger). Readers put the
two side by side row for row; relabel, quality and selections touch only the steps part.
"""

from __future__ import annotations

import bisect
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.compute as pc
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.errors import StoreError
from dtdata.io.manifest import FileEntry

#: codec of the frames part's heavy columns: none (their `episode` and `step` are zstd, as in the steps part).
#: On noisy 84x84 renders zstd level 1 saved half the bytes and made `convert` about three times slower;
#: uncompressed frames also read without a decode.
FRAMES_CODEC = "none"
#: how the steps part (the light columns) is written: zstd, and dictionary pages only for the step keys (float
#: columns never repeat enough: their dictionaries were given up after a page, which made writes 2x slower and
#: files 25% larger)
STEPS_WRITE_OPTIONS: dict[str, Any] = {"compression": "zstd", "use_dictionary": list(S.STEP_KEY_COLUMNS)}


def row_group_bounds(pf: pq.ParquetFile) -> list[int]:
    """Row offsets where the row groups of a Parquet file start, and its row count last."""
    sizes = [pf.metadata.row_group(i).num_rows for i in range(pf.num_row_groups)]
    return np.concatenate([[0], np.cumsum(sizes, dtype=np.int64)]).tolist()


class GroupCache:
    """Rows [lo, hi) of a Parquet file that lie in one row group, reading each row group once, in order."""

    def __init__(self, pf: pq.ParquetFile | None, columns: list[str]) -> None:
        self.pf, self.columns = pf, columns
        self.bounds = row_group_bounds(pf) if pf is not None else [0]
        self.index, self.table = -1, None

    def rows(self, lo: int, hi: int) -> pa.Table:
        i = bisect.bisect_right(self.bounds, lo) - 1
        if i != self.index:
            self.index, self.table = i, None  # drop the old group before reading the next
            self.table = self.pf.read_row_group(i, columns=self.columns)
        return self.table.slice(lo - self.bounds[i], hi - lo)


def beside(light: pa.Table, heavy: pa.Table, where: Path) -> pa.Table:
    """Heavy columns put beside the light ones, after checking that the rows are the same episodes."""
    if not light[S.EPISODE].equals(heavy[S.EPISODE]):
        raise StoreError("frames part is not aligned with its steps part (episode ids differ)", file=where,
                         field=S.EPISODE)
    for name in heavy.column_names[1:]:
        light = light.append_column(heavy.schema.field(name), heavy[name])
    return light


def iter_file_steps(resolve: Callable[[str], Path], entry: FileEntry, specs: dict[str, S.ColumnSpec],
                    columns: Sequence[str] | None = None,
                    episodes: Sequence[int] | None = None) -> Iterator[pa.Table]:
    """One file's steps in order, in tables of whole episodes, the named columns from wherever they live.

    Holds at most one row group of each part (of the columns asked for): the tables are cut at every
    row-group boundary of either part, and both parts cut only between episodes.
    """
    light = pq.ParquetFile(resolve(entry.part))
    heavy_all = list(entry.frames_columns)
    if columns is None:
        columns = [c for c in light.schema_arrow.names if c not in S.STEP_KEY_COLUMNS] + heavy_all
    want = list(dict.fromkeys(c for c in columns if c not in S.STEP_KEY_COLUMNS))
    heavy_cols = [c for c in want if c in heavy_all]
    light_cols = [S.EPISODE, S.STEP, *(c for c in want if c not in heavy_all)]
    frames = pq.ParquetFile(resolve(entry.frames_part)) if heavy_cols else None
    cuts = row_group_bounds(light)
    if frames is not None:
        fcuts = row_group_bounds(frames)
        if fcuts[-1] != cuts[-1]:
            raise StoreError(f"frames part has {fcuts[-1]} rows, its steps part {cuts[-1]}",
                             file=resolve(entry.frames_part))
        cuts = sorted(set(cuts) | set(fcuts))
    mask = None
    if episodes is not None:
        ids = light.read(columns=[S.EPISODE])[S.EPISODE]
        mask = pc.is_in(ids, value_set=pa.array(np.asarray(episodes, dtype=np.int64))).combine_chunks()
    light_rows, frame_rows = GroupCache(light, light_cols), GroupCache(frames, [S.EPISODE, *heavy_cols])
    for lo, hi in zip(cuts[:-1], cuts[1:], strict=True):
        keep = mask.slice(lo, hi - lo) if mask is not None else None
        if keep is not None and not pc.any(keep).as_py():
            continue
        table = light_rows.rows(lo, hi)
        if frames is not None:
            heavy = frame_rows.rows(lo, hi)
            heavy = pa.table([heavy[S.EPISODE], *(from_blob(heavy[c], specs[c].arrow_type) for c in heavy_cols)],
                             names=[S.EPISODE, *heavy_cols])
            table = beside(table, heavy, resolve(entry.frames_part))
        yield (table if keep is None else table.filter(keep)).select([S.EPISODE, S.STEP, *want])


def to_blob(col: pa.ChunkedArray | pa.Array, nbytes: int) -> pa.Array:
    """A heavy column as the frames part holds it: each step's values as one fixed-size binary of `nbytes`.

    (Parquet has no 8-bit integers and gives every list element its own levels: a list of uint8 pixels is
    written and read about ten times slower than the same bytes as one value per step.)
    """
    arr = col.combine_chunks() if isinstance(col, pa.ChunkedArray) and col.num_chunks != 1 else col
    arr = arr.chunk(0) if isinstance(arr, pa.ChunkedArray) else arr
    width = arr.type.list_size
    values = arr.values.slice(arr.offset * width, len(arr) * width).to_numpy(zero_copy_only=True)  # no copy
    return pa.FixedSizeBinaryArray.from_buffers(pa.binary(nbytes), len(arr), [None, pa.py_buffer(values)])


def from_blob(col: pa.ChunkedArray, list_type: pa.DataType) -> pa.ChunkedArray:
    """A frames-part column back to the steps column's type (a fixed-size list of the recorded dtype), zero-copy."""
    width, value_type = list_type.list_size, list_type.value_type
    chunks = []
    for chunk in col.chunks:
        data = chunk.buffers()[1]
        nbytes = chunk.type.byte_width
        data = data.slice(chunk.offset * nbytes, len(chunk) * nbytes)
        values = pa.Array.from_buffers(value_type, len(chunk) * width, [None, data])
        chunks.append(pa.FixedSizeListArray.from_arrays(values, width))
    return pa.chunked_array(chunks, type=list_type)


class GroupWriter:
    """Writes whole episodes to one Parquet file in row groups bounded in bytes (in memory) and rows.

    A row group closes before the episode that would take it past `max_bytes`, and after the episode that
    reaches `max_rows`; one episode larger than `max_bytes` is a row group of its own (episodes are never split).
    With `background`, a closed row group is encoded and written by a thread of its own while the caller
    gathers the next one (Parquet writing releases the GIL): at most one row group is written while another
    fills, and a write error is raised by the next call.
    """

    def __init__(self, path: Path, schema: pa.Schema, *, max_bytes: int, max_rows: int, background: bool = False,
                 **options: Any) -> None:
        self.path, self.schema, self.max_bytes, self.max_rows = path, schema, max_bytes, max_rows
        self.options = {**STEPS_WRITE_OPTIONS, **options}
        self.writer: pq.ParquetWriter | None = None
        self.batch: list[pa.Table] = []
        self.rows = self.bytes = 0
        self._pool = ThreadPoolExecutor(1, thread_name_prefix="dtdata-write") if background else None
        self._pending: Future[None] | None = None

    def add(self, episode: pa.Table) -> None:
        if self.batch and self.bytes + episode.nbytes > self.max_bytes:
            self.flush()
        self.batch.append(episode)
        self.rows += episode.num_rows
        self.bytes += episode.nbytes
        if self.rows >= self.max_rows or self.bytes >= self.max_bytes:
            self.flush()

    def flush(self) -> None:
        if not self.batch:
            return
        table = pa.concat_tables(self.batch)
        self.batch, self.rows, self.bytes = [], 0, 0
        if self._pool is None:
            self._write(table)
            return
        self._wait()
        self._pending = self._pool.submit(self._write, table)

    def _write(self, table: pa.Table | None) -> None:
        if self.writer is None:
            self.writer = pq.ParquetWriter(self.path, self.schema, **self.options)
        if table is not None:
            self.writer.write_table(table, row_group_size=max(1, table.num_rows))

    def _wait(self) -> None:
        pending, self._pending = self._pending, None
        if pending is not None:
            pending.result()

    def close(self) -> None:
        """Flush what is left and close the file (an empty file with the schema when nothing was added)."""
        try:
            self.flush()
            self._wait()
            self._write(None)
            self.writer.close()
        finally:
            self._shutdown()

    def discard(self) -> None:
        """Close without writing what is left (the command failed; its staging folder goes)."""
        self.batch = []
        try:
            self._wait()
        except Exception:  # the command is failing already: its own error is the one to report
            pass
        finally:
            self._shutdown()
            if self.writer is not None:
                self.writer.close()

    def _shutdown(self) -> None:
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
