"""Engines run per-episode work: a local process pool by default.

An engine has one method, `map(fn, items, args=()) -> iterator of fn(*args, item)` in input order; `fn`
must be a module-level function (it is pickled to the workers).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass
from typing import Any

from dtdata.errors import ConfigError

ENGINES = ("local",)


@dataclass(frozen=True)
class LocalEngine:
    workers: int = 1

    def map(self, fn: Callable[..., Any], items: Iterable[Any], args: tuple[Any, ...] = ()) -> Iterator[Any]:
        from dtdata.engines.local import map_ordered

        return map_ordered(fn, items, workers=self.workers, args=args)


def get_engine(name: str, *, workers: int = 1, address: str | None = None) -> LocalEngine:
    if name == "local":
        return LocalEngine(workers)
    raise ConfigError(f"--engine must be one of {', '.join(ENGINES)}, got {name!r}")
