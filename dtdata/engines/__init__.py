"""Engines run per-episode work: a local process pool by default, Ray for clusters.

An engine has one method, `map(fn, items, args=()) -> iterator of fn(*args, item)` in input order; `fn`
must be a module-level function (it is pickled to the workers). Every engine gives the same results and the
same failures: an exception raised by `fn` arrives as itself (type, message, file, episode, field), and a
worker process lost mid-run (killed, out of memory, its node gone) raises `dtdata.errors.EngineError`.

Only the standard library's light modules are imported here: the process pool and ray are imported when an
engine runs, so the CLI reads `ENGINE_HELP` without them.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from dtdata.engines import ray as ray_pool  # ray itself is imported when the engine runs
from dtdata.errors import ConfigError

#: engine name -> what it is, as `--engine`'s help lists them
ENGINE_HELP = {"local": "a process pool on this machine", "ray": "a Ray cluster; needs the ray extra"}
ENGINES = tuple(ENGINE_HELP)


@dataclass(frozen=True)
class LocalEngine:
    """A process pool on this machine. `inherit` forks the workers from this process, so that they start
    with what it has already built (imported modules, simulator envs) instead of building it each."""

    workers: int = 1
    inherit: bool = False

    def map(self, fn: Callable[..., Any], items: Iterable[Any], args: tuple[Any, ...] = ()) -> Iterator[Any]:
        from dtdata.engines import local as local_pool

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


@dataclass(frozen=True)
class EngineOptions:
    """Where per-episode work runs: the engine's name, its worker count and a Ray address. Every command that
    takes `--engine` / `--workers` / `--address` checks them here, once, when its config is made."""

    name: str = "local"
    workers: int = 1
    address: str | None = None

    def __post_init__(self) -> None:
        if isinstance(self.workers, bool) or not isinstance(self.workers, int) or self.workers < 1:
            raise ConfigError(f"--workers must be an integer >= 1, got {self.workers!r}")
        if self.name not in ENGINES:
            raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}, got {self.name!r}")
        if self.address is not None and self.name != "ray":
            raise ConfigError("--address is for --engine ray")


def get_engine(name: str, *, workers: int = 1, address: str | None = None, inherit: bool = False) -> Engine:
    """The engine called `name`; a ConfigError for options `EngineOptions` refuses, or for ray when it is not
    installed.

    `inherit` (local only) forks workers from this process: for work whose state is plain memory (MuJoCo
    models, numpy), never for torch or rendering contexts.
    """
    options = EngineOptions(name, workers, address)
    if options.name == "local":
        return LocalEngine(options.workers, inherit)
    ray_pool.require_ray()
    return RayEngine(options.workers, options.address)
