"""The local engine: a process pool over episodes, results in input order, a bounded number in flight."""

from __future__ import annotations

import ctypes
import multiprocessing as mp
import os
import signal
import sys
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from concurrent.futures import Future, ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool
from typing import Any, TypeVar

from dtdata.errors import EngineError

T = TypeVar("T")
R = TypeVar("R")


_PR_SET_PDEATHSIG = 1  # prctl option (linux/prctl.h)


def _init_worker() -> None:
    # One env per worker and one core each: BLAS/OpenMP threads would only fight over the cores.
    os.environ["OMP_NUM_THREADS"] = "1"
    os.environ["MKL_NUM_THREADS"] = "1"
    os.environ["OPENBLAS_NUM_THREADS"] = "1"


def process_pool(workers: int, *, start_method: str = "spawn", initializer: Callable[..., object] | None = None,
                 initargs: tuple[Any, ...] = ()) -> ProcessPoolExecutor:
    """A process pool whose workers end with this process (_die_with_parent), then run `initializer(*initargs)`:
    every pool dtdata starts is made here."""
    return ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context(start_method),
                               initializer=_start_worker, initargs=(os.getpid(), initializer, initargs))


def _start_worker(parent: int, initializer: Callable[..., object] | None, initargs: tuple[Any, ...]) -> None:
    _die_with_parent(parent)
    if initializer is not None:
        initializer(*initargs)


def _die_with_parent(parent: int) -> None:
    """On Linux, end this worker when the command that started it dies, however it died: a killed command
    (a scheduler's SIGTERM, kill -9) would otherwise leave its workers waiting for work that never comes."""
    if not sys.platform.startswith("linux"):
        return
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # it died before prctl took effect
        os._exit(1)


def map_ordered(
    fn: Callable[..., R],
    items: Iterable[T],
    *,
    workers: int = 1,
    args: tuple[Any, ...] = (),
    window: int | None = None,
    start_method: str = "spawn",
) -> Iterator[R]:
    """fn(*args, item) for each item, yielded in input order.

    workers == 1 runs in this process (no start-up cost, same results). Otherwise a pool (spawned, or forked
    from this process), with at most `window` items in flight so that a large store is never all pickled at
    once.
    """
    if workers <= 1:
        for item in items:
            yield fn(*args, item)
        return
    window = window or 4 * workers
    with process_pool(workers, start_method=start_method, initializer=_init_worker) as pool:
        pending: deque[Future[R]] = deque()
        try:
            for item in items:
                pending.append(pool.submit(fn, *args, item))
                if len(pending) >= window:
                    yield pending.popleft().result()
            while pending:
                yield pending.popleft().result()
        except BrokenProcessPool as exc:
            raise EngineError(
                "a worker process died (killed or out of memory); re-run the command to finish: "
                "completed shards are kept"
            ) from exc
        finally:
            for f in pending:
                f.cancel()
