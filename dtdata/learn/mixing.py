"""Batches mixed from several sources at fixed ratios (R2D3's demonstration ratio), each source optionally
prioritised (PER, Schaul et al. 2016). Works over any source of items: DT windows (`WindowItems`, one item per
window end, i.e. per step) and n-step transitions (`learn.transitions.TransitionSampler`).

Per batch of B items, source j gets exactly n_j items, the largest-remainder rounding of ratio_j·B (so with
ratios 0.75/0.25 and B = 64 every batch holds 48 and 16; n_j is floor or ceil of ratio_j·B, ties to the source
listed first). Within a source, items are drawn with replacement:
- uniformly (no priorities): every step alike, i.e. episodes ∝ length, as the window sampler draws;
- prioritised: P(i) = p_i^α / Σ_k p_k^α, and each drawn item carries the importance weight
  w_i = (N·P(i))^-β / max_k (N·P(k))^-β, N the source's items, the max over its items with P > 0. The
  normaliser is the source's, not the batch's (the PER paper's "max_i w_i" read over the buffer, as the
  reference implementations do), so a weight does not depend on what else was drawn. Uniform items weigh 1.
A per-episode priority gives each of the episode's steps that priority (`step_priorities`).

numpy only.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, fields
from typing import Any, Protocol

import numpy as np

from dtdata.learn.windows import EpisodeArrays, Windows, WindowSampler


class ItemSource(Protocol):
    """What can be mixed: `n_items` items, fetched by index as one batch dataclass of [k, ...] arrays."""

    @property
    def n_items(self) -> int: ...

    def take(self, index: np.ndarray) -> Any: ...


class WindowItems:
    """A WindowSampler's windows as items: item g is the window ending at global step g."""

    def __init__(self, sampler: WindowSampler) -> None:
        self.sampler = sampler
        self._offsets = sampler.data.offsets.astype(np.int64)

    @property
    def n_items(self) -> int:
        return int(self._offsets[-1])

    def take(self, index: np.ndarray) -> Windows:
        episode = np.searchsorted(self._offsets, index, side="right") - 1  # [k]
        return self.sampler.windows_at(episode, index - self._offsets[episode])


@dataclass(frozen=True)
class Source:
    """One source of a mix: its items, its share of every batch, and optionally its priorities."""

    name: str
    items: ItemSource
    ratio: float
    priorities: np.ndarray | None = None  # [n_items] >= 0, finite; None: uniform

    def __post_init__(self) -> None:
        if not (np.isfinite(self.ratio) and self.ratio > 0):
            raise ValueError(f"mix ratio of {self.name!r} must be > 0, got {self.ratio}")
        if self.items.n_items < 1:
            raise ValueError(f"mix source {self.name!r} has no items")
        if self.priorities is not None:
            check_priorities(self.priorities, self.items.n_items, self.name)


@dataclass(frozen=True)
class MixedBatch:
    batch: Any  # the items' batch dataclass (Windows, TransitionBatch), rows grouped by source in listed order
    source: np.ndarray  # [B] int64, index of the source each row came from
    index: np.ndarray  # [B] int64, the item within its source (for update_priorities)
    weights: np.ndarray  # [B] float64, importance weights in (0, 1]; 1 for uniform sources


def check_priorities(p: np.ndarray, n: int, name: str) -> None:
    p = np.asarray(p)
    if p.shape != (n,):
        raise ValueError(f"priorities of {name!r} must have one value per item ({n}), got shape {p.shape}")
    bad = np.flatnonzero(~np.isfinite(p) | (p < 0))
    if bad.size:
        raise ValueError(f"priorities of {name!r} must be finite and >= 0; item {int(bad[0])} has {p[bad[0]]}")
    if not np.any(p > 0):
        raise ValueError(f"priorities of {name!r} are all 0: nothing could be drawn")


def step_priorities(per_episode: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Per-episode priorities [E] -> per-step [T]: every step of an episode gets the episode's priority."""
    return np.repeat(np.asarray(per_episode, np.float64), np.diff(offsets))


def per_probabilities(priorities: np.ndarray, alpha: float) -> np.ndarray:
    """P(i) = p_i^α / Σ_k p_k^α (α = 0: uniform over every item; p = 0 is never drawn for α > 0)."""
    q = np.power(np.asarray(priorities, np.float64), alpha)
    return q / q.sum()


def importance_weights(probabilities: np.ndarray, index: np.ndarray, beta: float) -> np.ndarray:
    """w_i = (N·P(i))^-β normalised by the largest weight an item of the source can have."""
    n = probabilities.shape[0]
    smallest = probabilities[probabilities > 0].min()
    return np.power(n * probabilities[index], -beta) / np.power(n * smallest, -beta)


def batch_counts(ratios: Sequence[float], batch_size: int) -> np.ndarray:
    """Items per source in a batch: the largest-remainder rounding of ratio·B (ratios normalised to sum 1)."""
    r = np.asarray(ratios, np.float64)
    exact = r / r.sum() * batch_size
    counts = np.floor(exact).astype(np.int64)
    order = np.argsort(-(exact - counts), kind="stable")
    counts[order[: batch_size - int(counts.sum())]] += 1
    return counts


class MixedSampler:
    """Draws MixedBatches from `sources` at their ratios; prioritised sources by PER with `alpha` and `beta`."""

    def __init__(self, sources: Sequence[Source], alpha: float = 0.6, beta: float = 0.4, seed: int = 0) -> None:
        if not sources:
            raise ValueError("a mix needs at least one source")
        names = [s.name for s in sources]
        if len(set(names)) != len(names):
            raise ValueError(f"mix sources must have distinct names, got {', '.join(names)}")
        total = sum(s.ratio for s in sources)
        if abs(total - 1.0) > 1e-6:
            raise ValueError(f"mix ratios must sum to 1, got {' + '.join(f'{s.ratio:g}' for s in sources)} = {total:g}")
        if not (np.isfinite(alpha) and alpha >= 0):
            raise ValueError(f"alpha must be >= 0, got {alpha}")
        if not (np.isfinite(beta) and 0 <= beta <= 1):
            raise ValueError(f"beta must be in [0, 1], got {beta}")
        self.sources = list(sources)
        self.alpha, self.beta = float(alpha), float(beta)
        self._rng = np.random.default_rng(seed)
        self._p: list[np.ndarray | None] = [None] * len(sources)
        self._cdf: list[np.ndarray | None] = [None] * len(sources)
        self._raw: list[np.ndarray | None] = [None] * len(sources)  # the priorities p (before ^alpha)
        for j, s in enumerate(sources):
            if s.priorities is not None:
                self._set(j, np.asarray(s.priorities, np.float64).copy())

    def _set(self, j: int, priorities: np.ndarray) -> None:
        self._raw[j] = priorities
        self._p[j] = per_probabilities(priorities, self.alpha)
        self._cdf[j] = np.cumsum(self._p[j])

    def probabilities(self, source: int | str) -> np.ndarray:
        """P(i) over a source's items (uniform where it has no priorities)."""
        j = self._index(source)
        p = self._p[j]
        n = self.sources[j].items.n_items
        return np.full(n, 1.0 / n) if p is None else p.copy()

    def update_priorities(self, source: int | str, index: np.ndarray, priorities: np.ndarray) -> None:
        """Set the priorities of some items of a prioritised source (e.g. to new |TD errors|)."""
        j = self._index(source)
        if self._raw[j] is None:
            raise ValueError(f"mix source {self.sources[j].name!r} is not prioritised")
        new = self._raw[j].copy()
        new[np.asarray(index, np.int64)] = np.asarray(priorities, np.float64)
        check_priorities(new, new.shape[0], self.sources[j].name)
        self._set(j, new)

    def _index(self, source: int | str) -> int:
        if isinstance(source, str):
            names = [s.name for s in self.sources]
            if source not in names:
                raise ValueError(f"no mix source {source!r} (sources: {', '.join(names)})")
            return names.index(source)
        return int(source)

    def draw(self, batch_size: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(source [B], index [B], weights [B]) of one batch, grouped by source in listed order."""
        if batch_size < 1:
            raise ValueError(f"batch_size must be >= 1, got {batch_size}")
        counts = batch_counts([s.ratio for s in self.sources], batch_size)
        src, idx, w = [], [], []
        for j, (s, k) in enumerate(zip(self.sources, counts, strict=True)):
            if self._cdf[j] is None:
                index = self._rng.integers(0, s.items.n_items, size=k)
                weights = np.ones(k)
            else:
                cdf = self._cdf[j]
                index = np.searchsorted(cdf, self._rng.random(k) * cdf[-1], side="right")
                index = np.minimum(index, s.items.n_items - 1)  # u·cdf[-1] == cdf[-1] cannot pass the end
                weights = importance_weights(self._p[j], index, self.beta)
            src.append(np.full(k, j, np.int64))
            idx.append(index.astype(np.int64))
            w.append(weights)
        return np.concatenate(src), np.concatenate(idx), np.concatenate(w)

    def sample(self, batch_size: int) -> MixedBatch:
        source, index, weights = self.draw(batch_size)
        parts = [self.sources[j].items.take(index[source == j]) for j in range(len(self.sources))
                 if np.any(source == j)]
        return MixedBatch(concat_batches(parts), source, index, weights)


def concat_batches(parts: Sequence[Any]) -> Any:
    """Batch dataclasses of one type, concatenated field by field along the first axis."""
    kind = type(parts[0])
    return kind(**{f.name: np.concatenate([getattr(p, f.name) for p in parts]) for f in fields(kind)})


@dataclass(frozen=True)
class WindowMix:
    """What a trainer needs to draw mixed DT windows: per source its name, steps, ratio and priorities.

    The trainer normalises states and scales returns-to-go over `combined()` (all the mix's steps), then draws
    through `sampler`. The importance weights are not applied to the DT loss: priorities only change how
    often each window is drawn.
    """

    names: tuple[str, ...]
    arrays: tuple[EpisodeArrays, ...]
    ratios: tuple[float, ...]
    priorities: tuple[np.ndarray | None, ...]
    alpha: float = 0.6
    beta: float = 0.4

    def __post_init__(self) -> None:
        if not (len(self.names) == len(self.arrays) == len(self.ratios) == len(self.priorities) >= 1):
            raise ValueError("a window mix needs one name, arrays, ratio and priorities per source")
        widths = {(a.states.shape[1], a.actions.shape[1]) for a in self.arrays}
        if len(widths) > 1:
            shapes = ", ".join(f"{n} {a.states.shape[1]}/{a.actions.shape[1]}" for n, a in zip(
                self.names, self.arrays, strict=True))
            raise ValueError(f"mix sources must have one state and action width, got (state/action) {shapes}")

    def combined(self) -> EpisodeArrays:
        """Every source's steps, concatenated in listed order."""
        sizes = [a.offsets[-1] for a in self.arrays]
        starts = np.concatenate([[0], np.cumsum(sizes)[:-1]])
        return EpisodeArrays(
            states=np.concatenate([a.states for a in self.arrays]),
            actions=np.concatenate([a.actions for a in self.arrays]),
            rewards=np.concatenate([a.rewards for a in self.arrays]),
            offsets=np.concatenate([[0], *(a.offsets[1:] + s for a, s in zip(self.arrays, starts, strict=True))]),
        )

    def sampler(self, context: int, rtg_scale: float, normalizer: Any, seed: int) -> MixedWindowSampler:
        sources = [Source(n, WindowItems(WindowSampler(a, context, rtg_scale, normalizer, seed)), r, p)
                   for n, a, r, p in zip(self.names, self.arrays, self.ratios, self.priorities, strict=True)]
        return MixedWindowSampler(MixedSampler(sources, self.alpha, self.beta, seed))


class MixedWindowSampler:
    """A MixedSampler of windows where a trainer wants a WindowSampler: `sample(B)` gives the Windows."""

    def __init__(self, mixed: MixedSampler) -> None:
        self.mixed = mixed

    def sample(self, batch_size: int) -> Windows:
        return self.mixed.sample(batch_size).batch
