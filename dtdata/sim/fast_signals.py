"""Success and shaped reward from cached MuJoCo ids, for the tasks that have a fast path.

robosuite's `reward()` and `_check_success()` stay the definition: a fast path repeats their arithmetic, in the
same order and in float64, on the ids robosuite looks up by name on every call (its contact checks rebuild name
lists each time), and tests hold it equal to robosuite's own, bit for bit, on every state of generated and
robomimic-processed files. A task without an entry in FAST_SIGNALS is read through robosuite (sim.env).

A fast path also states what it reads of the simulation: positions and contacts, so a replayed state needs
MuJoCo's kinematics and collision detection only (`light_forward`), not the full forward pass.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any

import numpy as np


def _geom_ids(model: Any, names: Any) -> frozenset[int]:
    """The ids of the named geoms (a name the model lacks matches no contact, as in robosuite)."""
    import mujoco

    ids = (mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, n) for n in names)
    return frozenset(i for i in ids if i >= 0)


def _grippers(env: Any) -> list[Any]:
    gripper = env.robots[0].gripper
    return list(gripper.values()) if isinstance(gripper, dict) else [gripper]


def _gripper_ids(env: Any, model: Any) -> list[tuple[int, list[frozenset[int]]]]:
    """Per gripper, its grip site's id and the geom ids of its two finger pads (robosuite's grasp check)."""
    import mujoco

    out = []
    for g in _grippers(env):
        site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, g.important_sites["grip_site"])
        out.append((site, [_geom_ids(model, g.important_geoms[k]) for k in ("left_fingerpad", "right_fingerpad")]))
    return out


def _contacts(data: Any) -> list[tuple[int, int]]:
    n = int(data.ncon)
    return list(zip(data.contact.geom1[:n].tolist(), data.contact.geom2[:n].tolist(), strict=True)) if n else []


def _norm(d: np.ndarray) -> float:
    """np.linalg.norm of a float64 vector, bit for bit (numpy computes sqrt(d.dot(d))), without its checks."""
    return math.sqrt(d.dot(d))


def _in_contact(contacts: list[tuple[int, int]], group: frozenset[int], other: frozenset[int]) -> bool:
    """robosuite's check_contact(sim, group, other): some contact joins a geom of each."""
    return any((a in group and b in other) or (b in group and a in other) for a, b in contacts)


class LiftSignals:
    """Lift's `_check_success()` and `reward()` with reward shaping on (robosuite 1.5, manipulation/lift.py)."""

    def __init__(self, env: Any):
        import mujoco

        model = env.sim.model._model
        self.env = env
        self.data = env.sim.data._data
        self.cube = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, env.cube.root_body)
        self.table_height = env.model.mujoco_arena.table_offset[2]
        cube_geoms = _geom_ids(model, env.cube.contact_geoms)
        self.grippers = _gripper_ids(env, model)
        self.cube_geoms = cube_geoms
        self.observe = self._observe if self._observes_as_robosuite(env) else None

    def _observes_as_robosuite(self, env: Any) -> bool:
        """Whether `_observe` stands for sim.env.observe_fidelity on this env: one arm, robosuite's Lift object
        sensors, unchanged (no corrupter, filter or delay; both modes then read the current state)."""
        from robosuite.utils.observables import NO_CORRUPTION, NO_DELAY, NO_FILTER, Observable

        obs = env._observables
        pf = env.robots[0].robot_model.naming_prefix
        arm = next(iter(env.robots[0].eef_site_id))
        if len(self.grippers) != 1 or env.robots[0].eef_site_id[arm] != self.grippers[0][0]:
            return False
        objects = [n for n, o in obs.items() if o.modality == "object"]
        active = [n for n in objects if obs[n].is_enabled() and obs[n].is_active()]
        names = [f"{pf}eef_pos", *objects]
        plain = all(type(obs[n]) is Observable and obs[n]._corrupter is NO_CORRUPTION and obs[n]._filter is NO_FILTER
                    and obs[n]._delayer is NO_DELAY for n in names)
        return (plain and active == objects and len(objects) == 3 and objects[:2] == ["cube_pos", "cube_quat"]
                and objects[2].endswith("gripper_to_cube_pos"))

    def _observe(self) -> dict[str, dict[str, np.ndarray]]:
        """observe_fidelity's values, from the cached ids: the eef site, the cube's pose and their difference."""
        data = self.data
        eef = np.array(data.site_xpos[self.grippers[0][0]])
        cube = np.array(data.xpos[self.cube])
        quat = np.array(data.xquat[self.cube])[[1, 2, 3, 0]]  # robosuite's convert_quat(q, to="xyzw")
        values = {"robot0_eef_pos": eef, "object": np.concatenate([cube, quat, cube - eef])}
        return {"robomimic": values, "fresh": values}

    def success(self) -> bool:
        return bool(self.data.xpos[self.cube][2] > self.table_height + 0.04)

    def __call__(self, dense: bool) -> tuple[bool, float | None]:
        success = self.success()
        if not dense:
            return success, None
        reward = 0.0
        if success:
            reward = 2.25
        else:
            data = self.data
            dist = min(np.linalg.norm(data.xpos[self.cube] - data.site_xpos[site]) for site, _ in self.grippers)
            reward += 1 - np.tanh(10.0 * dist)
            contacts = _contacts(data)
            if any(all(_in_contact(contacts, pad, self.cube_geoms) for pad in pads) for _, pads in self.grippers):
                reward += 0.25
        scale = self.env.reward_scale
        if scale is not None:
            reward *= scale / 2.25
        return success, float(reward)


class PickPlaceSignals:
    """PickPlace's `_check_success()` and `reward()` with reward shaping on (robosuite 1.5,
    manipulation/pick_place.py), over every object of `env.objects` as robosuite counts them (PickPlaceCan keeps
    all four in its model: the three it does not use sit outside the bins). Its fidelity observations
    (`observe`) are robosuite's sensors computed in their order on the observation cache, as
    sim.env.observe_fidelity runs them, where that stands (one arm, one object in use, robosuite's sensors
    unchanged); otherwise robosuite's own, which read only poses too: replay needs `light_forward` either way
    (`kinematic_observables`)."""

    kinematic_observables = True

    def __init__(self, env: Any):
        import mujoco

        model = env.sim.model._model
        self.env = env
        self.data = env.sim.data._data
        self.bodies = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, o.root_body) for o in env.objects]
        self.object_geoms = [_geom_ids(model, o.contact_geoms) for o in env.objects]
        self.target_ids = [env.object_to_id[o.name.lower()] for o in env.objects]
        robot = env.robots[0]
        self.eef_sites = [robot.eef_site_id[arm] for arm in robot.arms]
        self.grippers = _gripper_ids(env, model)
        # robosuite's constants of the arena (bin2_pos, bin_size, target_bin_placements), read per call by
        # robosuite and fixed for the env's life: each object's bin bounds, as _not_in_bin computes them
        self._bounds = [self._bin_bounds(i) for i in range(len(self.bodies))]
        self._placements = np.array(env.target_bin_placements)
        self._z_target = env.bin2_pos[2] + 0.25
        self._quarter_bin = (env.bin_size[0] / 4.0, env.bin_size[1] / 4.0)
        self.observe = self._observe if self._observes_as_robosuite(env) else None
        self._active: dict[tuple[int, ...], tuple[np.ndarray, frozenset[int], np.ndarray]] = {}
        self._object_pose: tuple[tuple[bytes, bytes], np.ndarray] | None = None  # see _pose_matrix

    def _active_set(self, active: tuple[int, ...]) -> tuple[np.ndarray, frozenset[int], np.ndarray]:
        """The active objects' body ids (an index array), their contact geoms and their target bins' placements
        (robosuite's target_bin_placements[target_bin_ids]), kept per set."""
        if (found := self._active.get(active)) is None:
            target_bin_ids = np.array([self.target_ids[i] for i in active], dtype=np.intp)
            found = self._active[active] = (
                np.array([self.bodies[i] for i in active], dtype=np.intp),
                frozenset().union(*(self.object_geoms[i] for i in active)), self._placements[target_bin_ids])
        return found

    def _observes_as_robosuite(self, env: Any) -> bool:
        """Whether `_observe` stands for sim.env.observe_fidelity on this env: one arm, single-object mode 2,
        the eef sensors and PickPlace's object sensors (the gripper's world pose, then per object its position
        and quaternion relative to the eef, its position and quaternion) in that order, plain (no corrupter,
        filter or delay), only the used object's enabled and active."""
        import mujoco
        from robosuite.utils.observables import NO_CORRUPTION, NO_DELAY, NO_FILTER, Observable

        obs = env._observables
        robot = env.robots[0]
        pf = robot.robot_model.naming_prefix
        if len(robot.arms) != 1 or env.single_object_mode != 2:
            return False
        keys = (f"to_{pf}eef_pos", f"to_{pf}eef_quat", "pos", "quat")
        names = ["world_pose_in_gripper"] + [f"{o.name}_{k}" for o in env.objects for k in keys]
        mine = names[0:1] + [f"{env.objects[env.object_id].name}_{k}" for k in keys]
        objects = [n for n, o in obs.items() if o.modality == "object"]
        eef = [n for n in obs if n in (f"{pf}eef_pos", f"{pf}eef_quat")]
        if objects != names or eef != [f"{pf}eef_pos", f"{pf}eef_quat"]:
            return False
        plain = all(type(obs[n]) is Observable and obs[n]._corrupter is NO_CORRUPTION and obs[n]._filter is NO_FILTER
                    and obs[n]._delayer is NO_DELAY for n in eef + mine)
        enabled = [n for n in objects if obs[n].is_enabled()]
        active = [n for n in objects if obs[n].is_enabled() and obs[n].is_active()]
        if not (plain and enabled == mine and active == mine[1:] and all(obs[n].is_enabled() for n in eef)):
            return False
        model = env.sim.model._model
        arm = robot.arms[0]
        self._eef_site = robot.eef_site_id[arm]
        self._eef_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot.robot_model.eef_name[arm])
        self._obj_body = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, env.objects[env.object_id].root_body)
        self._names = (*eef, *mine)
        return self._eef_body >= 0 and self._obj_body >= 0

    def _observe(self) -> dict[str, dict[str, np.ndarray]]:
        """observe_fidelity's values: robosuite's eef and object sensors run in robosuite's order on the env's
        observation cache (robomimic: one pass, so the object-to-eef values read the object pose the cache
        holds from the state before; fresh: the object sensors once more), leaving the cache as they do.

        Each value is robosuite's own arithmetic on the same inputs, so what one pass computed is reused where
        the next reads the same arrays: the gripper's world pose is the same in both passes (the eef sensors
        run once), and the object pose matrix the fresh pass made is the one the next state's first pass reads
        from the cache."""
        import robosuite.utils.transform_utils as T

        data, cache = self.data, self.env._obs_cache
        eef_pos, eef_quat, world, to_pos, to_quat, pos, quat = self._names

        def put(name: str, value: Any) -> np.ndarray:  # what Observable.update keeps and caches
            value = np.array(value)
            value = value[0] if len(value.shape) == 1 and value.shape[0] == 1 else value
            cache[name] = np.array(value)
            return value

        eef = put(eef_pos, np.array(data.site_xpos[self._eef_site]))
        put(eef_quat, T.convert_quat(data.xquat[self._eef_body], to="xyzw"))
        world_pose = T.pose_inv(T.pose2mat((cache[eef_pos], cache[eef_quat])))
        out = {}
        pose: list[np.ndarray] = []  # the object's own position and quaternion: the same in both passes
        for mode in ("robomimic", "fresh"):
            put(world, world_pose)
            if any(n not in cache for n in (pos, quat, world)):
                rel_pos = np.zeros(3)
            else:
                rel_pose = T.pose_in_A_to_pose_in_B(self._pose_matrix(cache[pos], cache[quat]), cache[world])
                rel_pos, cache[to_quat] = T.mat2pose(rel_pose)
            parts = [put(to_pos, rel_pos), put(to_quat, cache[to_quat] if to_quat in cache else np.zeros(4))]
            if not pose:  # the second pass's sensors would read the same data again and cache equal values
                pose = [put(pos, np.array(data.xpos[self._obj_body])),
                        put(quat, T.convert_quat(data.xquat[self._obj_body], to="xyzw"))]
            out[mode] = {"robot0_eef_pos": np.array(eef), "object": np.concatenate(parts + pose)}
        return out

    def _pose_matrix(self, pos: np.ndarray, quat: np.ndarray) -> np.ndarray:
        """T.pose2mat((pos, quat)), made once per pose: a function of the values alone, kept for the last."""
        import robosuite.utils.transform_utils as T

        key = (pos.tobytes(), quat.tobytes())
        kept = self._object_pose
        if kept is None or kept[0] != key:
            kept = self._object_pose = (key, T.pose2mat((pos, quat)))
        return kept[1]

    def _bin_bounds(self, bin_id: int) -> tuple[float, float, float, float, float, float]:
        """robosuite's not_in_bin bounds of bin `bin_id`: x low/high, y low/high, z low/high."""
        env = self.env
        bin_x_low = env.bin2_pos[0]
        bin_y_low = env.bin2_pos[1]
        if bin_id == 0 or bin_id == 2:
            bin_x_low -= env.bin_size[0] / 2
        if bin_id < 2:
            bin_y_low -= env.bin_size[1] / 2
        bin_x_high = bin_x_low + env.bin_size[0] / 2
        bin_y_high = bin_y_low + env.bin_size[1] / 2
        return (bin_x_low, bin_x_high, bin_y_low, bin_y_high, env.bin2_pos[2], env.bin2_pos[2] + 0.1)

    def _in_bins(self) -> np.ndarray:
        """robosuite's objects_in_bins, as _check_success sets it (a norm is sqrt(d·d), as np.linalg.norm's)."""
        data = self.data
        xpos, site_xpos = data.xpos, data.site_xpos
        in_bins = np.zeros(len(self.bodies))
        for i, body in enumerate(self.bodies):
            obj_pos = xpos[body]
            dist = min([_norm(site_xpos[site] - obj_pos) for site in self.eef_sites])
            r_reach = 1 - np.tanh(10.0 * dist)
            x_low, x_high, y_low, y_high, z_low, z_high = self._bounds[i]
            x, y, z = obj_pos.tolist()
            in_bin = x_low < x < x_high and y_low < y < y_high and z_low < z < z_high
            in_bins[i] = int(in_bin and r_reach < 0.6)
        return in_bins

    def success(self) -> bool:
        return self._success(self._in_bins())

    def _success(self, in_bins: np.ndarray) -> bool:
        """_check_success's answer: one object in its bin (single-object modes), else all of them."""
        if self.env.single_object_mode in {1, 2}:
            return bool(in_bins.sum() > 0)
        return bool(in_bins.sum() == len(self.bodies))

    def _staged(self, in_bins: np.ndarray) -> tuple[Any, Any, Any, Any]:
        reach_mult, grasp_mult, lift_mult, hover_mult = 0.1, 0.35, 0.5, 0.7
        data = self.data
        active = tuple([i for i, inside in enumerate(in_bins.tolist()) if not inside])
        bodies, geoms, placements = self._active_set(active)
        r_reach = 0.0
        if active:
            xpos, site_xpos = data.xpos, data.site_xpos
            dists = [min([_norm(xpos[b] - site_xpos[site]) for site, _ in self.grippers]) for b in bodies]
            r_reach = (1 - np.tanh(10.0 * min(dists))) * reach_mult
        contacts = _contacts(data)
        grasping = any(all(_in_contact(contacts, pad, geoms) for pad in pads) for _, pads in self.grippers)
        r_grasp = int(grasping) * grasp_mult
        r_lift = 0.0
        if active and r_grasp > 0.0:
            object_z_locs = data.xpos[bodies][:, 2]
            z_dists = np.maximum(self._z_target - object_z_locs, 0.0)
            r_lift = grasp_mult + (1 - np.tanh(15.0 * min(z_dists))) * (lift_mult - grasp_mult)
        r_hover = 0.0
        if active:
            object_xy_locs = data.xpos[bodies][:, :2]
            x_quarter, y_quarter = self._quarter_bin
            y_check = np.abs(object_xy_locs[:, 1] - placements[:, 1]) < y_quarter
            x_check = np.abs(object_xy_locs[:, 0] - placements[:, 0]) < x_quarter
            objects_above_bins = np.logical_and(x_check, y_check)
            objects_not_above_bins = np.logical_not(objects_above_bins)
            dists = np.linalg.norm(placements[:, :2] - object_xy_locs, axis=1)
            r_hover_all = np.zeros(len(active))
            r_hover_all[objects_above_bins] = lift_mult + (1 - np.tanh(10.0 * dists[objects_above_bins])) * (
                hover_mult - lift_mult)
            r_hover_all[objects_not_above_bins] = r_lift + (1 - np.tanh(10.0 * dists[objects_not_above_bins])) * (
                hover_mult - lift_mult)
            r_hover = np.max(r_hover_all)
        return r_reach, r_grasp, r_lift, r_hover

    def __call__(self, dense: bool) -> tuple[bool, float | None]:
        in_bins = self._in_bins()
        env = self.env
        success = self._success(in_bins)
        if not dense:
            return success, None
        reward = in_bins.sum()
        reward += max(self._staged(in_bins))
        if env.reward_scale is not None:
            reward *= env.reward_scale
            if env.single_object_mode == 0:
                reward /= 4.0
        return success, float(reward)


#: env name -> a builder of its fast signals from a live env (rebuilt whenever the env's model is replaced)
FAST_SIGNALS: dict[str, Callable[[Any], Callable[[bool], tuple[bool, float | None]]]] = {
    "Lift": LiftSignals, "PickPlaceCan": PickPlaceSignals}


def build(env: Any, env_name: str) -> Callable[[bool], tuple[bool, float | None]] | None:
    """The fast signals of `env_name` on `env`, or None: read them through robosuite (sim.env.read_signals)."""
    maker = FAST_SIGNALS.get(env_name)
    return maker(env) if maker is not None else None


def light_forward(env: Any, state: np.ndarray) -> None:
    """Set a flattened state and compute what the fast signals and the fidelity observations read: body, site
    and geom poses (mj_kinematics) and contacts (mj_collision). The caller has checked the state's width."""
    import mujoco

    env.sim.set_state_from_flattened(state)
    model, data = env.sim.model._model, env.sim.data._data
    mujoco.mj_kinematics(model, data)
    mujoco.mj_collision(model, data)
