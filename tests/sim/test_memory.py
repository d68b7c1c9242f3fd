"""dtdata.sim.memory: glibc hands freed large blocks back; an env built without its robot-only model steps the same."""

from __future__ import annotations

import contextlib
import subprocess
import sys

import numpy as np
import pytest

from dtdata.sim import env as E
from dtdata.sim import memory

# Frees one 16 MB block (glibc then raises its mmap threshold to 16 MB, unless held), then allocates 4 MB blocks
# each followed by a 4 KB one (past the thread cache) that stays (so the heap cannot shrink from the top), frees the large ones and
# prints how much of them is still resident.
_FRAGMENT = """
import ctypes, sys
from dtdata.sim import memory
if sys.argv[1] == "bound":
    assert memory.bound_allocator()
libc = ctypes.CDLL("libc.so.6")
libc.malloc.restype = ctypes.c_void_p
libc.malloc.argtypes = [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]
def rss():
    return int(next(l for l in open("/proc/self/status") if l.startswith("VmRSS")).split()[1]) * 1024
libc.free(libc.malloc(16 << 20))
before = rss()
big, small = [], []
for _ in range(64):
    p = libc.malloc(4 << 20)
    ctypes.memset(p, 1, 4 << 20)
    big.append(p)
    small.append(libc.malloc(4096))
for p in big:
    libc.free(p)
print((rss() - before) / (64 * (4 << 20)))
"""


def _kept(mode: str) -> float:
    out = subprocess.run([sys.executable, "-c", _FRAGMENT, mode], capture_output=True, text=True, check=True)
    return float(out.stdout)


@pytest.mark.skipif(memory._libc() is None, reason="glibc only")
def test_bound_allocator_hands_freed_large_blocks_back():
    assert _kept("default") > 0.9  # glibc alone keeps them: the threshold rose after the first large free
    assert _kept("bound") < 0.1


def test_an_env_built_lean_steps_and_records_as_robosuite_builds_it(monkeypatch):
    """Without the robot-only MjModel (sim.env.lean_model_builds), build, hard reset and steps are robosuite's."""
    args = E.default_env_args("lift", reward_shaping=True)
    lean = E.make_env(args, seed=1)
    with monkeypatch.context() as m:
        m.setattr(E, "lean_model_builds", contextlib.nullcontext)
        full = E.make_env(args, seed=1)
    assert lean.robots[0].robot_model.mujoco_model is None
    assert full.robots[0].robot_model.mujoco_model is not None  # robosuite's own build compiles it
    assert E.model_xml(lean) == E.model_xml(full)
    with E.lean_model_builds():
        lean.reset()  # a hard reset rebuilds the model: lean again
    full.reset()
    assert lean.robots[0].robot_model.mujoco_model is None
    assert E.model_xml(lean) == E.model_xml(full)
    np.testing.assert_array_equal(E.get_state(lean), E.get_state(full))
    _assert_same_steps(lean, full, 10)
    np.testing.assert_array_equal(E.get_state(lean), E.get_state(full))


def _assert_same_steps(a_env, b_env, n: int) -> None:
    """`n` random actions stepped in both envs give the same rewards and observations."""
    rng = np.random.default_rng(0)
    for _ in range(n):
        action = rng.uniform(-1, 1, 7)
        a, ra, _, _ = a_env.step(action)
        b, rb, _, _ = b_env.step(action)
        assert ra == rb
        for key in a:
            np.testing.assert_array_equal(a[key], b[key])


def test_a_reset_frees_the_old_model_before_compiling_the_next_and_plays_as_robosuite_resets():
    """sim.env.reset: a hard reset compiles with the old simulation already freed (robosuite keeps it alive
    through the compile with its default renderer); the model, state and steps are env.reset()'s."""
    args = E.default_env_args("lift", reward_shaping=True)
    ours, theirs = E.make_env(args, seed=3), E.make_env(args, seed=3)
    assert ours.hard_reset and ours.renderer != "mujoco"  # the case robosuite does not free first
    seen: list[bool] = []
    load = ours._load_model

    def spy() -> None:
        seen.append(ours.sim is None)
        load()

    ours._load_model = spy
    E.reset(ours)
    with E.lean_model_builds():
        theirs.reset()
    assert seen == [True]
    assert ours.sim.model.get_xml() == theirs.sim.model.get_xml()
    np.testing.assert_array_equal(E.get_state(ours), E.get_state(theirs))
    _assert_same_steps(ours, theirs, 5)
    ours.hard_reset = False  # a soft reset keeps the simulation: nothing is freed
    sim = ours.sim
    E.reset(ours)
    assert ours.sim is sim and seen == [True]
