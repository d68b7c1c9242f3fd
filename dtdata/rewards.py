"""The reward registry: name -> definition. The CLI's choices, the store's columns and evaluation all come from it.

Every reward is a function of per-transition replay signals (arrays over t = 0..N-1, each describing the next
state s_{t+1}): `success` (bool) and, where needed, `dense` (robosuite's shaped reward). A definition names the
signals it needs, so replay computes nothing more.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtdata.errors import ConfigError

SIGNAL_SUCCESS = "success"
SIGNAL_DENSE = "dense"
BASES = ("dense", "sparse", "zero")
DEFAULT_HORIZON = 500
DEFAULT_BASE = "dense"


@dataclass(frozen=True)
class RewardParams:
    """Parameters of the parametrised rewards (semi-sparse); ignored by the others."""

    horizon: int = DEFAULT_HORIZON
    base: str = DEFAULT_BASE

    def __post_init__(self) -> None:
        if self.horizon < 0:
            raise ConfigError(f"--horizon must be >= 0, got {self.horizon}")
        if self.base not in BASES:
            raise ConfigError(f"--base must be one of {', '.join(BASES)}, got {self.base!r}")


@dataclass(frozen=True)
class RewardDef:
    name: str
    needs: Callable[[RewardParams], frozenset[str]]  # the replay signals it reads, given its parameters
    fn: Callable[[Mapping[str, np.ndarray], RewardParams], np.ndarray]
    describe: Callable[[RewardParams], dict[str, Any]] = field(default=lambda p: {})
    help: str = ""

    def compute(self, signals: Mapping[str, np.ndarray], params: RewardParams) -> np.ndarray:
        missing = self.needs(params) - set(signals)
        if missing:
            raise ConfigError(f"reward {self.name!r} needs replay signals {sorted(missing)}")
        return np.asarray(self.fn(signals, params), dtype=np.float64)


def sparse(signals: Mapping[str, np.ndarray], params: RewardParams) -> np.ndarray:
    """1.0 where the task succeeds at s_{t+1}, else 0.0."""
    return signals[SIGNAL_SUCCESS].astype(np.float64)


def dense(signals: Mapping[str, np.ndarray], params: RewardParams) -> np.ndarray:
    """robosuite's shaped reward at s_{t+1} (reward_shaping=True, reward_scale from env_args)."""
    return np.asarray(signals[SIGNAL_DENSE], dtype=np.float64)


def semi_sparse_from(base: np.ndarray, success: np.ndarray, horizon: int) -> np.ndarray:
    """r_t = base_t before the first success t*, base_{t*} + max(H - (t*+1), 0) at it, 0 after it.

    Without a success the episode keeps its base reward and gets no bonus: the seed's loader gave failed
    trajectories the bonus too, which made a failure look as good as a fast success.
    """
    base = np.asarray(base, dtype=np.float64)
    out = base.copy()
    hits = np.flatnonzero(success)
    if hits.size:
        t_star = int(hits[0])
        out[t_star] += max(horizon - (t_star + 1), 0)
        out[t_star + 1 :] = 0.0
    return out


def semi_sparse(signals: Mapping[str, np.ndarray], params: RewardParams) -> np.ndarray:
    success = signals[SIGNAL_SUCCESS]
    if params.base == "dense":
        base = signals[SIGNAL_DENSE]
    elif params.base == "sparse":
        base = success.astype(np.float64)
    else:
        base = np.zeros(success.shape, dtype=np.float64)
    return semi_sparse_from(base, success, params.horizon)


def _semi_signals(params: RewardParams) -> frozenset[str]:
    return frozenset({SIGNAL_SUCCESS, SIGNAL_DENSE}) if params.base == "dense" else frozenset({SIGNAL_SUCCESS})


REWARDS: dict[str, RewardDef] = {
    "dense": RewardDef("dense", lambda p: frozenset({SIGNAL_DENSE}), dense, help="robosuite's shaped reward"),
    "sparse": RewardDef("sparse", lambda p: frozenset({SIGNAL_SUCCESS}), sparse, help="1 on success, else 0"),
    "semi-sparse": RewardDef(
        "semi-sparse",
        _semi_signals,
        semi_sparse,
        describe=lambda p: {"horizon": p.horizon, "base": p.base},
        help="base reward plus max(H - t*-1, 0) at the first success, 0 after it",
    ),
}


def get(name: str) -> RewardDef:
    try:
        return REWARDS[name]
    except KeyError:
        raise ConfigError(f"unknown reward {name!r} (known: {', '.join(REWARDS)})") from None


def signals_needed(names: list[str], params: RewardParams) -> frozenset[str]:
    """The replay signals a set of rewards needs (semi-sparse without a dense base needs no dense reward)."""
    out: set[str] = {SIGNAL_SUCCESS}  # success is always written
    for name in names:
        out |= get(name).needs(params)
    return frozenset(out)


def definition(name: str, params: RewardParams, env_kwargs: Mapping[str, Any]) -> dict[str, Any]:
    """What the manifest records for a relabelled reward: enough to say exactly what the column means."""
    d: dict[str, Any] = dict(get(name).describe(params))
    if name == "dense" or (name == "semi-sparse" and params.base == "dense"):
        d["reward_shaping"] = True
        d["reward_scale"] = env_kwargs.get("reward_scale", 1.0)
    return d
