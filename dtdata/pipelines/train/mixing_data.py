"""Mixed training data out of stores: `--mix` specs, their sources (a store's selection, a run's rollouts), and
mixed samplers of DT windows or n-step transitions over them (learn/mixing.py), optionally prioritised by an
episodes or steps column.

A source is given as a selection (`dtdata.dataset.Selection`: some episodes of one store's task). Every source of
one mix must offer the same obs keys and reward; windows share one state normaliser and RTG scale, computed
over all of the mix's steps.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.dataset import Selection, open_store
from dtdata.errors import ConfigError, StoreError
from dtdata.io.runs import ROLLOUTS_DIR
from dtdata.learn import mixing as M
from dtdata.learn.transitions import TransitionSampler
from dtdata.learn.windows import EpisodeArrays, Normalizer, WindowSampler, episode_returns
from dtdata.pipelines.train.training_data import choose_episodes

#: a --mix source naming the training data itself (the store, --sources and --select of the command)
DEMOS = "demos"
#: PATH#MASK: only the episodes of a store carrying a filter key (e.g. RUN_DIR/rollouts#success)
MASK_SEP = "#"


@dataclass(frozen=True)
class MixPart:
    """One source of a mix: a name, a selection of episodes, its share of every batch."""

    name: str
    selection: Any  # dtdata.dataset.Selection
    ratio: float


def parse_mix(text: str) -> list[tuple[str, float]]:
    """`demos:0.75,RUN_DIR/rollouts:0.25` -> [(name, ratio), ...]; the ratios must be > 0 and sum to 1."""
    out: list[tuple[str, float]] = []
    for item in (s.strip() for s in text.split(",")):
        name, sep, ratio = item.rpartition(":")
        try:
            value = float(ratio)
        except ValueError:
            value = math.nan
        if not item or not sep or not name.strip() or not math.isfinite(value) or value <= 0:
            raise ConfigError(f"each source must look like NAME:RATIO with a ratio > 0, got {item!r}", field="--mix")
        out.append((name.strip(), value))
    names = [n for n, _ in out]
    if len(set(names)) != len(names):
        raise ConfigError(f"names a source twice: {text!r}", field="--mix")
    total = sum(r for _, r in out)
    if abs(total - 1.0) > 1e-6:
        raise ConfigError(f"ratios must sum to 1, got {total:g} in {text!r}", field="--mix")
    return out


def resolve(name: str, demos: Any) -> Any:
    """A --mix source name as a selection: `demos` (the training data), a store folder or a run folder (its
    rollouts store), optionally `#MASK`, or a source or filter key of the training data's store."""

    if name == DEMOS:
        return demos
    path, _, mask = name.partition(MASK_SEP)
    folder = Path(path)
    if folder.is_dir():
        if not (folder / S.MANIFEST).exists() and (folder / ROLLOUTS_DIR / S.MANIFEST).exists():
            folder = folder / ROLLOUTS_DIR
        ds = open_store(folder)
        task = demos.task if demos is not None and demos.task in ds.tasks else None
        return ds.select(mask=mask or None, task=task)
    if demos is None:
        raise ConfigError(f"source {name!r} is not a folder", field="--mix")
    ds = open_store(demos.store.path)
    episodes = ds.episodes(demos.task, ["source", "filter_keys"])  # the whole store's, not only the demos'
    if name in set(episodes["source"].to_list()):
        return ds.select(sources=[name], task=demos.task)
    keys = set(episodes["filter_keys"].explode().drop_nulls().to_list())
    if name in keys:
        return ds.select(mask=name, task=demos.task)
    raise ConfigError(f"source {name!r} is not demos, a store or run folder, a source or a filter key of "
                      f"{demos.store.path} (filter keys: {', '.join(sorted(keys)) or 'none'})", field="--mix")


def episode_arrays(selection: Any, reward: str, obs_keys: Sequence[str]) -> Any:
    """A selection's steps as EpisodeArrays (the chosen obs keys side by side, the action, the reward)."""

    _check_columns(selection, [S.reward_column(reward)], obs_keys)
    cols = [*(f"obs.{k}" for k in obs_keys), S.ACTION, S.reward_column(reward)]
    steps = selection.steps(cols)
    return EpisodeArrays(
        states=np.concatenate([steps[c].reshape(len(steps[c]), -1) for c in cols[:-2]], axis=1).astype(np.float32),
        actions=steps[S.ACTION].reshape(len(steps[S.ACTION]), -1).astype(np.float32),
        rewards=steps[cols[-1]].astype(np.float32), offsets=selection.offsets)


def step_priorities(selection: Any, column: str) -> np.ndarray:
    """Per-step priorities [T] of a selection: an episodes column (each step gets its episode's value) or a
    steps column; null or negative values are refused, naming the episode."""
    where = selection.store.path / selection.task
    if column in selection.episodes.columns:
        values = selection.episodes[column].cast(float).to_numpy()
        _check_values(values, column, where, selection.episode_ids)
        return M.step_priorities(values, selection.offsets)
    if column in selection.store.steps_schema(selection.task).names:
        values = np.asarray(selection.steps([column])[column], np.float64)
        _check_values(values, column, where, np.repeat(selection.episode_ids, selection.lengths))
        return values
    raise ConfigError(f"no episodes or steps column {column!r} in {where} to prioritise by", field="--priority")


def _check_values(values: np.ndarray, column: str, where: Path, episodes: np.ndarray) -> None:
    bad = np.flatnonzero(~np.isfinite(values) | (values < 0))
    if bad.size:
        raise StoreError(f"priority {values[bad[0]]} is not a finite number >= 0", file=where,
                         episode=int(episodes[bad[0]]), field=column)


def _check_columns(selection: Any, columns: Sequence[str], obs_keys: Sequence[str]) -> None:
    where = selection.store.path / selection.task
    if len(selection) == 0:
        raise ConfigError(f"a mix source of {where} has no episodes", field="--mix")
    names = selection.store.steps_schema(selection.task).names
    for c in [*(f"obs.{k}" for k in obs_keys), *columns]:
        if c not in names:
            raise StoreError(f"has no steps column {c!r} (needed by every source of the mix)", file=where, field=c)


def mix_windows(parts: Sequence[MixPart], *, context: int, reward: str = S.DEFAULT_REWARD,
                obs_keys: Sequence[str] = S.DEFAULT_OBS_KEYS, priority: str | None = None, alpha: float = 0.6,
                beta: float = 0.4, seed: int = 0, rtg_scale: float | None = None) -> tuple[M.MixedSampler, Any, float]:
    """A MixedSampler of DT windows over the parts, with the normaliser and RTG scale it shares:
    (sampler, Normalizer, rtg_scale); rtg_scale defaults to 1 / the largest absolute return in the mix."""

    arrays = [episode_arrays(p.selection, reward, obs_keys) for p in parts]
    normalizer = Normalizer.from_data(np.concatenate([a.states for a in arrays]))
    if rtg_scale is None:
        largest = max(float(np.abs(episode_returns(a.rewards, a.offsets)).max()) for a in arrays)
        rtg_scale = 1.0 / max(largest, 1.0)
    items = [M.WindowItems(WindowSampler(a, context, rtg_scale, normalizer, seed)) for a in arrays]
    return _sampler(parts, items, priority, alpha, beta, seed), normalizer, rtg_scale


def mix_transitions(parts: Sequence[MixPart], *, reward: str = S.DEFAULT_REWARD,
                    obs_keys: Sequence[str] = S.DEFAULT_OBS_KEYS, priority: str | None = None, alpha: float = 0.6,
                    beta: float = 0.4, seed: int = 0, normalize: bool = False) -> M.MixedSampler:
    """A MixedSampler of n-step transitions (`dtdata returns` first) over the parts; obs normalised with the
    mix's mean and std if `normalize`."""

    arrays = [p.selection.transitions(reward, obs_keys) for p in parts]
    normalizer = Normalizer.from_data(np.concatenate([a.obs for a in arrays])) if normalize else None
    items = [TransitionSampler(a, normalizer) for a in arrays]
    return _sampler(parts, items, priority, alpha, beta, seed)


def _sampler(parts: Sequence[MixPart], items: list[Any], priority: str | None, alpha: float, beta: float,
             seed: int) -> M.MixedSampler:
    priorities = [None if priority is None else step_priorities(p.selection, priority) for p in parts]
    try:
        sources = [M.Source(p.name, it, p.ratio, pr) for p, it, pr in zip(parts, items, priorities, strict=True)]
        return M.MixedSampler(sources, alpha, beta, seed)
    except ValueError as exc:
        raise ConfigError(str(exc), field="--mix") from None


def check_same_reward(parts: Sequence[MixPart], reward: str) -> None:
    """Every source's reward must be defined alike, or their returns would not mean the same."""
    first = parts[0]
    want = first.selection.store.meta(first.selection.task).reward(reward)
    for p in parts[1:]:
        have = p.selection.store.meta(p.selection.task).reward(reward)
        if have != want:
            raise ConfigError(f"source {p.name!r} defines {reward} as {have}, {first.name!r} as {want}; their "
                              "returns would not mean the same (relabel one like the other)", field="--mix")


def window_mix(store: Any, task: str, spec: Any, mix: Sequence[tuple[str, float]] | None, priority: str | None,
               alpha: float) -> tuple[M.WindowMix, list[dict[str, Any]]]:
    """`dtdata train --mix`: the WindowMix of the named sources (`demos` = the episodes `spec` chooses) and
    what run.json records of each (name, store, task, episodes, steps, ratio)."""

    demos = Selection(store, task, choose_episodes(store, task, spec))
    parts = [MixPart(name, resolve(name, demos), ratio) for name, ratio in (mix or ((DEMOS, 1.0),))]
    for p in parts:
        _check_columns(p.selection, [S.reward_column(spec.reward)], spec.obs_keys)
    check_same_reward(parts, spec.reward)
    arrays = tuple(episode_arrays(p.selection, spec.reward, spec.obs_keys) for p in parts)
    priorities = tuple(None if priority is None else step_priorities(p.selection, priority) for p in parts)
    try:
        result = M.WindowMix(tuple(p.name for p in parts), arrays, tuple(p.ratio for p in parts), priorities,
                             alpha)
        for p, pr in zip(parts, priorities, strict=True):  # the checks a sampler makes, before training starts
            if pr is not None:
                M.check_priorities(pr, len(pr), p.name)
    except ValueError as exc:
        raise ConfigError(str(exc), field="--mix") from None
    record = [{"name": p.name, "store": str(p.selection.store.path), "task": p.selection.task,
               "episodes": len(p.selection), "steps": p.selection.num_steps, "ratio": p.ratio} for p in parts]
    return result, record
