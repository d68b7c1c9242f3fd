"""Discounted and n-step returns of a per-step reward, episode by episode: the targets of Q-learners that learn
from demonstrations (DQfD's 1-step and n-step losses, R2D3).

For one episode of N transitions with rewards r_0..r_{N-1} (r_t describes s_{t+1}, DESIGN.md):

- discounted return-to-go: G_t = r_t + γ·G_{t+1}, G_{N-1} = r_{N-1};
- n-step return: R^(n)_t = Σ_{k=0}^{m-1} γ^k·r_{t+k} with m = min(n, N - t) rewards;
- bootstrap: the target is R^(n)_t + discount_t·V(s_{t+n}), with s_{t+n} = states[t+n] and discount_t = γ^n
  where t + n ≤ N - 1; where the episode ends first (t + n ≥ N) there is no state to bootstrap from: the
  bootstrap step is -1 and the discount 0.

An episode's end is taken as terminal (END_TERMINAL): demonstrations end when the task is done, and
semi-sparse already counts the rest of the horizon in its success bonus. Pure numpy over concatenated
episodes (rewards [T], offsets [n_episodes + 1]); the work is vectorised across episodes, so a Python loop
runs once per step position (at most the longest episode), never once per step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np

from dtdata.errors import ConfigError

DEFAULT_GAMMA = 0.99
DEFAULT_N = 10  # DQfD's n
END_TERMINAL = "terminal"
NO_BOOTSTRAP = -1  # the bootstrap step where the episode ends within the n steps


@dataclass(frozen=True)
class ReturnParams:
    """γ and n of the discounted and n-step returns."""

    gamma: float = DEFAULT_GAMMA
    n: int = DEFAULT_N

    def __post_init__(self) -> None:
        if not (isinstance(self.gamma, int | float) and math.isfinite(self.gamma) and 0 <= self.gamma <= 1):
            raise ConfigError(f"--gamma must be in [0, 1], got {self.gamma!r}")
        if isinstance(self.n, bool) or not isinstance(self.n, int) or self.n < 1:
            raise ConfigError(f"--n must be an integer >= 1, got {self.n!r}")

    def describe(self) -> dict[str, Any]:
        """What the manifest records beside the reward's definition."""
        return {"gamma": float(self.gamma), "n": int(self.n), "end": END_TERMINAL}


@dataclass(frozen=True)
class NStep:
    """n-step returns of concatenated episodes, row for row with the rewards."""

    ret: np.ndarray  # [T] float64, R^(n)_t
    bootstrap: np.ndarray  # [T] int32, step t+n within the episode, NO_BOOTSTRAP where the episode ends first
    discount: np.ndarray  # [T] float64, γ^n, 0 where the episode ends first


def _check(rewards: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    r = np.asarray(rewards, dtype=np.float64)
    o = np.asarray(offsets, dtype=np.int64)
    if r.ndim != 1 or o.ndim != 1 or o.shape[0] < 1 or o[0] != 0 or o[-1] != r.shape[0] or np.any(np.diff(o) < 1):
        raise ValueError(f"offsets must rise strictly from 0 to the reward count {r.shape[0]}; got {o.tolist()[:8]}")
    return r, o


def discounted_returns(rewards: np.ndarray, offsets: np.ndarray, gamma: float) -> np.ndarray:
    """G_t = r_t + γ·G_{t+1} within each episode. rewards [T] -> [T] float64."""
    r, o = _check(rewards, offsets)
    lengths, last = np.diff(o), o[1:] - 1  # [E], [E] row of each episode's last step
    g = np.zeros_like(r)
    g[last] = r[last]
    for j in range(1, int(lengths.max(initial=0))):  # j steps before each episode's end
        rows = last[lengths > j] - j
        g[rows] = r[rows] + gamma * g[rows + 1]
    return g


def nstep_returns(rewards: np.ndarray, offsets: np.ndarray, gamma: float, n: int) -> NStep:
    """R^(n)_t, its bootstrap step and discount (module docstring). rewards [T] -> NStep of [T] arrays."""
    r, o = _check(rewards, offsets)
    lengths = np.diff(o)
    step = np.arange(r.shape[0], dtype=np.int64) - np.repeat(o[:-1], lengths)  # [T] t within its episode
    left = np.repeat(lengths, lengths) - step  # [T] N - t: rewards from t to the episode's end
    ret = np.zeros_like(r)
    for k in range(min(n, int(lengths.max(initial=0)))):
        alive = k < left  # r_{t+k} is inside t's episode
        rows = np.flatnonzero(alive)
        ret[rows] += (gamma**k) * r[rows + k]
    inside = n < left  # t + n <= N - 1: s_{t+n} is a recorded state
    bootstrap = np.where(inside, step + n, NO_BOOTSTRAP).astype(np.int32)
    discount = np.where(inside, float(gamma) ** n, 0.0)
    return NStep(ret, bootstrap, discount)
