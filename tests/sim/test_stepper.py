"""sim.stepper.step leaves every float that robosuite's env.step leaves: states, controls, the solver's warm
start, the controllers' attributes, the observables and the robot's history, step after step."""

from __future__ import annotations

import numpy as np
import pytest

from dtdata.sim import env as E
from dtdata.sim import stepper

DATA = ("qpos", "qvel", "act", "ctrl", "qacc", "qacc_warmstart", "qfrc_bias", "site_xpos", "site_xmat")


def _controller_values(env) -> list[tuple[str, str, object]]:
    out = []
    for part, c in env.robots[0].composite_controller.part_controllers.items():
        for key, value in sorted(vars(c).items()):
            if isinstance(value, np.ndarray):
                out.append((part, key, value.copy()))
            elif isinstance(value, bool | int | float):
                out.append((part, key, value))
    return out


def _assert_same(a, b, where: str) -> None:
    for name in DATA:
        x, y = getattr(a.sim.data, name), getattr(b.sim.data, name)
        assert np.array_equal(x, y), f"{where}: data.{name} differs by {np.abs(x - y).max()}"
    got, want = _controller_values(b), _controller_values(a)
    assert [k[:2] for k in got] == [k[:2] for k in want]
    for (part, key, x), (_, _, y) in zip(want, got, strict=True):
        assert np.array_equal(x, y), f"{where}: {part} controller's {key} differs"
    for name, observable in a._observables.items():
        assert np.array_equal(np.asarray(observable.obs), np.asarray(b._observables[name].obs)), f"{where}: {name}"
    ra, rb = a.robots[0], b.robots[0]
    for buffer in ("recent_qpos", "recent_actions", "recent_torques"):
        assert np.array_equal(getattr(ra, buffer).current, getattr(rb, buffer).current), f"{where}: {buffer}"
    assert (a.timestep, a.cur_time, a.done) == (b.timestep, b.cur_time, b.done), where


def _pair(task: str, **overrides):
    args = E.default_env_args(task, reward_shaping=True)
    a, b = E.make_env(args, **overrides), E.make_env(args, **overrides)
    E.reset(a)
    E.reset(b)
    E.set_state(b, E.get_state(a))
    return a, b


@pytest.mark.parametrize("task", ["lift", "can"])
def test_step_is_env_step_bit_for_bit(task):
    a, b = _pair(task)
    assert stepper._plan(b) is not None, "the envs dtdata makes must take the fast path"
    _assert_same(a, b, "after reset")
    rng = np.random.default_rng(7)
    states = []
    for t in range(30):
        action = rng.uniform(-1.3, 1.3, size=a.action_dim)  # past the limits too: the controls are clipped
        states.append(E.get_state(a))
        a.step(action)
        stepper.step(b, action)
        _assert_same(a, b, f"step {t}")
    # relabel's final step: an earlier state set, its controllers marked stale, one step
    for env in (a, b):
        E.set_state(env, states[11])
        E.restore_controllers(env, initial_state=states[0], previous_actions=np.zeros((11, a.action_dim)))
    action = rng.uniform(-1, 1, size=a.action_dim)
    a.step(action)
    stepper.step(b, action)
    _assert_same(a, b, "after a restore")
    # a new simulation (a recorded model loaded): the plan is resolved again for it
    xml = E.model_xml(a)
    for env in (a, b):
        E.restore_model(env, xml, cache=False)
        E.set_state(env, states[5])
    old_plan = b.__dict__["_dtdata_step_plan"]
    for t in range(5):
        action = rng.uniform(-1, 1, size=a.action_dim)
        a.step(action)
        stepper.step(b, action)
        _assert_same(a, b, f"new model, step {t}")
    assert b.__dict__["_dtdata_step_plan"] is not old_plan


def test_what_it_was_not_checked_on_goes_through_env_step():
    a, b = _pair("lift", lite_physics=False)  # every substep forwarded: not the path stepper reproduces
    assert stepper._plan(b) is None
    action = np.full(a.action_dim, 0.3)
    for t in range(3):
        a.step(action)
        stepper.step(b, action)
        _assert_same(a, b, f"step {t}")
