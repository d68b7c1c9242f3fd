"""Engines run per-episode work: a local process pool by default, Ray for clusters.

An engine has one method, `map(fn, items, args=()) -> iterator of fn(*args, item)` in input order; `fn`
must be a module-level function (it is pickled to the workers). Every engine gives the same results and the
same failures: an exception raised by `fn` arrives as itself (type, message, file, episode, field), and a
worker process lost mid-run (killed, out of memory, its node gone) raises `dtdata.errors.EngineError`.

Only the standard library is imported here (ray itself is imported when its engine runs).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from dtdata.engines import local as local_pool
from dtdata.engines import ray as ray_pool
from dtdata.errors import ConfigError

ENGINES = ("local", "ray")


@dataclass(frozen=True)
class LocalEngine:
    """A process pool on this machine. `inherit` forks the workers from this process, so that they start
    with what it has already built (imported modules, simulator envs) instead of building it each."""

    workers: int = 1
    inherit: bool = False

    def map(self, fn: Callable[..., Any], items: Iterable[Any], args: tuple[Any, ...] = ()) -> Iterator[Any]:
        start = "fork" if self.inherit else "spawn"
        return local_pool.map_ordered(fn, items, workers=self.workers, args=args, start_method=start)


@dataclass(frozen=True)
class RayEngine:
    """Ray actors, one CPU each; `address` None joins the running instance or RAY_ADDRESS, else starts one."""

    workers: int = 1
    address: str | None = None

    def map(self, fn: Callable[..., Any], items: Iterable[Any], args: tuple[Any, ...] = ()) -> Iterator[Any]:
        return ray_pool.map_ordered(fn, items, workers=self.workers, address=self.address, args=args)


Engine = LocalEngine | RayEngine


def get_engine(name: str, *, workers: int = 1, address: str | None = None, inherit: bool = False) -> Engine:
    """The engine called `name`; a ConfigError for an unknown name, or for ray when it is not installed.

    `inherit` (local only) forks workers from this process: for work whose state is plain memory (MuJoCo
    models, numpy), never for torch or rendering contexts.
    """
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    if name == "local":
        if address is not None:
            raise ConfigError("--address is for --engine ray")
        return LocalEngine(workers, inherit)
    if name == "ray":
        ray_pool.require_ray()
        return RayEngine(workers, address)
    raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}, got {name!r}")
