"""The Python API for one's own trainers: open a store, pick episodes, read just the steps columns needed.

    ds = open_store("store")
    sel = ds.select(where='source == "mh" and success', mask="better")
    arrays = sel.steps(["obs.object", "action", "reward.semi_sparse"])   # {"action": (N, 7), ...}
    for i, ep in enumerate(sel.episode_ids):                             # rows offsets[i]:offsets[i + 1]
        ...

Opening reads the manifest only; `episodes` reads one task's episodes table; `Selection.steps` reads only the
named columns of only the selected episodes (the episode filter is pushed into pyarrow's dataset scan).
Nothing here writes to the store: `dtdata quality` and `dtdata select` do.

For other learners: `Selection.transitions` gives n-step transitions (after `dtdata returns`), and
`mix_windows` / `mix_transitions` draw batches from several selections at fixed ratios, optionally prioritised:

    demos = ds.select(sources="ph")
    rollouts = open_store("run/rollouts").select(mask="success")
    sampler = mix_transitions([MixPart("demos", demos, 0.75), MixPart("rollouts", rollouts, 0.25)],
                              priority="percentile.semi_sparse", alpha=0.6, beta=0.4)
    batch = sampler.sample(64)   # .batch (obs, action, ret, next_obs, discount), .source, .index, .weights
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import polars as pl
import pyarrow as pa

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store, column_to_numpy
from dtdata.pipelines.train.mixing_data import MixPart, mix_transitions, mix_windows
from dtdata.quality import episodes as Q
from dtdata.quality import scores as SC

__all__ = ["Dataset", "MixPart", "Selection", "mix_transitions", "mix_windows", "open_store"]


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
        reward: str = "semi-sparse",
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

    def transitions(self, reward: str = "semi-sparse", obs_keys: Sequence[str] = S.DEFAULT_OBS_KEYS):
        """The selected episodes as n-step transitions for a Q-learner (`dtdata returns` computes the targets):
        a `dtdata.learn.transitions.TransitionArrays`; `TransitionSampler(arrays).sample(B)` gives
        (obs, action, ret, next_obs, discount) batches."""
        from dtdata.pipelines.train.transitions_data import load_transitions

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


