"""Process memory around simulator envs: what building and resetting robosuite envs leaves behind.

Compiling a robosuite model (meshes, convex hulls, textures) allocates a few hundred MB for a moment, in
blocks that glibc's malloc keeps after they are freed: once its mmap threshold has risen (it does so by itself
after the first large free), every later model compile (robosuite compiles the model again on each hard
reset) lands on the heap and stays there, and every thread that allocated keeps an arena of its own.
`bound_allocator` fixes the threshold at glibc's default (large blocks are mapped and handed back when freed)
and caps the arenas; `release` hands back what is free now. Both do nothing where glibc is not the allocator.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import logging
import sys
from functools import cache

log = logging.getLogger(__name__)

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD, _M_ARENA_MAX = -1, -3, -8
MMAP_THRESHOLD = 128 * 1024  # glibc's initial value, kept from rising
ARENA_MAX = 2


@cache
def _libc() -> ctypes.CDLL | None:
    if not sys.platform.startswith("linux"):
        return None
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")
        return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None
    except OSError:
        return None


@cache
def bound_allocator() -> bool:
    """Keep glibc's mmap threshold at 128 KiB and at most ARENA_MAX arenas, for the rest of the process."""
    libc = _libc()
    if libc is None:
        return False
    ok = bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD)) and bool(libc.mallopt(_M_ARENA_MAX, ARENA_MAX))
    log.debug("malloc: mmap threshold %d, arenas <= %d (%s)", MMAP_THRESHOLD, ARENA_MAX, ok)
    return ok


def release() -> None:
    """Collect garbage, then hand the free memory of Arrow's pool and of malloc's heap back to the system."""
    gc.collect()
    if "pyarrow" in sys.modules:
        sys.modules["pyarrow"].default_memory_pool().release_unused()
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


def drop_robot_models(env) -> None:
    """Free the robot-only MjModel each robosuite robot compiles and keeps (~44 MB for a Panda with its meshes).

    robosuite 1.5 compiles it while building the env (and on every hard reset) and never reads it again; the
    env's own model is untouched.
    """
    for robot in getattr(env, "robots", ()):
        model = getattr(robot, "robot_model", None)
        if getattr(model, "mujoco_model", None) is not None:
            model.mujoco_model = None
