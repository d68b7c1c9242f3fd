"""dtdata.sim.env against a real robosuite Lift env."""

from __future__ import annotations

import json
import logging
import subprocess
import sys

import numpy as np
import pytest

from dtdata.errors import SimulationError
from dtdata.sim import env as E

LIFT_OBS = {
    "object": ((10,), np.float64),
    "robot0_joint_pos": ((7,), np.float64),
    "robot0_joint_pos_cos": ((7,), np.float64),
    "robot0_joint_pos_sin": ((7,), np.float64),
    "robot0_joint_vel": ((7,), np.float64),
    "robot0_joint_acc": ((7,), np.float64),
    "robot0_eef_pos": ((3,), np.float64),
    "robot0_eef_quat": ((4,), np.float64),
    "robot0_eef_quat_site": ((4,), np.float32),
    "robot0_gripper_qpos": ((2,), np.float64),
    "robot0_gripper_qvel": ((2,), np.float64),
}

# A pre-1.5 robomimic controller config, as older Lift env_args hold it.
OLD_OSC = {
    "type": "OSC_POSE", "input_max": 1, "input_min": -1,
    "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5], "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
    "kp": 150, "damping": 1, "impedance_mode": "fixed", "kp_limits": [0, 300], "damping_limits": [0, 10],
    "position_limits": None, "orientation_limits": None, "uncouple_pos_ori": True, "control_delta": True,
    "interpolation": None, "ramp_ratio": 0.2,
}


@pytest.fixture(scope="module")
def lift_args() -> dict:
    return E.default_env_args("lift", reward_shaping=False)


@pytest.fixture(scope="module")
def lift_env(lift_args):
    env = E.make_env(lift_args, seed=3)
    env.reset()
    return env


def test_tasks_and_task_of():
    assert E.TASKS["lift"] == "Lift" and E.TASKS["can"] == "PickPlaceCan"
    assert E.TASKS["square"] == "NutAssemblySquare" and E.TASKS["tool_hang"] == "ToolHang"
    for task, env_name in E.TASKS.items():
        assert E.task_of(env_name) == task
    assert E.task_of("Door") == "door"


def test_import_does_not_load_the_simulator():
    code = (
        "import sys, dtdata.sim.env, dtdata.sim.scripted, dtdata.pipelines.generate; "
        "bad = [m for m in ('robosuite', 'mujoco') if m in sys.modules]; print(bad); sys.exit(bool(bad))"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert done.returncode == 0, done.stdout + done.stderr


def test_translate_flat_pre_15_config():
    cfg, ignored = E.translate_controller_config(OLD_OSC)
    assert ignored == ["control_delta", "damping", "damping_limits"]
    assert cfg["type"] == "BASIC" and list(cfg["body_parts"]) == ["right"]
    right = cfg["body_parts"]["right"]
    assert right["type"] == "OSC_POSE" and right["kp"] == 150 and right["gripper"] == {"type": "GRIP"}
    assert "gripper" not in OLD_OSC  # the input is not modified


def test_translate_passes_composite_configs_through(lift_args):
    composite = lift_args["env_kwargs"]["controller_configs"]
    cfg, ignored = E.translate_controller_config(composite)
    assert ignored == [] and cfg == composite and cfg is not composite
    new_style = {"type": "OSC_POSE", "damping_ratio": 1, "input_type": "delta", "kp": 150}
    assert E.translate_controller_config(new_style)[1] == []


@pytest.mark.parametrize("bad, message", [({"kp": 1}, "no 'type'"), ({"type": "MAGIC"}, "unknown controller")])
def test_translate_rejects_bad_configs(bad, message):
    with pytest.raises(SimulationError, match=message):
        E.translate_controller_config(bad)


def test_default_env_args_is_robomimic_shaped(lift_args):
    import robosuite

    assert json.loads(json.dumps(lift_args)) == lift_args
    assert lift_args["env_name"] == "Lift" and lift_args["type"] == 1
    assert lift_args["env_version"] == robosuite.__version__
    kw = lift_args["env_kwargs"]
    assert kw["robots"] == ["Panda"] and kw["control_freq"] == 20 and kw["reward_scale"] == 1.0
    assert kw["reward_shaping"] is False and kw["ignore_done"] is True and kw["use_camera_obs"] is False
    assert kw["controller_configs"]["type"] == "BASIC"
    assert kw["controller_configs"]["body_parts"]["right"]["type"] == "OSC_POSE"
    assert E.default_env_args("lift", reward_shaping=True)["env_kwargs"]["reward_shaping"] is True


def test_unknown_env_name():
    with pytest.raises(SimulationError) as err:
        E.make_env({"env_name": "NoSuchTask", "type": 1, "env_kwargs": {}})
    assert err.value.message == "robosuite has no environment 'NoSuchTask'"
    assert err.value.field == "env_args.env_name"


def test_make_env_with_old_controller_warns(lift_args, caplog):
    args = json.loads(json.dumps(lift_args))
    args["env_kwargs"]["controller_configs"] = OLD_OSC
    E._warned.clear()  # logged once per process: an earlier test may have met it
    with caplog.at_level(logging.WARNING, logger="dtdata.sim.env"):
        env = E.make_env(args)
    assert any("control_delta, damping, damping_limits" in r.getMessage() for r in caplog.records)
    env.reset()
    _, _, _, _ = env.step(np.zeros(7))


def test_set_state_round_trip(lift_env):
    for _ in range(3):
        lift_env.step(np.array([0.3, -0.2, 0.1, 0, 0, 0, 1.0]))
    state = E.get_state(lift_env)
    assert state.shape == (E.state_width(lift_env),) == (32,)
    lift_env.step(np.array([-0.5, 0.5, 0.5, 0, 0, 0, -1.0]))
    E.set_state(lift_env, state)
    np.testing.assert_array_equal(E.get_state(lift_env), state)
    with pytest.raises(SimulationError, match=r"needs \(32,\)") as err:
        E.set_state(lift_env, np.zeros(71))
    assert err.value.field == "states"


def test_observe_keys_shapes_dtypes(lift_env):
    obs = E.observe(lift_env)
    assert {k: (v.shape, v.dtype) for k, v in obs.items()} == {k: (s, np.dtype(d)) for k, (s, d) in LIFT_OBS.items()}
    # observations describe the state just set, not the one the env was in before
    np.testing.assert_allclose(obs["object"][:3], lift_env.sim.data.body_xpos[lift_env.cube_body_id])


def _rollout_on_restored_model(env, n: int):
    """A short rollout on the model compiled from its recorded XML, as generate records episodes."""
    env.reset()
    xml = env.sim.model.get_xml()
    start = E.get_state(env)
    E.restore_model(env, xml)
    E.set_state(env, start)
    E.restore_controllers(env, initial_state=start)
    rng = np.random.default_rng(0)
    states, actions = [start], []
    for t in range(n):
        action = np.concatenate([rng.uniform(-0.5, 0.5, 3), np.zeros(3), [1.0 if t > n // 2 else -1.0]])
        env.step(action)
        actions.append(action)
        states.append(E.get_state(env))
    return xml, np.array(states), np.array(actions)


def test_restore_and_step_to_next_state(lift_args, lift_env):
    xml, states, actions = _rollout_on_restored_model(lift_env, 16)
    other = E.make_env(lift_args, seed=9)
    E.clear_model_cache()
    E.restore_model(other, xml)
    seen = []
    for t in (0, 7, 11, 15):
        stepped = E.step_to_next_state(other, states[t], actions[t], initial_state=states[0],
                                       previous_actions=actions[:t])
        seen.append(np.abs(stepped - states[t + 1]).max())
    assert max(seen) < 1e-4
    # the cached compile gives the same observations as a fresh one (joint_acc included: both start from
    # freshly reset data, ctrl zero)
    E.restore_model(other, xml, cache=False)
    E.set_state(other, states[5])
    fresh = E.observe(other)
    E.restore_model(other, xml, cache=True)
    E.set_state(other, states[5])
    cached = E.observe(other)
    for key in fresh:
        np.testing.assert_array_equal(cached[key], fresh[key])


def test_edit_model_xml_rewrites_asset_paths(lift_env):
    import robosuite

    xml = lift_env.sim.model.get_xml()
    moved = xml.replace(robosuite.__path__[0], "/elsewhere/site-packages/robosuite")
    assert "/elsewhere/" in moved
    edited = E.edit_model_xml(lift_env, moved)
    assert "/elsewhere/" not in edited and robosuite.__path__[0] in edited
    with pytest.raises(SimulationError) as err:
        E.edit_model_xml(lift_env, "not xml")
    assert err.value.field == "model_file"


def test_render_frame_needs_a_renderer(lift_env):
    with pytest.raises(SimulationError, match="without a renderer"):
        E.render_frame(lift_env)


def test_a_simulation_dtdata_drops_is_freed_without_a_garbage_collection():
    """sim.env.free_sim skips robosuite's gc.collect(): that is only right while nothing holds a model or its
    data in a reference cycle (hard reset, an uncached and a cached recorded-model load)."""
    import gc
    import weakref

    env = E.make_env(E.default_env_args("lift", reward_shaping=True), seed=0)
    seen = []
    gc.disable()
    try:
        for load in (lambda: E.reset(env), lambda: E.restore_model(env, env.sim.model.get_xml(), cache=False),
                     lambda: E.restore_model(env, env.sim.model.get_xml())):
            sim = env.sim
            refs = [weakref.ref(sim), weakref.ref(sim.model), weakref.ref(sim.data)]
            del sim
            load()
            seen.append([r() is None for r in refs])
    finally:
        gc.enable()
    assert seen == [[True] * 3] * 3
