"""Training data out of a store: which episodes a run trains on (task, sources, selection) and their steps as
`EpisodeArrays` (state = the chosen obs keys side by side, the action, the relabelled reward).

Reads only the columns it needs, only for the chosen episodes. Lives with the pipelines, not in `learn/`: the
training code never sees the store. Used by `train` (its load stage), `evaluate` and `export lerobot`; the
domain constants it defaults to (`DEFAULT_OBS_KEYS`, per-source horizons) are in `schemas`.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store, column_to_numpy
from dtdata.learn.windows import EpisodeArrays
from dtdata.quality import episodes as Q
from dtdata.quality import store as quality_store

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class DataSpec:
    """What to train on. None means: the store's only task, every source, no selection."""

    reward: str
    obs_keys: tuple[str, ...] = S.DEFAULT_OBS_KEYS
    task: str | None = None
    sources: tuple[str, ...] | None = None
    select: str | None = None
    source_files: tuple[str, ...] | None = None  # only episodes converted from these files (by name)


@dataclass(frozen=True)
class TrainingData:
    arrays: Any  # dtdata.learn.windows.EpisodeArrays
    task: str
    episode_ids: np.ndarray  # [n_episodes] int64, in the order of arrays' episodes
    obs_keys: tuple[str, ...]
    obs_widths: dict[str, int]
    reward: str
    reward_definition: dict[str, Any]
    env_args: dict[str, Any]  # of the first training source; evaluation builds its env from these
    by_source: dict[str, dict[str, Any]] = field(default_factory=dict)  # episodes, steps, success rate

    @property
    def sources(self) -> list[str]:
        return list(self.by_source)

    def summary(self) -> dict[str, Any]:
        return {
            "task": self.task,
            "episodes": int(self.arrays.n_episodes),
            "steps": int(self.arrays.states.shape[0]),
            "by_source": self.by_source,
            "obs_keys": list(self.obs_keys),
            "obs_widths": self.obs_widths,
            "state_dim": int(self.arrays.states.shape[1]),
            "act_dim": int(self.arrays.actions.shape[1]),
            "reward": self.reward,
            "reward_definition": self.reward_definition,
        }


def choose_episodes(store: Store, task: str, spec: DataSpec) -> Any:
    """The episodes table rows the run trains on (polars), in episode order."""
    episodes = store.episodes(task)
    have = S.by_tier(episodes[Q.SOURCE].unique().to_list())
    if spec.sources is not None:
        missing = [s for s in spec.sources if s not in have]
        if missing:
            raise ConfigError(f"--sources: task {task!r} has no source {missing[0]!r} (sources: {', '.join(have)})")
    if spec.select is not None and spec.select not in quality_store.known_selections(store, task, episodes):
        names = ", ".join(quality_store.known_selections(store, task, episodes)) or "none"
        raise ConfigError(f"--select: no selection or filter key {spec.select!r} in task {task!r} (known: {names}); "
                          f"make one with `dtdata select {store.path} --top 10%` or use --top")
    masks = (spec.select,) if spec.select is not None else ()
    chosen = Q.filter_episodes(episodes, masks=masks, sources=spec.sources)
    if spec.source_files is not None:
        chosen = chosen.filter(chosen["source_file"].is_in(list(spec.source_files)))
    chosen = chosen.sort(S.EPISODE)
    if chosen.height == 0:
        raise ConfigError(f"no episode of task {task!r} is in --select {spec.select} with --sources "
                          f"{','.join(spec.sources or have)}")
    return chosen


def load(store: Store, spec: DataSpec) -> TrainingData:
    """The chosen episodes' steps as EpisodeArrays, with what a run records about its data."""

    task = spec.task or store.only_task()
    meta = store.meta(task)
    definition = _reward_definition(store, task, spec.reward)
    chosen = choose_episodes(store, task, spec)
    ids = chosen[S.EPISODE].to_numpy().astype(np.int64)
    obs_cols = [f"obs.{k}" for k in spec.obs_keys]
    schema = store.steps_schema(task)
    absent = [c for c in obs_cols if c not in schema.names]
    if absent:
        keys = sorted(c.removeprefix("obs.") for c in schema.names if c.startswith("obs."))
        raise ConfigError(f"obs key {absent[0].removeprefix('obs.')!r} is not in task {task!r} (obs keys: "
                          f"{', '.join(keys)})")
    reward_col = S.reward_column(spec.reward)
    sources = S.by_tier(set(chosen[Q.SOURCE].to_list()))
    table = store.read_steps(task, [*obs_cols, S.ACTION, reward_col], episodes=ids, sources=sources)
    table = table.sort_by([(S.EPISODE, "ascending"), (S.STEP, "ascending")])
    offsets = _offsets(table[S.EPISODE].to_numpy(), ids, chosen[Q.LENGTH].to_numpy(), store.path / task)
    parts = [_matrix(table[c]) for c in obs_cols]
    arrays = EpisodeArrays(
        states=np.concatenate(parts, axis=1).astype(np.float32),
        actions=_matrix(table[S.ACTION]).astype(np.float32),
        rewards=table[reward_col].to_numpy().astype(np.float32),
        offsets=offsets,
    )
    log.info("training data: %d episodes, %d steps of %s (%s)", len(ids), arrays.states.shape[0], task,
             ", ".join(sources))
    return TrainingData(
        arrays=arrays, task=task, episode_ids=ids, obs_keys=tuple(spec.obs_keys),
        obs_widths={k: p.shape[1] for k, p in zip(spec.obs_keys, parts, strict=True)},
        reward=spec.reward, reward_definition=definition, env_args=meta.env_args(sources[0]),
        by_source=_by_source(chosen, sources),
    )


def _reward_definition(store: Store, task: str, reward: str) -> dict[str, Any]:
    rewards = store.meta(task).rewards
    if reward not in rewards or S.reward_column(reward) not in store.steps_schema(task).names:
        have = ", ".join(rewards) or "none"
        raise StoreError(f"task {task!r} has no relabelled reward {reward!r} (relabelled: {have}); run "
                         f"`dtdata relabel {store.path} --reward {reward}`", file=store.path, field="rewards")
    return rewards[reward]


def _offsets(episode_col: np.ndarray, ids: np.ndarray, lengths: np.ndarray, where: Any) -> np.ndarray:
    """Episode boundaries of the steps sorted by episode, checked against the episodes table's lengths."""
    got, counts = np.unique(episode_col, return_counts=True)
    have = dict(zip(got.tolist(), counts.tolist(), strict=True))
    for episode, length in zip(ids.tolist(), lengths.tolist(), strict=True):
        if have.get(episode, 0) != length:
            raise StoreError(f"has {have.get(episode, 0)} steps in the steps parts but length {length}",
                             file=where, episode=episode, field=Q.LENGTH)
    return np.concatenate([[0], np.cumsum([have[e] for e in ids.tolist()])]).astype(np.int64)


def _matrix(col: pa.ChunkedArray) -> np.ndarray:
    """A fixed-size-list column as an [N, width] array (a scalar column as [N, 1])."""
    values = column_to_numpy(col)
    return values.reshape(len(values), -1)


def _by_source(chosen: Any, sources: list[str]) -> dict[str, dict[str, Any]]:
    out: dict[str, dict[str, Any]] = {}
    for src in sources:
        rows = chosen.filter(chosen[Q.SOURCE] == src)
        success = float(rows[S.SUCCESS].mean()) if S.SUCCESS in rows.columns else None
        out[src] = {"episodes": rows.height, "steps": int(rows[Q.LENGTH].sum()), "success_rate": success}
    return out
