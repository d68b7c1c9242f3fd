"""The one cache of simulator objects a process keeps between the episodes it is given.

A worker of relabel, obs or evaluate builds its env (a Replayer, an Observer, evaluate's envs and policy) on its
first episode and keeps it for the next: building one costs seconds, an episode milliseconds. Each object is
kept under its kind and a key of everything it was built from (env_args, signals, request, checkpoint), so a
task whose sources differ keeps one per source. A kind that holds one object at a time (`only=True`: evaluate's
policy and its envs) closes the old one when another key is asked for. The parent process can build an object
here before it forks its workers, which then start with it.

`release()` closes everything and hands back what their envs, compiled models and MuJoCo's mesh cache held.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any, TypeVar

from dtdata.sim import memory

T = TypeVar("T")

_CACHE: dict[tuple[str, str], tuple[Any, Callable[[Any], None] | None]] = {}


def get(kind: str, key: Any, build: Callable[[], T], *, close: Callable[[T], None] | None = None,
        only: bool = False) -> T:
    """The `kind` object built from `key` in this process, built by `build()` on first use; `close(obj)` is
    called when it is dropped. `only`: the kind holds one object, and another key replaces it."""
    k = json.dumps(key, sort_keys=True, default=str)
    entry = _CACHE.get((kind, k))
    if entry is None:
        if only:
            _drop(kind)
        entry = _CACHE[(kind, k)] = (build(), close)
    return entry[0]


def count(kind: str) -> int:
    """How many `kind` objects this process holds."""
    return sum(1 for c, _ in _CACHE if c == kind)


def release(kind: str | None = None) -> None:
    """Close and drop this process's objects (of `kind`, or all, then free what the simulator held)."""
    _drop(kind)
    if kind is None:
        from dtdata.sim import env as E

        E.clear_model_cache()
        memory.clear_mesh_cache()
        memory.release()


def _drop(kind: str | None) -> None:
    for key in [k for k in _CACHE if kind is None or k[0] == kind]:
        obj, close = _CACHE.pop(key)
        if close is not None:
            close(obj)
