"""n-step transitions for Q-learners: (obs_t, a_t, R^(n)_t, obs_{t+n}, discount_t) batches, drawn uniformly
over steps or by index (dtdata/learn/mixing.py draws them prioritised and mixed with other sources).

The n-step return, its bootstrap step and discount come from the store (`dtdata returns`, dtdata/returns.py);
a Q-learner's target is ret + discount · max_a Q(next_obs, a). Where the episode ends within the n steps the
discount is 0 and next_obs is zeros: there is no recorded state to bootstrap from.

numpy only; `to_torch` imports torch.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import TYPE_CHECKING

import numpy as np

from dtdata.learn.windows import Normalizer

if TYPE_CHECKING:
    import torch


@dataclass(frozen=True)
class TransitionArrays:
    """Concatenated steps of some episodes with their n-step targets; episode i is rows offsets[i]:offsets[i+1]."""

    obs: np.ndarray  # [T, S] float32, the chosen obs keys side by side
    actions: np.ndarray  # [T, A] float32
    returns: np.ndarray  # [T] float64, R^(n)_t
    bootstrap: np.ndarray  # [T] int64, the row of s_{t+n} in these arrays, -1 where the episode ends first
    discount: np.ndarray  # [T] float64, γ^n, 0 where the episode ends first
    offsets: np.ndarray  # [n_episodes + 1] int64

    def __post_init__(self) -> None:
        total = self.obs.shape[0]
        if self.obs.ndim != 2 or self.actions.ndim != 2:
            raise ValueError(f"obs and actions must be [T, S] and [T, A]; got {self.obs.shape}, {self.actions.shape}")
        for name in ("actions", "returns", "bootstrap", "discount"):
            if getattr(self, name).shape[0] != total:
                raise ValueError(f"{name} has {getattr(self, name).shape[0]} rows, obs has {total}")
        if self.offsets[0] != 0 or self.offsets[-1] != total or np.any(np.diff(self.offsets) < 1):
            raise ValueError(f"offsets must rise strictly from 0 to {total}")
        b = self.bootstrap
        if np.any((b < -1) | (b >= total)):
            raise ValueError("bootstrap rows must be -1 or rows of these arrays")
        if np.any(self.discount[b == -1] != 0):
            raise ValueError("a transition without a bootstrap row must have discount 0")

    @property
    def n_steps(self) -> int:
        return int(self.obs.shape[0])


@dataclass(frozen=True)
class TransitionBatch:
    obs: np.ndarray  # [B, S] float32
    action: np.ndarray  # [B, A] float32
    ret: np.ndarray  # [B] float64, R^(n)
    next_obs: np.ndarray  # [B, S] float32, obs of s_{t+n}; zeros where discount is 0
    discount: np.ndarray  # [B] float64, γ^n or 0


class TransitionSampler:
    """Transitions by row (`take`) or uniformly over all steps (`sample`); obs normalised if a Normalizer is given."""

    def __init__(self, data: TransitionArrays, normalizer: Normalizer | None = None, seed: int = 0) -> None:
        self.data = data
        obs = normalizer.apply(data.obs) if normalizer is not None else data.obs.astype(np.float32)
        self._obs = np.concatenate([obs, np.zeros_like(obs[:1])])  # [T+1, S]: row T is the zero "no state"
        self._next = np.where(data.bootstrap >= 0, data.bootstrap, data.n_steps)  # [T]
        self._rng = np.random.default_rng(seed)

    @property
    def n_items(self) -> int:
        """What `take` indexes: the steps."""
        return self.data.n_steps

    def take(self, rows: np.ndarray) -> TransitionBatch:
        """The transitions of these rows (int [B])."""
        d = self.data
        return TransitionBatch(obs=self._obs[rows], action=d.actions[rows].astype(np.float32), ret=d.returns[rows],
                               next_obs=self._obs[self._next[rows]], discount=d.discount[rows])

    def sample(self, batch_size: int) -> TransitionBatch:
        return self.take(self._rng.integers(0, self.n_items, size=batch_size))


def to_torch(batch: TransitionBatch, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    import torch

    return {f.name: torch.from_numpy(np.ascontiguousarray(getattr(batch, f.name))).to(device) for f in fields(batch)}
