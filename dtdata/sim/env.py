"""robosuite environments from robomimic env_args, and the few simulator operations dtdata builds on.

Owns: the task table, the env_args dtdata writes, translating pre-1.5 controller configs, building an env,
loading a recorded model XML (with a small cache of compiled models), setting a flattened state, reading
robomimic's low-dim observations in either semantics (`OBS_MODES`), and stepping the last recorded action to
get the unstored final state.

robosuite and MuJoCo are imported inside the functions: importing this module costs nothing.
"""

from __future__ import annotations

import contextlib
import copy
import functools
import hashlib
import json
import logging
import re
from collections import OrderedDict
from collections.abc import Iterator
from typing import Any

import numpy as np

from dtdata.errors import ConfigError, SimulationError
from dtdata.schemas import TASKS, task_of  # noqa: F401  (the task table is the store's; re-exported here)
from dtdata.sim import stepper
from dtdata.sim.model_cache import compile_model, guard_xml, robosuite_compiles
from dtdata.sim.models import ModelPatcher

log = logging.getLogger(__name__)


ROBOSUITE_ENV_TYPE = 1  # robomimic's EnvType.ROBOSUITE_TYPE

# Keys each robosuite 1.5.2 arm controller reads (its __init__ arguments, the factory's and the robot's);
# anything else in a part config reaches the controller's **kwargs and does nothing.
_FACTORY_KEYS = {"type", "interpolation", "ramp_ratio", "gripper", "part_name", "naming_prefix", "ndim"}
_GAINS = {"input_max", "input_min", "output_max", "output_min", "policy_freq", "lite_physics"}
_PART_KEYS: dict[str, set[str]] = {
    "OSC_POSE": _GAINS
    | {"kp", "damping_ratio", "impedance_mode", "kp_limits", "damping_ratio_limits", "position_limits",
       "orientation_limits", "input_type", "input_ref_frame", "uncouple_pos_ori"},
    "JOINT_POSITION": _GAINS
    | {"kp", "kd", "damping_ratio", "impedance_mode", "kp_limits", "damping_ratio_limits", "qpos_limits",
       "input_type", "use_torque_compensation"},
    "JOINT_VELOCITY": _GAINS | {"kp", "velocity_limits"},
    "JOINT_TORQUE": _GAINS | {"torque_limits"},
    "IK_POSE": {"robot_name", "eef_rot_offset", "bullet_server_id", "policy_freq", "load_urdf", "ik_pos_limit",
                "ik_ori_limit", "converge_steps", "kp", "kv", "control_delta", "nullspace_joint_weights",
                "ik_integration_dt", "ik_pseudo_inverse_damping", "ik_max_dq", "lite_physics"},
}
_PART_KEYS["OSC_POSITION"] = _PART_KEYS["OSC_POSE"]
_COMPOSITE_TYPES = {"BASIC", "HYBRID_MOBILE_BASE", "WHOLE_BODY_IK", "WHOLE_BODY_MINK_IK"}

#: robomimic's re-releases of its datasets for robosuite 1.5 (robomimic v0.5's download registry)
V15_RELEASES = "robomimic's v1.5 files (demo_v15.hdf5, low_dim_v15.hdf5, ...; huggingface.co/datasets/robomimic/robomimic_datasets)"

# What a model XML recorded by robosuite 1.4 has and 1.5's task code cannot use: mount meshes under
# models/assets/mounts/ (1.5: bases/) and the gripper site gripper0_grip_site (1.5: gripper0_right_grip_site).
_V14_MARKERS = (("/mounts/meshes/", "mount meshes under mounts/"), ('"gripper0_grip_site"', "site gripper0_grip_site"))

_warned: set[str] = set()  # warnings already logged by this process

_MODEL_CACHE_SIZE = 8
_model_cache: OrderedDict[str, Any] = OrderedDict()  # sha256 of processed XML -> compiled mujoco.MjModel


def default_env_args(task: str, *, reward_shaping: bool) -> dict[str, Any]:
    """The env_args dtdata records for `task`, in the shape robomimic's EnvRobosuite.serialize() writes."""
    if task not in TASKS:
        raise ConfigError(f"unknown task {task!r} (known: {', '.join(TASKS)})", field="task")
    import robosuite

    controller = json.loads(_basic_panda_controller())
    env_kwargs: dict[str, Any] = {
        "has_renderer": False,
        "has_offscreen_renderer": False,
        "ignore_done": True,
        "use_object_obs": True,
        "use_camera_obs": False,
        "camera_depths": False,
        "control_freq": 20,
        "controller_configs": controller,
        "robots": ["Panda"],
        "reward_shaping": bool(reward_shaping),
        "reward_scale": 1.0,
        "render_gpu_device_id": 0,
    }
    if task == "transport":
        env_kwargs["robots"] = ["Panda", "Panda"]
        env_kwargs["env_configuration"] = "single-arm-opposed"
    return {
        "env_name": TASKS[task],
        "env_version": robosuite.__version__,
        "type": ROBOSUITE_ENV_TYPE,
        "env_kwargs": env_kwargs,
    }


@functools.lru_cache(maxsize=1)
def _basic_panda_controller() -> str:
    """robosuite's BASIC composite config for a Panda, as JSON: loaded once, since robosuite logs each load."""
    from robosuite.controllers import load_composite_controller_config

    return json.dumps(load_composite_controller_config(controller="BASIC", robot="Panda"))


def translate_controller_config(cfg: dict[str, Any]) -> tuple[dict[str, Any], list[str]]:
    """A controller config robosuite 1.5 accepts, and the keys of `cfg` it will ignore.

    Pre-1.5 env_args hold one flat part config (`{"type": "OSC_POSE", "damping": 1, ...}`), which robosuite 1.5
    refuses; it is wrapped as the right arm of a BASIC composite controller with the default gripper. Keys
    that 1.5 renamed or dropped (damping -> damping_ratio, control_delta -> input_type, ...) are kept but have
    no effect, so they are reported. Composite configs pass through unchanged.
    """
    if not isinstance(cfg, dict) or "type" not in cfg:
        raise SimulationError("controller config has no 'type'", field="env_args.env_kwargs.controller_configs")
    if "body_parts" in cfg or cfg["type"] in _COMPOSITE_TYPES:
        return copy.deepcopy(cfg), []
    kind = cfg["type"]
    if kind not in _PART_KEYS:
        raise SimulationError(
            f"unknown controller type {kind!r}", field="env_args.env_kwargs.controller_configs.type"
        )
    ignored = sorted(k for k in cfg if k not in _PART_KEYS[kind] and k not in _FACTORY_KEYS)
    part = copy.deepcopy(cfg)
    part.setdefault("gripper", {"type": "GRIP"})
    part.setdefault("interpolation", None)  # the factory reads it unconditionally
    part.setdefault("ramp_ratio", 0.2)
    return {"type": "BASIC", "body_parts": {"right": part}}, ignored


def _env_kwargs(env_args: dict[str, Any]) -> dict[str, Any]:
    kwargs = copy.deepcopy(env_args.get("env_kwargs", {}))
    # files from robomimic's convert_robosuite.py repeat env_name here; robomimic's create_env_from_metadata
    # overrides it with the top-level one, and so does dtdata (passing both would be a TypeError)
    kwargs.pop("env_name", None)
    configs = kwargs.get("controller_configs")
    if configs is not None:
        many = isinstance(configs, list)
        translated = []
        for cfg in configs if many else [configs]:
            new, ignored = translate_controller_config(cfg)
            if ignored:
                _warn_once(f"controller config {cfg.get('type')}: robosuite 1.5 ignores {', '.join(ignored)}")
            translated.append(new)
        kwargs["controller_configs"] = translated if many else translated[0]
    return kwargs


def make_env(
    env_args: dict[str, Any],
    *,
    render: bool = False,
    camera: str = "agentview",
    image_size: int = 84,
    **overrides: Any,
) -> Any:
    """A robosuite env built from robomimic env_args; `overrides` replace env_kwargs entries (seed, horizon...).

    With `render`, an offscreen renderer is attached for `render_frame`; camera observations stay off so that
    env.step does not render every step. Without a seed (in `overrides` or env_kwargs) the env is seeded 0: its
    first model (object sizes) is then the same on every build, so it comes from the compiled-model cache
    (dtdata.sim.model_cache) after the first; replay replaces it with each recorded model anyway.
    """
    if env_args.get("type", ROBOSUITE_ENV_TYPE) != ROBOSUITE_ENV_TYPE:
        raise SimulationError(f"not a robosuite env_args (type {env_args.get('type')!r})", field="env_args.type")
    env_name = env_args.get("env_name")
    import robosuite

    if env_name not in robosuite.ALL_ENVIRONMENTS:
        raise SimulationError(f"robosuite has no environment {env_name!r}", field="env_args.env_name")
    warn_version(env_args)
    kwargs = _env_kwargs(env_args)
    kwargs.update(has_renderer=False, ignore_done=True, use_camera_obs=False)
    if render:
        kwargs.update(has_offscreen_renderer=True, camera_names=[camera],
                      camera_heights=image_size, camera_widths=image_size)
    else:
        kwargs["has_offscreen_renderer"] = False
    kwargs.update(overrides)
    kwargs.setdefault("seed", 0)
    try:
        with lean_model_builds(), robosuite_compiles():
            env = robosuite.make(env_name, **kwargs)
    except TypeError as exc:
        raise SimulationError(f"robosuite rejects the env_kwargs ({exc})", field="env_args.env_kwargs") from exc
    # robomimic turns these on for every robosuite v1 env; in 1.5 they are on already, but older
    # env definitions may not be.
    for name in env.observation_names:
        if "joint_pos" in name or "eef_vel" in name:
            env.modify_observable(observable_name=name, attribute="active", modifier=True)
    return env


@contextlib.contextmanager
def lean_model_builds() -> Iterator[None]:
    """Within it, robosuite builds models without the robot-only MjModel it compiles on the side.

    robosuite 1.5 compiles each robot's own XML into an MjModel of its own while loading the model (on the
    env build and on every hard reset), keeps it as `robot_model.mujoco_model` and never reads it: on a cold
    mesh cache about 0.7 s and 44 MB per Panda, a transient on top of the env's own compile. The env's model,
    its XML (`get_xml()`) and the simulation are untouched: that compile ran before the env's own.
    """
    try:
        from robosuite.models.robots.robot_model import RobotModel
    except ImportError:  # another robosuite layout: nothing to skip
        yield
        return
    original = RobotModel.__dict__.get("set_mujoco_model")
    if original is None:
        yield
        return

    def keep_given(self: Any, mujoco_model: Any = None) -> None:
        if mujoco_model is not None:
            self.mujoco_model = mujoco_model

    RobotModel.set_mujoco_model = keep_given
    try:
        yield
    finally:
        RobotModel.set_mujoco_model = original


def reset(env: Any) -> dict[str, Any]:
    """env.reset(), at the memory of one compiled model.

    A hard reset (robosuite's default) compiles a new model. robosuite frees the old simulation first only
    for its "mujoco" renderer; with any other (its default "mjviewer" among them) both models are alive while
    the new one compiles: on Lift about 170 MB over the env's own size. Freeing it first changes nothing else
    (reset builds the model and the simulation anew either way).
    """
    if env.hard_reset and not env.deterministic_reset:
        free_sim(env)
    with lean_model_builds():
        return env.reset()


def free_sim(env: Any) -> None:
    """env._destroy_sim() without the full garbage collection robosuite's MjSim.free() runs each time (~0.3-0.5 s
    once torch is imported: twice per evaluated episode). Nothing holds a simulation dtdata builds in a
    reference cycle, so dropping it frees its model and data at once (tests/sim/test_env.py); one with
    an offscreen render context (which may) goes robosuite's way."""
    sim = env.sim
    if sim is None:
        return
    if getattr(sim, "_render_context_offscreen", None) is not None:
        env._destroy_sim()
        return
    for name in ("_render_context_offscreen", "data", "model"):  # what MjSim.free() drops
        sim.__dict__.pop(name, None)
    env.sim = None


def close(env: Any) -> None:
    """env.close() (viewer, then simulation), the simulation freed by `free_sim`."""
    env._destroy_viewer()
    free_sim(env)


def hard_reset(env: Any) -> None:
    """env.reset() with a model rebuild (robosuite's hard reset: new object sizes, a fresh compile), lean."""
    env.hard_reset = True
    reset(env)


def warn_version(env_args: dict[str, Any]) -> None:
    """One warning per process and recorded version when the file was recorded by another robosuite."""
    import robosuite

    recorded, installed = env_args.get("env_version"), robosuite.__version__
    if recorded is not None and str(recorded) != installed:
        _warn_once(f"env_args record robosuite {recorded}, this is robosuite {installed}: controllers and task "
                   "code may differ (policies can score zero on such a mismatch)")


def _warn_once(message: str) -> None:
    """Log a warning the first time this process meets it: envs are built per worker and per episode batch."""
    if message not in _warned:
        _warned.add(message)
        log.warning("%s", message)


def check_model_version(xml: str) -> None:
    """SimulationError if `xml` was recorded by robosuite 1.4, whose models robosuite 1.5 cannot replay."""
    found = [what for marker, what in _V14_MARKERS if marker in xml]
    if found:
        raise SimulationError(
            f"was recorded by robosuite 1.4 ({', '.join(found)}); robosuite "
            f"{_installed_version()} cannot replay it. Replay needs {V15_RELEASES}; convert and export "
            "keep this file as it is",
            field="model_file",
        )


def _installed_version() -> str:
    import robosuite

    return str(robosuite.__version__)


def render_frame(env: Any, camera: str = "agentview", size: int = 84) -> np.ndarray:
    """An upright (size, size, 3) uint8 frame of the current state; the env must be made with render=True."""
    if not getattr(env, "has_offscreen_renderer", False):
        raise SimulationError("env was made without a renderer (make_env(..., render=True))", field="render")
    return np.ascontiguousarray(env.sim.render(width=size, height=size, camera_name=camera)[::-1])


_CONTENT_TYPE = re.compile(r' content_type="[^"]*"')


def model_xml(env: Any) -> str:
    """The env's model as robosuite records it (`sim.model.get_xml()`), without MuJoCo's content_type attributes:
    MuJoCo writes a mesh's only when the process decoded that mesh file for this very model (its first compile
    of it), so without them a recorded XML does not depend on what the process compiled or loaded before."""
    return _CONTENT_TYPE.sub("", env.sim.model.get_xml())


def edit_model_xml(env: Any, xml: str | bytes) -> str:
    """A recorded model_file with its robosuite asset paths rewritten for the local robosuite install."""
    if isinstance(xml, bytes | np.bytes_):
        xml = bytes(xml).decode()
    check_model_version(xml)
    try:
        return env.edit_model_xml(xml)
    except Exception as exc:  # ElementTree raises its own ParseError, robosuite AttributeError on odd XML
        raise SimulationError(f"model_file is not a robosuite model XML ({exc})", field="model_file") from exc


def restore_model(env: Any, xml: str | bytes, *, cache: bool = True) -> None:
    """Load a recorded model XML into `env` and reset its data: robomimic's reset_to({"model": ...}).

    Equivalent to env.reset_from_xml_string(edit_model_xml(env, xml)) followed by sim.reset(). With `cache`,
    compiled models are kept by the sha256 of the processed XML, so demos sharing a model skip the compile.
    Without it the env's current model is freed first, so a model that fails to compile leaves the env without
    one until the next load.
    """
    from robosuite.utils.binding_utils import MjSim

    processed = edit_model_xml(env, xml)
    for processor in env._xml_processors:  # what robosuite's _initialize_sim applies before compiling
        processed = processor(processed)
    key = hashlib.sha256(processed.encode()).hexdigest()
    model = _model_cache.get(key) if cache else None
    if not cache:
        close(env)  # the env's current model goes before the new one is compiled: one model at the peak
    if model is None:
        try:
            model = compile_model(processed)
        except ValueError as exc:
            raise SimulationError(f"MuJoCo cannot compile model_file ({exc})", field="model_file") from exc
        if cache:
            _model_cache[key] = model
            while len(_model_cache) > _MODEL_CACHE_SIZE:
                _model_cache.popitem(last=False)
    else:
        _model_cache.move_to_end(key)
    # robosuite's reset_from_xml_string, with the compiled model in place of its compile step. The copy keeps
    # a cached model clean of anything the env writes into its model (site colours, ...); an uncached one is
    # the env's alone (no second copy of its meshes and textures at the peak).
    close(env)
    env.deterministic_reset = True
    env.sim = MjSim(copy.copy(model) if cache else model)
    guard_xml(env.sim, processed)  # its own text, whatever MuJoCo compiles or loads before anyone asks
    env.sim.forward()
    env.initialize_time(env.control_freq)
    env.reset()
    env.deterministic_reset = False
    env.sim.reset()


def clear_model_cache() -> None:
    _model_cache.clear()


def state_width(env: Any) -> int:
    """Width of a flattened MuJoCo state of `env`'s model: [time, qpos, qvel]."""
    return 1 + int(env.sim.model.nq) + int(env.sim.model.nv)


def set_state(env: Any, state: np.ndarray) -> None:
    """Set a flattened [time, qpos, qvel] state and forward, so that derived quantities match it."""
    state = np.asarray(state, dtype=np.float64)
    width = state_width(env)
    if state.ndim != 1 or state.shape[0] != width:
        raise SimulationError(
            f"state has shape {state.shape}, the model needs ({width},) = 1 + nq {env.sim.model.nq} "
            f"+ nv {env.sim.model.nv}; wrong model_file or env_args?",
            field="states",
        )
    env.sim.set_state_from_flattened(state)
    env.sim.forward()


def get_state(env: Any) -> np.ndarray:
    """The flattened [time, qpos, qvel] state, as robomimic records it."""
    return np.array(env.sim.get_state().flatten())


#: observation semantics. `fresh`: every entry describes the current state (two forced passes). `robomimic`:
#: what robomimic's dataset_states_to_obs.py records, one forced pass per state after reset_to, so sensors
#: that read values registered after them (PickPlace's object-to-eef pose reads the object pose) carry the
#: previous state's values; the first state's read the state robosuite's reset leaves after a model load.
OBS_MODES = ("fresh", "robomimic")


def check_obs_mode(mode: str) -> str:
    if mode not in OBS_MODES:
        raise ConfigError(f"unknown observation mode {mode!r} (known: {', '.join(OBS_MODES)})", field="obs_mode")
    return mode


def observe(env: Any, mode: str = "fresh") -> dict[str, np.ndarray]:
    """robomimic's low-dim observation of the current (forwarded) state, in `mode`'s semantics (OBS_MODES).

    `object` is robosuite's object-state; every robot key is kept except proprio-state. Some sensors read
    other sensors' values from the observation cache (object-to-eef poses): in `fresh` mode two forced passes
    make every entry describe the current state; in `robomimic` mode one pass leaves them as robomimic's
    extraction reads them, from what the cache held (the previous state read, or `prime_observations`).
    `robot0_joint_acc` is MuJoCo's qacc and so depends on data.ctrl as well: robomimic extracts observations
    from freshly reset data (ctrl zero), and so does generate; after env.step it reflects the last torques.
    """
    check_obs_mode(mode)
    env._update_observables(force=True)
    if mode == "fresh":
        env._update_observables(force=True)
    # What env._get_observations() returns, less the modality concatenations this never reads but object-state
    # (a tenth of a low-dim `dtdata obs` run): the active observables' current values in their order, and the
    # object modality's values concatenated as robosuite does (scalars as 1-element arrays).
    current: list[tuple[str, Any]] = []
    objects: list[np.ndarray] = []
    for name, observable in env._observables.items():  # robosuite's is_enabled(), is_active(), .obs, .modality
        if observable._enabled and observable._active:
            value = observable._current_observed_value
            current.append((name, value))
            if observable._sensor.__modality__ == "object":
                objects.append(np.array([value] if type(value) in {int, float} or not value.shape else value))
    if not objects:
        raise SimulationError("the env has no active object observables (robosuite's object-state)",
                              field="obs")
    out: dict[str, np.ndarray] = {"object": np.concatenate(objects, axis=-1)}
    for robot in env.robots:
        prefix = robot.robot_model.naming_prefix
        for key, value in current:
            if key.startswith(prefix) and key not in out:
                out[key] = np.array(value)
    return out


def prime_observations(env: Any) -> None:
    """Fill the observation cache as robosuite's reset leaves it after a model load (robomimic's reset_to).

    robosuite's deterministic reset puts the objects at the model's qpos0 and reads the observations once
    into an emptied cache; robomimic's first recorded observation reads Can's object pose from there. The
    current state is left as it was (set again and forwarded).
    """
    data = env.sim.data
    saved = get_state(env)
    data.qpos[:] = env.sim.model.qpos0
    data.qvel[:] = 0.0
    env.sim.forward()
    env._obs_cache = {}
    env._update_observables(force=True)
    set_state(env, saved)


def observation_cache(env: Any) -> dict[str, Any]:
    """A copy of the observation cache, for `restore_observation_cache` after env.step overwrote it."""
    return dict(env._obs_cache)


def restore_observation_cache(env: Any, cache: dict[str, Any]) -> None:
    env._obs_cache = dict(cache)


def fidelity_plan(env: Any) -> tuple[str, list[str], list[str], list[str]]:
    """What observe_fidelity updates, looked up once per model load: (prefix, eef sensors the object sensors
    read, object sensors in robosuite's order, the active object sensors that make up `object`)."""
    obs = env._observables
    pf = env.robots[0].robot_model.naming_prefix
    # the object sensors read only these two of the eef sensors from the cache; eef_pos is compared itself
    eef = [n for n in obs if n in (f"{pf}eef_pos", f"{pf}eef_quat")]
    objects = [n for n, o in obs.items() if o.modality == "object"]
    active = [n for n in objects if obs[n].is_enabled() and obs[n].is_active()]
    return pf, eef, objects, active


def observe_fidelity(env: Any, plan: tuple[str, list[str], list[str], list[str]] | None = None
                     ) -> dict[str, dict[str, np.ndarray]]:
    """Only the observations fidelity compares (end-effector and object), in both OBS_MODES at once.

    Object sensors read other sensors' values from the observation cache: the end-effector pose, and in
    PickPlace the object pose and an inactive gripper-frame pose, both registered after the sensors that read
    them. One pass over the eef and object sensors in robosuite's order (inactive ones included) gives
    robomimic's single-pass values; a second pass over the object sensors gives the fresh ones (one pass left
    Can's object-to-eef values off by up to 0.87 from the current state). `plan`: fidelity_plan(env), kept
    while the env's model stays loaded.
    """
    obs = env._observables
    pf, eef, objects, active = plan if plan is not None else fidelity_plan(env)
    out: dict[str, dict[str, np.ndarray]] = {}
    for mode, names in (("robomimic", eef + objects), ("fresh", objects)):
        for name in names:
            obs[name].update(timestep=env.model_timestep, obs_cache=env._obs_cache, force=True)
        out[mode] = {"robot0_eef_pos": np.array(obs[f"{pf}eef_pos"].obs)}
        if active:
            out[mode]["object"] = np.concatenate([np.atleast_1d(np.array(obs[n].obs)) for n in active])
    return out


def versions() -> dict[str, str]:
    """The robosuite and MuJoCo versions installed (a relabel records them)."""
    import mujoco
    import robosuite

    return {"robosuite": robosuite.__version__, "mujoco": mujoco.__version__}


def check_success(env: Any) -> bool:
    """The task's success check on the current (forwarded) state (robosuite's `_check_success`)."""
    return bool(env._check_success())


def read_signals(env: Any, *, dense: bool = True) -> tuple[bool, float | None]:
    """Success and robosuite's shaped reward of the current, forwarded state: the signals every reward is
    built from, read the same way by relabelling and by evaluation (never step()'s substep-stale reward)."""
    success = check_success(env)
    if not dense:
        return success, None
    shaping = env.reward_shaping
    env.reward_shaping = True
    try:
        return success, float(env.reward(None))
    finally:
        env.reward_shaping = shaping


def read_reward(env: Any, *, shaped: bool) -> float:
    """robosuite's reward of the current, forwarded state with reward shaping on or off (robomimic's
    get_reward() in an env made with reward_shaping=`shaped`)."""
    shaping = env.reward_shaping
    env.reward_shaping = shaped
    try:
        return float(env.reward(None))
    finally:
        env.reward_shaping = shaping


def step_to_next_state(
    env: Any,
    state: np.ndarray,
    action: np.ndarray,
    *,
    initial_state: np.ndarray | None = None,
    previous_actions: np.ndarray | None = None,
) -> np.ndarray:
    """The state after `action` from `state`: how relabelling gets the unstored final state s_N.

    robosuite keeps controller state that a flattened state does not hold; see `restore_controllers`.
    Given the episode's first state and the actions before `state`, the stepped state matches the recorded
    rollout to ~1e-8 (MuJoCo's solver warm start is the rest); without them it can be off by ~1e-2 in
    velocities, mostly of the gripper fingers.
    """
    set_state(env, state)
    restore_controllers(env, initial_state=initial_state, previous_actions=previous_actions)
    stepper.step(env, np.asarray(action, dtype=np.float64))
    return get_state(env)


def restore_controllers(
    env: Any, *, initial_state: np.ndarray | None = None, previous_actions: np.ndarray | None = None
) -> None:
    """Rebuild the controller state a rollout would have at the current (set) state.

    Three things: the part controllers hold the pose of their last update (`new_update` False after a load or
    set_state), so they are marked stale; OSC's nullspace term pulls the arm towards the joint positions it
    was created at, which for a recorded episode are those of its first state (`initial_state`); and grippers
    integrate their command (a Panda finger command moves 0.2 per step towards the action's sign), which
    `previous_actions` (actions[0..t-1] of the episode) rebuild from the reset value.
    """
    refresh_controllers(env)
    if initial_state is not None:
        qpos = np.asarray(initial_state, dtype=np.float64)[1 : 1 + int(env.sim.model.nq)]
        for robot in env.robots:
            for controller in robot.composite_controller.part_controllers.values():
                if hasattr(controller, "initial_joint") and hasattr(controller, "qpos_index"):
                    controller.initial_joint = np.array(qpos[controller.qpos_index])
    if previous_actions is not None:
        replay_gripper_commands(env, previous_actions)


def refresh_controllers(env: Any) -> None:
    """Make every part controller re-read the robot's pose at its next update (after set_state or a load)."""
    for robot in env.robots:
        for controller in robot.composite_controller.part_controllers.values():
            controller.new_update = True


def replay_gripper_commands(env: Any, previous_actions: np.ndarray) -> None:
    """Set each gripper's integrated command to what `previous_actions` (from an episode start) leave it at."""
    actions = np.asarray(previous_actions, dtype=np.float64).reshape(-1, int(env.action_dim))
    offset = 0
    for robot in env.robots:
        controller = robot.composite_controller
        for part, gripper in controller.grippers.items():
            start, end = controller._action_split_indexes[part]
            gripper.current_action = np.zeros(gripper.dof)  # what robot.reset() sets at an episode start
            for row in actions[:, offset + start : offset + end]:
                gripper.format_action(row)
        offset += int(robot.action_dim)


def load_recorded_model(env: Any, xml: str, patcher: Any) -> tuple[Any, bool]:
    """Put a recorded model into `env`: patched in place when only numbers differ from the model `patcher` was
    made for (no compile, so no asset paths are needed and the renderer stays), else loaded in full. Returns the
    patcher for the next call and whether the model was loaded in full."""
    import mujoco


    if patcher is not None and patcher.patch(xml):
        mujoco.mj_resetData(patcher.model, env.sim.data._data)
        return patcher, False
    restore_model(env, xml)
    return ModelPatcher(xml, env.sim.model._model), True
