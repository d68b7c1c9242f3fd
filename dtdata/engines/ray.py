"""The Ray engine: per-episode work on a Ray cluster (or a local Ray instance), results in input order.

`workers` actors, one CPU each and spread over the cluster's nodes, run the calls. An actor is one long-lived
worker process, so what a function caches at module level (replay's one env per worker) is built once per
actor, exactly as in a local pool worker. Each actor holds at most `DEPTH` calls (one running, the next queued,
so it never waits on the driver), each call goes to the least busy actor, and at most `window` items are in
flight, so a large store is never all in the object store at once.

Failures arrive as they would from the local engine: an exception raised by `fn` is re-raised as itself (same
type, message and attributes), and a worker process lost mid-run (killed, out of memory, node gone) raises
`EngineError`. Ray's own retries are off: a call is never run twice behind the caller's back.

ray is imported only here, and only when the engine is used.
"""

from __future__ import annotations

import logging
import os
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from typing import Any

from dtdata.errors import ConfigError, EngineError

log = logging.getLogger(__name__)

MISSING_RAY = "the ray engine needs the ray extra: pip install 'dtdata[ray]'"
DEPTH = 2  # calls held per actor: one running, one queued behind it


def require_ray() -> Any:
    """The ray module, or a ConfigError naming the extra to install."""
    try:
        import ray
    except ImportError:
        raise ConfigError(MISSING_RAY) from None
    return ray


def connect(address: str | None, workers: int) -> tuple[Any, int]:
    """Ray and the number of actors to start. Uses the Ray instance this process is connected to, else connects
    to `address` (or RAY_ADDRESS), else starts a local instance with at least `workers` CPUs; Ray stays up
    until the process ends. An actor needs a CPU of its own, so no more actors start than the cluster has CPUs
    (the rest would never be scheduled and their items would wait for ever)."""
    ray = require_ray()
    if not ray.is_initialized():
        quiet = {"include_dashboard": False, "log_to_driver": False, "logging_level": logging.WARNING}
        if address or os.environ.get("RAY_ADDRESS"):
            ray.init(address=address, **quiet)
        else:
            ray.init(num_cpus=max(workers, os.cpu_count() or 1), **quiet)
    cpus = int(ray.cluster_resources().get("CPU", 0))
    if cpus < 1:
        raise EngineError("the ray cluster has no CPU to run workers on", file=address)
    if workers > cpus:
        log.warning("%d ray workers asked for, the cluster has %d CPUs: using %d", workers, cpus, cpus)
    return ray, min(workers, cpus)


def _runner_class(ray: Any) -> Any:
    @ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0, scheduling_strategy="SPREAD")
    class Runner:
        """One worker process; `call` runs fn(*args, item) in it."""

        def __init__(self) -> None:
            # One core per worker: BLAS/OpenMP threads would only fight over the cores.
            for var in ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS"):
                os.environ[var] = "1"

        def call(self, task: tuple[Callable[..., Any], tuple[Any, ...]], item: Any) -> Any:
            fn, args = task
            return fn(*args, item)

    return Runner


def map_ordered(
    fn: Callable[..., Any],
    items: Iterable[Any],
    *,
    workers: int = 1,
    address: str | None = None,
    args: tuple[Any, ...] = (),
    window: int | None = None,
) -> Iterator[Any]:
    """fn(*args, item) for each item on Ray actors, yielded in input order."""
    ray, workers = connect(address, workers)
    window = window or 4 * workers
    actors = [_runner_class(ray).remote() for _ in range(workers)]
    task = ray.put((fn, args))  # shipped once, not with every item
    try:
        yield from _dispatch(ray, actors, task, items, window)
    finally:
        for actor in actors:
            ray.kill(actor)


def _dispatch(ray: Any, actors: list[Any], task: Any, items: Iterable[Any], window: int) -> Iterator[Any]:
    pending: deque[Any] = deque()  # refs in input order, not yet yielded
    running: dict[Any, int] = {}  # ref -> actor index, for refs not yet seen finished
    load = [0] * len(actors)

    def settle(refs: list[Any]) -> None:
        for ref in refs:
            if ref in running:
                load[running.pop(ref)] -= 1

    for item in items:
        while min(load) >= DEPTH:
            done, _ = ray.wait(list(running), num_returns=1)
            settle(done)
        i = load.index(min(load))
        ref = actors[i].call.remote(task, item)
        pending.append(ref)
        running[ref] = i
        load[i] += 1
        while pending and (len(pending) >= window or _ready(ray, pending[0])):
            settle([pending[0]])
            yield _result(ray, pending.popleft())
    while pending:
        yield _result(ray, pending.popleft())


def _ready(ray: Any, ref: Any) -> bool:
    done, _ = ray.wait([ref], num_returns=1, timeout=0)
    return bool(done)


def _result(ray: Any, ref: Any) -> Any:
    """The call's value; its exception as itself; a lost worker as EngineError."""
    from ray.exceptions import RayError, RayTaskError

    try:
        return ray.get(ref)
    except RayTaskError as exc:
        cause = getattr(exc, "cause", None)
        if isinstance(cause, BaseException):
            raise cause from None
        raise
    except RayError as exc:
        raise EngineError(
            f"a ray worker was lost mid-run ({type(exc).__name__}: killed, out of memory or its node gone); "
            "re-run the command to finish: completed shards are kept"
        ) from exc
