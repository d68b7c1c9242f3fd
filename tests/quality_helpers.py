"""Small stores with synthetic relabelled rewards, written the way `dtdata relabel` writes them.

`make_store` converts hand-built files (one per source); `add_rewards` adds `reward.dense`, `reward.sparse`,
`reward.semi_sparse` and `success` to every steps part from per-episode dense rewards and success steps, with
semi-sparse following DESIGN.md (base dense, bonus max(H - (t*+1), 0) at the first success, 0 after it).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq

from dtdata import schemas as S
from dtdata.io.store import Store
from dtdata.pipelines.convert import ConvertConfig
from dtdata.pipelines.convert import run as convert
from dtdata.rewards import semi_sparse_from
from tests.factories import make_file

REWARDS_MANIFEST = {"dense": {"reward_scale": 1.0}, "sparse": {}, "semi-sparse": {"horizon": 500, "base": "dense"}}


def make_store(tmp: Path, lengths: Mapping[str, Sequence[int]], *, masks: Mapping[str, dict] | None = None,
               env_args: dict | None = None, task: str = "lift", **file_kw) -> Path:
    """A store with one hand-built file per source (`{"ph": [lengths...], ...}`), episode ids in that order."""
    files = []
    for i, (source, lens) in enumerate(lengths.items()):
        kw = dict(file_kw) | ({"masks": masks[source]} if masks and source in masks else {})
        if env_args is not None:
            kw["env_args"] = env_args
        files.append(make_file(tmp / f"{task}_{source}.hdf5", len(lens), lengths=list(lens), seed=i, **kw))
    return convert(ConvertConfig(tuple(files), tmp / "store")).store


def rewards_manifest(horizon: int = 500) -> dict[str, dict]:
    return {**REWARDS_MANIFEST, "semi-sparse": {"horizon": horizon, "base": "dense"}}


def add_rewards(store_path: Path, dense: Mapping[int, Sequence[float] | float] | None = None,
                success_step: Mapping[int, int | None] | None = None, *, task: str | None = None,
                horizon: int = 500) -> Store:
    """Relabel every episode: dense per step (a list, or one value for every step; default 0.5) and the
    1-based first success step (None or absent: never; success stays true after it)."""
    store = Store.open(store_path)
    task = task or store.only_task()
    dense, success_step = dense or {}, success_step or {}
    with store.transaction() as txn:
        for entry in store.files(task):
            ids = _part_episodes(store, entry.part)
            txn.set_step_columns(entry.part, _columns_for(ids, dense, success_step, horizon))
        txn.manifest["tasks"][task]["rewards"] = rewards_manifest(horizon)
        txn.commit()
    return store


def _part_episodes(store: Store, part: str) -> np.ndarray:
    return pq.read_table(store.path / part, columns=[S.EPISODE])[S.EPISODE].to_numpy()


def _columns_for(ids: np.ndarray, dense: Mapping, success_step: Mapping, horizon: int) -> dict[str, pa.Array]:
    d_all, s_all, ss_all = [], [], []
    for ep in dict.fromkeys(ids.tolist()):
        n = int(np.count_nonzero(ids == ep))
        d = np.broadcast_to(np.asarray(dense.get(ep, 0.5), np.float64), (n,)).copy()
        hit = success_step.get(ep)
        succ = np.arange(n) >= (hit - 1) if hit is not None else np.zeros(n, bool)
        d_all.append(d)
        s_all.append(succ)
        ss_all.append(semi_sparse_from(d, succ, horizon))  # relabel's own definition
    success = np.concatenate(s_all)
    return {
        S.reward_column("dense"): pa.array(np.concatenate(d_all)),
        S.reward_column("sparse"): pa.array(success.astype(np.float64)),
        S.reward_column("semi-sparse"): pa.array(np.concatenate(ss_all)),
        S.SUCCESS: pa.array(success),
    }
