"""Success and shaped reward from cached MuJoCo ids, for the tasks that have a fast path.

robosuite's `reward()` and `_check_success()` stay the definition: a fast path repeats their arithmetic, in the
same order and in float64, on the ids robosuite looks up by name on every call (its contact checks rebuild name
lists each time), and tests hold it equal to robosuite's own, bit for bit, on every state of generated and
robomimic-processed files. A task without an entry in FAST_SIGNALS is read through robosuite (sim.env).

A fast path also states what it reads of the simulation: positions and contacts, so a replayed state needs
MuJoCo's kinematics and collision detection only (`light_forward`), not the full forward pass.
"""

from __future__ import annotations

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


def _contacts(data: Any) -> list[tuple[int, int]]:
    n = int(data.ncon)
    return list(zip(data.contact.geom1[:n].tolist(), data.contact.geom2[:n].tolist(), strict=True)) if n else []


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
        self.grippers = []
        for g in _grippers(env):
            site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, g.important_sites["grip_site"])
            pads = [_geom_ids(model, g.important_geoms[k]) for k in ("left_fingerpad", "right_fingerpad")]
            self.grippers.append((site, pads))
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
    all four in its model: the three it does not use sit outside the bins). No fast observations: Can's object
    observables go through robosuite (`observe` is None), but what they read (body and site poses) is all
    kinematics, so replay still needs only `light_forward` (`kinematic_observables`)."""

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
        self.grippers = []
        for g in _grippers(env):
            site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, g.important_sites["grip_site"])
            pads = [_geom_ids(model, g.important_geoms[k]) for k in ("left_fingerpad", "right_fingerpad")]
            self.grippers.append((site, pads))
        self.observe = None
        self._active: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray, frozenset[int]]] = {}

    def _active_set(self, active: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray, frozenset[int]]:
        """The active objects' body ids and target bins as index arrays, and their contact geoms (kept per set)."""
        if (found := self._active.get(active)) is None:
            found = self._active[active] = (
                np.array([self.bodies[i] for i in active], dtype=np.intp),
                np.array([self.target_ids[i] for i in active], dtype=np.intp),
                frozenset().union(*(self.object_geoms[i] for i in active)))
        return found

    def _not_in_bin(self, obj_pos: np.ndarray, bin_id: int) -> bool:
        env = self.env
        bin_x_low = env.bin2_pos[0]
        bin_y_low = env.bin2_pos[1]
        if bin_id == 0 or bin_id == 2:
            bin_x_low -= env.bin_size[0] / 2
        if bin_id < 2:
            bin_y_low -= env.bin_size[1] / 2
        bin_x_high = bin_x_low + env.bin_size[0] / 2
        bin_y_high = bin_y_low + env.bin_size[1] / 2
        return not (bin_x_low < obj_pos[0] < bin_x_high and bin_y_low < obj_pos[1] < bin_y_high
                    and env.bin2_pos[2] < obj_pos[2] < env.bin2_pos[2] + 0.1)

    def _in_bins(self) -> np.ndarray:
        """robosuite's objects_in_bins, as _check_success sets it."""
        data = self.data
        in_bins = np.zeros(len(self.bodies))
        for i, body in enumerate(self.bodies):
            obj_pos = data.xpos[body]
            dist = min([np.linalg.norm(data.site_xpos[site] - obj_pos) for site in self.eef_sites])
            r_reach = 1 - np.tanh(10.0 * dist)
            in_bins[i] = int((not self._not_in_bin(obj_pos, i)) and r_reach < 0.6)
        return in_bins

    def success(self) -> bool:
        in_bins = self._in_bins()
        if self.env.single_object_mode in {1, 2}:
            return bool(np.sum(in_bins) > 0)
        return bool(np.sum(in_bins) == len(self.bodies))

    def _staged(self, in_bins: np.ndarray) -> tuple[Any, Any, Any, Any]:
        reach_mult, grasp_mult, lift_mult, hover_mult = 0.1, 0.35, 0.5, 0.7
        data, env = self.data, self.env
        active = tuple(i for i in range(len(self.bodies)) if not in_bins[i])
        bodies, target_bin_ids, geoms = self._active_set(active)
        r_reach = 0.0
        if active:
            dists = [min([np.linalg.norm(data.xpos[b] - data.site_xpos[site]) for site, _ in self.grippers])
                     for b in bodies]
            r_reach = (1 - np.tanh(10.0 * min(dists))) * reach_mult
        contacts = _contacts(data)
        grasping = any(all(_in_contact(contacts, pad, geoms) for pad in pads) for _, pads in self.grippers)
        r_grasp = int(grasping) * grasp_mult
        r_lift = 0.0
        if active and r_grasp > 0.0:
            z_target = env.bin2_pos[2] + 0.25
            object_z_locs = data.xpos[bodies][:, 2]
            z_dists = np.maximum(z_target - object_z_locs, 0.0)
            r_lift = grasp_mult + (1 - np.tanh(15.0 * min(z_dists))) * (lift_mult - grasp_mult)
        r_hover = 0.0
        if active:
            placements = env.target_bin_placements
            object_xy_locs = data.xpos[bodies][:, :2]
            y_check = np.abs(object_xy_locs[:, 1] - placements[target_bin_ids, 1]) < env.bin_size[1] / 4.0
            x_check = np.abs(object_xy_locs[:, 0] - placements[target_bin_ids, 0]) < env.bin_size[0] / 4.0
            objects_above_bins = np.logical_and(x_check, y_check)
            objects_not_above_bins = np.logical_not(objects_above_bins)
            dists = np.linalg.norm(placements[target_bin_ids, :2] - object_xy_locs, axis=1)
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
        if env.single_object_mode in {1, 2}:
            success = bool(np.sum(in_bins) > 0)
        else:
            success = bool(np.sum(in_bins) == len(self.bodies))
        if not dense:
            return success, None
        reward = np.sum(in_bins)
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
