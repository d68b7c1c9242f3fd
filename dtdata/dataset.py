"""A store read as one's own trainer reads it: tasks, episodes tables, selections of episodes, and only the
named steps columns of only the selected episodes (the episode filter is pushed into pyarrow's dataset scan).

Opening reads the manifest only; nothing here writes to the store (`dtdata quality` and `dtdata select` do).
The public entry point is dtdata.api, which re-exports these beside the batch mixers.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import polars as pl
import pyarrow as pa

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store, column_to_numpy
from dtdata.learn.transitions import TransitionArrays
from dtdata.quality import episodes as Q
from dtdata.quality import scores as SC

__all__ = ["Dataset", "Selection", "open_store"]


def open_store(path: str | Path) -> Dataset:
    """A store's episodes and steps, read lazily. Raises StoreError if `path` is not a dtdata store."""
    return Dataset(Store.open(path))


class Dataset:
    """One store: its tasks, their episodes tables, and selections of episodes whose steps can be read.

    The manifest is re-read when it changed on disk (a `dtdata select` or `quality` run meanwhile), so the
    tasks, columns and selections seen always match the episodes tables read.
    """

    def __init__(self, store: Store) -> None:
        self._store = store
        self._stamp = _manifest_stamp(store.path)

    def __repr__(self) -> str:
        return f"Dataset({str(self.path)!r}, tasks={self.tasks})"

    @property
    def store(self) -> Store:
        stamp = _manifest_stamp(self._store.path)
        if stamp != self._stamp:
            self._store, self._stamp = Store.open(self._store.path), stamp
        return self._store

    @property
    def path(self) -> Path:
        return self._store.path

    @property
    def tasks(self) -> list[str]:
        return self.store.tasks

    def selections(self, task: str | None = None) -> dict[str, dict]:
        """Named selections (from `dtdata select`) of a task, as the manifest describes them."""
        return {k: v.to_dict() for k, v in self.store.meta(self._task(task)).selections.items()}

    def columns(self, task: str | None = None) -> list[str]:
        """The steps columns of a task (what `Selection.steps` can read)."""
        return self.store.steps_schema(self._task(task)).names

    def episodes(self, task: str | None = None, columns: Sequence[str] | None = None) -> pl.DataFrame:
        """The episodes table of a task (one row per episode); with `task=None`, every task's, stacked."""
        tasks = [task] if task is not None else self.tasks
        frames = [self.store.episodes(t, columns) for t in tasks]
        if not frames:
            raise StoreError("holds no tasks", file=self.path)
        return frames[0] if len(frames) == 1 else pl.concat(frames, how="diagonal_relaxed")

    def select(
        self,
        where: str | pl.Expr | None = None,
        *,
        mask: str | Sequence[str] | None = None,
        sources: str | Sequence[str] | None = None,
        task: str | None = None,
        top: str | float | None = None,
        by: str = "trajectories",
        reward: str = S.DEFAULT_REWARD,
        score: str | None = None,
    ) -> Selection:
        """Episodes of one task passing every filter, then (with `top`) the best share of them by return.

        where: an expression over episode columns (a string in `dtdata select --where`'s language, or a polars
        expression); mask: filter keys the episodes must all carry (robomimic masks or selection names);
        sources: "ph,mh" or ["ph", "mh"]; top: "10%", 0.1 or 10, taken among the filtered episodes, needing
        `return.<reward>` from `dtdata quality`; by: "trajectories" or "steps" (DESIGN.md's two %BC rules);
        score: rank by `quality.<score>` (dtdata.quality.scores) instead of the return.
        """
        task = self._task(task)
        masks = (mask,) if isinstance(mask, str) else tuple(mask or ())
        if isinstance(sources, str):
            sources = [s for s in sources.split(",") if s]
        episodes = Q.filter_episodes(self.store.episodes(task), where, masks, sources)
        if top is not None:
            if by not in Q.TOP_BY:
                raise ConfigError(f"by must be one of {', '.join(Q.TOP_BY)}, got {by!r}")
            column = S.return_column(reward) if score is None else SC.get(score).column
            if column not in episodes.columns:
                how = f"--reward {reward}" if score is None else f"--score {score}"
                raise StoreError(f"has no {column}; run `dtdata quality {self.path} {how}` first",
                                 file=self.path / task / S.EPISODES_FILE, field=column)
            episodes = Q.TOP_BY[by](episodes, column, Q.parse_top(top)) if episodes.height else episodes
        return Selection(self.store, task, episodes.sort(S.EPISODE))

    def _task(self, task: str | None) -> str:
        if task is None:
            return self.store.only_task()
        self.store.meta(task)  # raises naming the tasks there are
        return task


class Selection:
    """Some episodes of one task, in episode-id order; `steps` reads their rows in the same order."""

    def __init__(self, store: Store, task: str, episodes: pl.DataFrame) -> None:
        self.store = store
        self.task = task
        self.episodes = episodes  # the episodes table's rows, sorted by episode id

    def __len__(self) -> int:
        return self.episodes.height

    def __repr__(self) -> str:
        return f"Selection(task={self.task!r}, episodes={len(self)}, steps={self.num_steps})"

    @property
    def episode_ids(self) -> np.ndarray:
        """(E,) int64, ascending."""
        return self.episodes[S.EPISODE].to_numpy().astype(np.int64)

    @property
    def lengths(self) -> np.ndarray:
        """(E,) int64 steps per episode."""
        return self.episodes[Q.LENGTH].to_numpy().astype(np.int64)

    @property
    def offsets(self) -> np.ndarray:
        """(E + 1,) int64: episode i's rows in `steps()` are offsets[i]:offsets[i + 1]."""
        return np.concatenate([[0], np.cumsum(self.lengths)]).astype(np.int64)

    @property
    def num_steps(self) -> int:
        return int(self.lengths.sum())

    def steps(self, columns: Sequence[str]) -> dict[str, np.ndarray]:
        """The named steps columns of the selected episodes, concatenated in episode order, as numpy arrays.

        Scalars come out as (N,), fixed-size lists as (N, *shape) with the recorded per-step shape, i.e. (N, W)
        for vectors. Only these columns (plus `episode` and `step` to order the rows) and these episodes are read.
        """
        columns = list(columns)
        table = self.store.read_steps(self.task, columns, episodes=self.episode_ids)
        if table.num_rows != self.num_steps:
            raise StoreError(f"holds {table.num_rows} steps for the selection, its episodes' lengths say "
                             f"{self.num_steps}", file=self.store.path / self.task, field=Q.LENGTH)
        table = _in_episode_order(table)
        specs = self.store.column_specs(self.task)
        return {c: column_to_numpy(table.column(c), specs[c].shape if c in specs else None) for c in columns}

    def transitions(self, reward: str = S.DEFAULT_REWARD, obs_keys: Sequence[str] = S.DEFAULT_OBS_KEYS):
        """The selected episodes as n-step transitions for a Q-learner (`dtdata returns` computes the targets):
        a `dtdata.learn.transitions.TransitionArrays`; `TransitionSampler(arrays).sample(B)` gives
        (obs, action, ret, next_obs, discount) batches."""
        return load_transitions(self.store, self.task, self.episode_ids, self.lengths, reward, tuple(obs_keys))


def _manifest_stamp(path: Path) -> tuple[int, int] | None:
    try:
        st = (path / S.MANIFEST).stat()
    except FileNotFoundError:
        return None
    return st.st_ino, st.st_mtime_ns


def _in_episode_order(table: pa.Table) -> pa.Table:
    """Rows by (episode, step); the scan returns parts in manifest order, usually sorted already."""
    ep = table.column(S.EPISODE).to_numpy()
    st = table.column(S.STEP).to_numpy()
    if len(ep) < 2:
        return table
    d_ep, d_st = np.diff(ep), np.diff(st)
    if np.all((d_ep > 0) | ((d_ep == 0) & (d_st > 0))):
        return table
    return table.sort_by([(S.EPISODE, "ascending"), (S.STEP, "ascending")])


# --- transitions: the chosen episodes' obs, actions and n-step targets (`dtdata returns`) as
# learn.transitions.TransitionArrays, reading only those columns for those episodes (learn/ never sees the store)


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
