"""Success rates and their uncertainty: the Wilson interval of one evaluation and the summary figures of a set
of played episodes. Pure Python and numpy: no simulator, no torch (`make mutate` mutates this module)."""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

Z95 = 1.959963984540054  # standard normal quantile of 0.975


def wilson_interval(successes: int, n: int, z: float = Z95) -> tuple[float, float]:
    """The Wilson score interval of a binomial proportion (95% for the default z); (0, 1) when n = 0. Its ends
    are exactly 0 with no success and exactly 1 with no failure (the formula's rounding leaves ~1e-17)."""
    if n <= 0:
        return (0.0, 1.0)
    p = successes / n
    denom = 1 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    low = 0.0 if successes <= 0 else max(0.0, centre - half)
    high = 1.0 if successes >= n else min(1.0, centre + half)
    return (low, high)


@dataclass(frozen=True)
class EpisodeRow:
    """One played episode as an evaluation records it (a row of eval.json's `rows`)."""

    seed: int
    success: bool
    success_step: int | None  # 1-based step of the first success; None if never
    length: int
    ret: float  # the return of the reward the policy was trained on ("return" in eval.json)
    target_return: float

    def to_dict(self) -> dict[str, Any]:
        return {"seed": self.seed, "success": self.success, "success_step": self.success_step,
                "length": self.length, "return": self.ret, "target_return": self.target_return}

    @classmethod
    def of(cls, d: Mapping[str, Any]) -> EpisodeRow:
        step = d.get("success_step")
        return cls(int(d["seed"]), bool(d["success"]), None if step is None else int(step), int(d["length"]),
                   float(d["return"]), float(d.get("target_return", math.nan)))


@dataclass(frozen=True)
class EpisodeSummary:
    """What a set of played episodes says: counts, the success rate and its interval, returns and lengths."""

    episodes: int
    successes: int
    success_rate: float
    success_ci95: tuple[float, float]
    return_mean: float
    return_std: float  # population standard deviation (ddof 0)
    length_mean: float
    success_step_mean: float | None  # mean 1-based step of the first success, over the successful episodes


def summarise_rows(rows: Sequence[EpisodeRow]) -> EpisodeSummary:
    """The summary of played episodes, one row each."""
    n = len(rows)
    if n == 0:
        raise ValueError("no episodes to summarise")
    returns = np.array([r.ret for r in rows], dtype=np.float64)
    wins = sum(r.success for r in rows)
    steps = [r.success_step for r in rows if r.success]
    return EpisodeSummary(
        episodes=n, successes=wins, success_rate=wins / n, success_ci95=wilson_interval(wins, n),
        return_mean=float(returns.mean()), return_std=float(returns.std()),
        length_mean=float(np.mean([r.length for r in rows])),
        success_step_mean=float(np.mean(steps)) if steps else None,
    )


# --- claims about a learner: several training seeds, each evaluated on the same episode seeds -----------------

BOOTSTRAP_DRAWS = 10_000
ALPHA = 0.05


@dataclass(frozen=True)
class SeedGroup:
    """Runs of one configuration that differ only in their training seed: success over training seeds and
    episodes. The interval is a hierarchical bootstrap's (see `hierarchical_interval`)."""

    seeds: tuple[int, ...]
    success_rates: tuple[float, ...]  # per training seed
    success_mean: float  # mean of the per-seed rates
    success_ci95: tuple[float, float]
    return_mean: float  # mean of the per-seed mean returns
    episodes: int  # evaluation episodes per seed (the fewest, if they differ)


def hierarchical_interval(successes: Sequence[Sequence[bool]], draws: int = BOOTSTRAP_DRAWS,
                          seed: int = 0) -> tuple[float, float]:
    """95% percentile interval of the mean success rate, resampling at both levels: training seeds with
    replacement, then within each drawn seed its evaluation episodes with replacement. One seed: episodes only
    (the interval then says nothing of training variance). Deterministic for a given `seed`."""
    groups = [np.asarray(s, dtype=np.float64) for s in successes]
    if not groups or any(len(g) == 0 for g in groups):
        raise ValueError("every training seed needs at least one evaluation episode")
    rng = np.random.default_rng(seed)
    k = len(groups)
    picks = rng.integers(0, k, size=(draws, k))  # [draws, k] training seeds drawn
    means = np.zeros(draws)
    for j in range(k):
        chosen = picks[:, j]  # [draws] which seed fills slot j of each draw
        for i, g in enumerate(groups):
            rows = np.flatnonzero(chosen == i)
            if rows.size:
                episodes = rng.integers(0, len(g), size=(rows.size, len(g)))
                means[rows] += g[episodes].mean(axis=1)
    means /= k
    low, high = np.quantile(means, [ALPHA / 2, 1 - ALPHA / 2])
    return (float(low), float(high))


def seed_group(seeds: Sequence[int], successes: Sequence[Sequence[bool]], returns: Sequence[Sequence[float]],
               draws: int = BOOTSTRAP_DRAWS) -> SeedGroup:
    """The summary of one configuration trained with several seeds: successes[i] and returns[i] are the
    evaluation episodes of the run trained with seeds[i]."""
    if not (len(seeds) == len(successes) == len(returns)) or not seeds:
        raise ValueError("one list of episodes per training seed, and at least one seed")
    rates = tuple(float(np.mean(s)) for s in successes)
    return SeedGroup(
        seeds=tuple(int(s) for s in seeds), success_rates=rates, success_mean=float(np.mean(rates)),
        success_ci95=hierarchical_interval(successes, draws), return_mean=float(np.mean([np.mean(r) for r in returns])),
        episodes=min(len(s) for s in successes),
    )


@dataclass(frozen=True)
class Verdict:
    """Group a against group b: "above", "below", "level" (the test finds no difference at ALPHA), or
    "no verdict" (too few training seeds to test); `p` is Welch's two-sided p-value, when there is one."""

    verdict: str
    p: float | None
    test: str = "Welch's t-test on per-seed success rates, two-sided, alpha 0.05"


def compare_groups(a: Sequence[float], b: Sequence[float], alpha: float = ALPHA) -> Verdict:
    """Welch's t-test of the per-seed success rates of a against b. Each seed's rate already averages its
    evaluation episodes, so its spread across seeds holds both training and evaluation noise. Fewer than 2
    seeds on a side: no verdict (one seed cannot tell a learner from a run)."""
    x, y = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    if len(x) < 2 or len(y) < 2:
        return Verdict("no verdict", None)
    diff = float(x.mean() - y.mean())
    vx, vy = x.var(ddof=1) / len(x), y.var(ddof=1) / len(y)
    if vx + vy == 0.0:  # every seed of each side alike: any difference is certain, none is level
        p = 0.0 if diff != 0.0 else 1.0
    else:
        from scipy import stats as st

        t = diff / math.sqrt(vx + vy)
        df = (vx + vy) ** 2 / (vx**2 / (len(x) - 1) + vy**2 / (len(y) - 1))  # Welch–Satterthwaite
        p = float(2 * st.t.sf(abs(t), df))
    if p >= alpha:
        return Verdict("level", p)
    return Verdict("above" if diff > 0 else "below", p)
