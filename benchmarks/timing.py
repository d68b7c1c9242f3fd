"""Timing helpers shared by the benchmarks: every side is timed several times, the sides alternating, and
reported by its minimum (the least disturbed run) and its median (the typical one). The machines are
shared and one run moves by ±30%: a single timing of each side says little.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from typing import Any


def summary(runs: list[float]) -> dict[str, Any]:
    return {"runs": [round(r, 6) for r in runs], "min": min(runs), "median": statistics.median(runs)}


def alternate(sides: dict[str, Callable[[], float]], repeats: int) -> dict[str, dict[str, Any]]:
    """Each side's seconds over `repeats` rounds (A, B, C, A, B, C, ...): {side: {"runs", "min", "median"}}.

    A side is a callable returning the seconds it measured (so it can leave its own set-up out)."""
    if repeats < 1:
        raise ValueError(f"repeats must be >= 1, got {repeats}")
    runs: dict[str, list[float]] = {name: [] for name in sides}
    for _ in range(repeats):
        for name, side in sides.items():
            runs[name].append(float(side()))
    return {name: summary(values) for name, values in runs.items()}


def per_call(fn: Callable[[], object], number: int, warmup: int = 2) -> Callable[[], float]:
    """A side timing `number` calls of `fn`, in seconds per call (after `warmup` untimed calls, once)."""
    warmed = [False]

    def side() -> float:
        if not warmed[0]:
            for _ in range(warmup):
                fn()
            warmed[0] = True
        t0 = time.perf_counter()
        for _ in range(number):
            fn()
        return (time.perf_counter() - t0) / number

    return side


def ratio(slow: dict[str, Any], fast: dict[str, Any]) -> dict[str, float]:
    """slow / fast by median and by minimum."""
    return {"median": slow["median"] / fast["median"], "min": slow["min"] / fast["min"]}
