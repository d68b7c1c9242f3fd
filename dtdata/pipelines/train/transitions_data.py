"""Transitions out of a store: the chosen episodes' obs, actions and n-step targets (`dtdata returns`) as
`learn.transitions.TransitionArrays`. Reads only those columns, only for those episodes; `learn/` never sees
the store."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store, column_to_numpy


def check_returns(store: Store, task: str, reward: str) -> dict[str, Any]:
    """The reward's returns record, if its columns are current; else a StoreError saying what to run."""
    meta = store.meta(task)
    where = store.path / task
    if reward not in meta.returns:
        raise StoreError(f"task {task!r} has no n-step returns of {reward!r}; run `dtdata returns {store.path} "
                         f"--reward {reward}` first", file=where, field=S.nstep_column(reward))
    stale = meta.returns_stale_reason(reward)
    if stale is not None:
        raise StoreError(f"the n-step returns of {reward!r} are stale ({stale}); run `dtdata returns "
                         f"{store.path} --reward {reward}` again", file=where, field=S.nstep_column(reward))
    return meta.returns[reward]


def load_transitions(store: Store, task: str, episode_ids: np.ndarray, lengths: np.ndarray, reward: str,
                     obs_keys: Sequence[str] = S.DEFAULT_OBS_KEYS) -> Any:
    """TransitionArrays of these episodes (ascending ids, with their lengths from the episodes table)."""
    from dtdata.learn.transitions import TransitionArrays

    if len(episode_ids) == 0:
        raise ConfigError(f"no episodes of task {task!r} to make transitions of")
    check_returns(store, task, reward)
    obs_cols = [f"obs.{k}" for k in obs_keys]
    names = store.steps_schema(task).names
    absent = [c for c in obs_cols if c not in names]
    if absent:
        keys = sorted(c.removeprefix("obs.") for c in names if c.startswith("obs."))
        raise ConfigError(f"obs key {absent[0].removeprefix('obs.')!r} is not in task {task!r} (obs keys: "
                          f"{', '.join(keys)})")
    target = [S.nstep_column(reward), S.bootstrap_column(reward), S.discount_column(reward)]
    table = store.read_steps(task, [*obs_cols, S.ACTION, *target], episodes=episode_ids)
    table = table.sort_by([(S.EPISODE, "ascending"), (S.STEP, "ascending")])
    where = store.path / task
    if table.num_rows != int(lengths.sum()) or not np.array_equal(
            np.unique(table[S.EPISODE].to_numpy()), np.asarray(episode_ids)):
        raise StoreError(f"holds {table.num_rows} steps for {len(episode_ids)} episodes, their lengths say "
                         f"{int(lengths.sum())}", file=where, field="length")
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    step = column_to_numpy(table[S.bootstrap_column(reward)]).astype(np.int64)
    first = np.repeat(offsets[:-1], lengths)  # [T] row of each step's episode start
    if np.any((step >= np.repeat(lengths, lengths)) | (step < -1)):
        row = int(np.flatnonzero((step >= np.repeat(lengths, lengths)) | (step < -1))[0])
        raise StoreError(f"bootstrap step {step[row]} is outside its episode", file=where,
                         episode=int(table[S.EPISODE][row].as_py()), field=S.bootstrap_column(reward))
    return TransitionArrays(
        obs=np.concatenate([_matrix(table[c]) for c in obs_cols], axis=1).astype(np.float32),
        actions=_matrix(table[S.ACTION]).astype(np.float32),
        returns=column_to_numpy(table[S.nstep_column(reward)]).astype(np.float64),
        bootstrap=np.where(step >= 0, first + step, -1),
        discount=column_to_numpy(table[S.discount_column(reward)]).astype(np.float64),
        offsets=offsets,
    )


def _matrix(col: Any) -> np.ndarray:
    values = column_to_numpy(col)
    return values.reshape(len(values), -1)
