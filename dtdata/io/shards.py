"""Resumable per-shard outputs: each shard a Parquet file renamed into place when complete.

A long per-episode job (relabel) writes its results shard by shard into a hidden folder of the store keyed by
everything the results depend on; a re-run with the same key finds the finished shards and does only the
rest, then one deterministic aggregate step commits them to the store and the folder is removed.
"""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path
from typing import Any

import pyarrow as pa
import pyarrow.parquet as pq

from dtdata.io.atomic import atomic_path

_META = b"dtdata.shard"


class ShardSet:
    def __init__(self, root: Path, kind: str, key: dict[str, Any]) -> None:
        digest = hashlib.sha256(json.dumps(key, sort_keys=True, default=str).encode()).hexdigest()[:16]
        self.dir = Path(root) / f".shards-{kind}-{digest}"

    def _path(self, shard_id: str) -> Path:
        return self.dir / f"{shard_id}.parquet"

    def done(self, shard_id: str) -> bool:
        return self._path(shard_id).exists()

    def write(self, shard_id: str, table: pa.Table, meta: dict[str, Any]) -> None:
        self.dir.mkdir(parents=True, exist_ok=True)
        table = table.replace_schema_metadata({_META: json.dumps(meta, default=float).encode()})
        with atomic_path(self._path(shard_id)) as tmp:
            pq.write_table(table, tmp, compression="zstd")

    def read(self, shard_id: str, columns: list[str] | None = None) -> tuple[pa.Table, dict[str, Any]]:
        table = pq.read_table(self._path(shard_id), columns=columns)
        meta = json.loads((table.schema.metadata or {}).get(_META, b"{}"))
        return table.replace_schema_metadata(None), meta

    def count(self) -> int:
        return len(list(self.dir.glob("*.parquet"))) if self.dir.exists() else 0

    def clear(self) -> None:
        shutil.rmtree(self.dir, ignore_errors=True)
