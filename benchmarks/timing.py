"""Timing helpers shared by the benchmarks: every side is timed several times, the sides alternating, and
reported by its minimum (the least disturbed run) and its median (the typical one). The machines are
shared and one run moves by ±30%: a single timing of each side says little.
"""

from __future__ import annotations

import cProfile
import io
import pstats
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


def profiled(fn: Callable[[], object]) -> cProfile.Profile:
    """fn() once under cProfile, in this process."""
    prof = cProfile.Profile()
    prof.enable()
    fn()
    prof.disable()
    return prof


def top_functions(prof: cProfile.Profile, n: int, order: str = "tottime") -> str:
    """pstats' listing of the `n` first functions by `order`."""
    out = io.StringIO()
    pstats.Stats(prof, stream=out).sort_stats(order).print_stats(n)
    return out.getvalue()


def own_total(prof: cProfile.Profile) -> float:
    """Every function's own time: the seconds the profile covers."""
    return sum(v[2] for v in pstats.Stats(prof).stats.values())


def cumulative_by_part(prof: cProfile.Profile, parts: dict[str, tuple[str, str]]) -> dict[str, float]:
    """label -> cumulative seconds of the functions named `name` in a file whose path holds `part`."""
    stats = pstats.Stats(prof).stats  # (file, line, name) -> (cc, nc, tt, ct, callers)
    return {label: sum(v[3] for (f, _, n), v in stats.items() if n == name and part in f)
            for label, (part, name) in parts.items()}
