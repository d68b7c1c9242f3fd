"""Process memory around simulator envs: what building and resetting robosuite envs leaves behind.

Compiling a robosuite model (meshes, convex hulls, textures) allocates a few hundred MB for a moment, in
blocks that glibc's malloc keeps after they are freed: once its mmap threshold has risen (it does so by itself
after the first large free), every later model compile (robosuite compiles the model again on each hard
reset) lands on the heap and stays there, and every thread that allocated keeps an arena of its own.
`hold_mmap_threshold` fixes the threshold at glibc's default (large blocks are mapped and handed back when
freed), `cap_arenas` caps the arenas; `release` hands back what is free now. Where glibc is not the allocator,
they do nothing.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import gc
import sys
from functools import cache

_M_MMAP_THRESHOLD, _M_ARENA_MAX = -3, -8  # mallopt parameters (malloc.h)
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
def cap_arenas() -> bool:
    """At most ARENA_MAX malloc arenas for the threads started from now on (call it before they start)."""
    libc = _libc()
    return libc is not None and bool(libc.mallopt(_M_ARENA_MAX, ARENA_MAX))


@cache
def hold_mmap_threshold() -> bool:
    """Keep glibc's mmap threshold at 128 KiB from now on: every larger block is mapped, and handed back when
    freed. (Each such allocation then costs a system call: for env builds and resets, not for training.)"""
    libc = _libc()
    return libc is not None and bool(libc.mallopt(_M_MMAP_THRESHOLD, MMAP_THRESHOLD))


def bound_allocator() -> bool:
    """Both: at most ARENA_MAX arenas and the mmap threshold held, for the rest of the process."""
    return cap_arenas() & hold_mmap_threshold()


def release() -> None:
    """Collect garbage, then hand the free memory of Arrow's pool and of malloc's heap back to the system."""
    gc.collect()
    if "pyarrow" in sys.modules:
        sys.modules["pyarrow"].default_memory_pool().release_unused()
    libc = _libc()
    if libc is not None:
        libc.malloc_trim(0)


def clear_mesh_cache() -> None:
    """Empty MuJoCo's in-process asset cache (decoded meshes and textures, ~90 MB for a Panda scene; MuJoCo
    3.2+), which speeds later compiles of the same assets: only once no more compiles are coming."""
    import mujoco

    if hasattr(mujoco, "mj_clearCache"):
        mujoco.mj_clearCache(mujoco.mj_getCache())
