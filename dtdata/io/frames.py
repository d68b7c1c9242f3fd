"""Writing a file's frames part with heavy columns added or replaced, streamed a whole episode at a time.

A steps part is rewritten column-wise (`Transaction.set_step_columns`), which holds the new columns in memory:
fine for low-dim values, not for camera frames. A frames part is written instead from tables of whole episodes
arriving in the file's row order, the frames part's other columns (if it has one) carried over row for row,
with row groups bounded in bytes as convert bounds them (io/layout.py).
"""

from __future__ import annotations

import os
import uuid
from collections.abc import Iterable
from pathlib import Path

import pyarrow as pa
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.errors import StoreError
from dtdata.io.layout import GroupWriter
from dtdata.io.store import Transaction, episode_runs

MAX_ROWS = 65_536


class RowCursor:
    """The rows of a Parquet file in order, `take(n)` at a time, holding one row group (of `columns`)."""

    def __init__(self, path: Path, columns: list[str]) -> None:
        self.path, self.pf, self.columns = path, pq.ParquetFile(path), columns
        self.group, self.table, self.pos = -1, None, 0

    def take(self, n: int) -> pa.Table:
        parts = []
        while n > 0:
            if self.table is None or self.pos >= self.table.num_rows:
                self.group += 1
                if self.group >= self.pf.num_row_groups:
                    raise StoreError("frames part has fewer rows than its steps part", file=self.path)
                self.table, self.pos = self.pf.read_row_group(self.group, columns=self.columns), 0
            k = min(n, self.table.num_rows - self.pos)
            parts.append(self.table.slice(self.pos, k))
            self.pos, n = self.pos + k, n - k
        return pa.concat_tables(parts) if len(parts) != 1 else parts[0]


def write_frames_part(txn: Transaction, rel: str, old: Path | None, keep: list[str],
                      tables: Iterable[pa.Table], row_group_bytes: int = S.ROW_GROUP_BYTES) -> list[str]:
    """Stage frames part `rel` from `tables` (`episode`, `step` and new heavy columns as fixed-size binary,
    whole episodes in the steps part's row order), carrying the columns `keep` of the `old` frames part (its
    committed path) row for row. Returns the part's heavy columns, in order."""
    cursor = RowCursor(old, [S.EPISODE, *keep]) if old is not None and keep else None
    tmp = txn.staging / f".{uuid.uuid4().hex[:8]}.partial.parquet"
    txn.touch(rel.split("/", 1)[0])
    writer: GroupWriter | None = None
    columns: list[str] = []
    try:
        for table in tables:
            if cursor is not None:
                carried = cursor.take(table.num_rows)
                if not carried[S.EPISODE].equals(table[S.EPISODE]):
                    raise StoreError("frames part is not aligned with its steps part (episode ids differ)",
                                     file=rel, field=S.EPISODE)
                for name in keep:
                    table = table.append_column(carried.schema.field(name), carried[name])
            if writer is None:
                columns = [c for c in table.column_names if c not in S.STEP_KEY_COLUMNS]
                order = [*S.STEP_KEY_COLUMNS, *keep, *(c for c in columns if c not in keep)]
                columns = order[len(S.STEP_KEY_COLUMNS):]
                schema = pa.schema([table.schema.field(c) for c in order])
                # one binary value per step; no dictionary pages or statistics (pixels do not repeat by row)
                writer = GroupWriter(tmp, schema, max_bytes=row_group_bytes, max_rows=MAX_ROWS,
                                     use_dictionary=False, write_statistics=False)
            table = table.select(list(writer.schema.names))
            ids = table[S.EPISODE].to_numpy()
            for lo, hi in episode_runs(ids):
                writer.add(table.slice(lo, hi - lo))
        if writer is None:
            raise StoreError("no rows to write", file=rel)
        writer.close()
    except BaseException:
        if writer is not None:
            writer.discard()
        tmp.unlink(missing_ok=True)
        raise
    os.replace(tmp, txn.path_for(rel))
    return columns
