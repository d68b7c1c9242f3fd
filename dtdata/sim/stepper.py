"""`env.step` for the robots dtdata plays, with the same floats and a fifth of robosuite's Python.

robosuite 1.5's step runs its controller stack once per physics substep (25 per step at 20 Hz): the robot,
its composite controller and each part controller look up sites by name, rebuild action limits three times
for an assertion, ask for each Jacobian separately and copy arrays between layers. The arithmetic is a small
part of it. `step` does the first substep of every step through robosuite itself (it sets the goals and
pushes the robot's history buffers) and the other substeps with the same NumPy and MuJoCo calls on the same
inputs, in the same order, writing the same controller attributes, so every state, controller value, control
and observable is bit for bit what `env.step` leaves (tests/sim/test_stepper.py holds it to that, on Lift and
Can, against `env.step` in the same process).

It takes this path only for what it was checked on: robosuite 1.5.2, one fixed-base robot under a composite
controller of robosuite's own classes, an OSC arm without interpolators and one reference site, simple
grippers, lite physics and no on-screen viewer. Anything else goes through `env.step` unchanged.
"""

from __future__ import annotations

import weakref
from typing import Any

import numpy as np

CHECKED_ROBOSUITE = "1.5.2"


def step(env: Any, action: np.ndarray) -> None:
    """Step `env` by `action` exactly as `env.step(action)` does, without building its observation dict.

    The reward, `done` and `timestep` are robosuite's own; read observations with `sim.env.observe`.
    """
    plan = _plan(env)
    if plan is None:
        env.step(action)
        return
    if env.done:
        raise ValueError("executing action in terminated episode")
    env.timestep += 1
    sim = env.sim
    substeps = int(env.control_timestep / env.model_timestep)
    sim.step1()
    env._pre_action(action, True)  # robosuite's own: goals, gripper command and the robot's history buffers
    sim.step2()
    env._update_observables()
    for _ in range(substeps - 1):
        sim.step1()
        plan.control(env)
        sim.step2()
        env._update_observables()
    env.cur_time += env.control_timestep
    env._post_action(action)


class _Plan:
    """One robot's controllers, resolved once: what robot.control does on a substep that is not a policy step."""

    def __init__(self, env: Any) -> None:
        import mujoco
        from robosuite.utils.control_utils import nullspace_torques, opspace_matrices, orientation_error

        self.mj_jac_site, self.mj_full_m = mujoco.mj_jacSite, mujoco.mj_fullM
        self.opspace_matrices, self.nullspace_torques = opspace_matrices, nullspace_torques
        self.orientation_error = orientation_error
        robot = env.robots[0]
        composite = robot.composite_controller
        nv = env.sim.model.nv
        self.parts: list[tuple[str, bool, Any]] = [
            (name, name in composite.arms, _index(robot._ref_actuators_indexes_dict[name]))
            for name in composite.part_controllers]
        self.arms = {}
        for name, c in composite.part_controllers.items():
            if name in composite.arms:
                self.arms[name] = (env.sim.model.site_name2id(c.ref_name),
                                   env.sim.model.site_name2id(f"{c.naming_prefix}{c.part_name}_center"),
                                   _index(c.qpos_index), _index(c.qvel_index))
        self.jac = (np.zeros((3, nv)), np.zeros((3, nv)), np.zeros((3, nv)), np.zeros((3, nv)))
        self.full_mass = np.ndarray(shape=(nv, nv), dtype=np.float64, order="C")

    def control(self, env: Any) -> None:
        model, data = env.sim.model._model, env.sim.data._data
        robot = env.robots[0]
        composite = robot.composite_controller
        controllers = composite.part_controllers
        qvel, qpos = data.qvel, data.qpos
        site_xpos, site_xmat = data.site_xpos, data.site_xmat
        for arm, (_, base, _, _) in self.arms.items():  # composite.update_state()
            controllers[arm].update_origin(site_xpos[base].copy(), site_xmat[base].reshape([3, 3]).copy())
        applied = composite._applied_action_dict
        applied.clear()
        enabled = robot._enabled_parts
        ctrl, ctrl_range = data.ctrl, model.actuator_ctrlrange
        for name, is_arm, actuators in self.parts:
            if not enabled.get(name, False):
                continue
            c = controllers[name]
            if is_arm:
                ref, base, qpos_index, qvel_index = self.arms[name]
                jacp, jacr, base_jacp, base_jacr = self.jac
                if c.new_update:  # Controller.update under lite physics: no forward
                    self.mj_jac_site(model, data, jacp, jacr, ref)
                    c.ref_pos[:] = site_xpos[ref]
                    c.ref_ori_mat[:, :] = site_xmat[ref].reshape([3, 3])
                    c.ref_pos_vel[:] = np.dot(jacp, qvel)
                    c.ref_ori_vel[:] = np.dot(jacr, qvel)
                    c.J_pos[:, :] = jacp[:, qvel_index]
                    c.J_ori[:, :] = jacr[:, qvel_index]
                    c.J_full[:3] = c.J_pos
                    c.J_full[3:] = c.J_ori
                    c.joint_pos = qpos[qpos_index].copy()
                    c.joint_vel = qvel[qvel_index].copy()
                    self.mj_full_m(model, self.full_mass, data.qM)
                    # robosuite's own gather, not a slice: it leaves the block in the memory order LAPACK's
                    # inverse then sees, and another order changes its last bits
                    c.mass_matrix = self.full_mass[c.qvel_index, :][:, c.qvel_index]
                    c.new_update = False
                # OperationalSpaceController.run_controller, without interpolators, input frame "base"
                desired_world_pos = c.origin_pos + np.dot(c.origin_ori, c.goal_pos)
                ori_error = self.orientation_error(np.dot(c.origin_ori, c.goal_ori), c.ref_ori_mat)
                self.mj_jac_site(model, data, base_jacp, base_jacr, base)
                kp, kd = c.kp, c.kd
                desired_force = (np.multiply(desired_world_pos - c.ref_pos, kp[0:3])
                                 + np.multiply(-(c.ref_pos_vel - np.dot(base_jacp, qvel)), kd[0:3]))
                desired_torque = (np.multiply(ori_error, kp[3:6])
                                  + np.multiply(-(c.ref_ori_vel - np.dot(base_jacr, qvel)), kd[3:6]))
                lambda_full, lambda_pos, lambda_ori, nullspace_matrix = self.opspace_matrices(
                    c.mass_matrix, c.J_full, c.J_pos, c.J_ori)
                if c.uncoupling:
                    wrench = np.concatenate([np.dot(lambda_pos, desired_force), np.dot(lambda_ori, desired_torque)])
                else:
                    wrench = np.dot(lambda_full, np.concatenate([desired_force, desired_torque]))
                torques = np.dot(c.J_full.T, wrench) + data.qfrc_bias[qvel_index]
                torques += self.nullspace_torques(c.mass_matrix, nullspace_matrix, c.initial_joint, c.joint_pos,
                                                  c.joint_vel)
                c.torques = out = torques
            else:
                # SimpleGripController.run_controller, without an interpolator, its goal set
                if c.new_update:
                    c.joint_pos = qpos[c.qpos_index]
                    c.joint_vel = qvel[c.qvel_index]
                c.vels = out = np.array(c.goal_qvel)
                if c.use_action_scaling:
                    low, high = c.actuator_min, c.actuator_max
                    c.vels = out = 0.5 * (high + low) + 0.5 * (high - low) * out
            c.new_update = True
            applied[name] = out
            # FixedBaseRobot.control: clip to the actuators' range and apply
            ctrl[actuators] = np.clip(out, ctrl_range[actuators, 0], ctrl_range[actuators, 1])


def _index(index: Any) -> Any:
    """A slice where `index` is a run of consecutive integers (the same elements, read without a gather)."""
    values = [int(i) for i in np.asarray(index).reshape(-1)]
    if values and values == list(range(values[0], values[0] + len(values))):
        return slice(values[0], values[0] + len(values))
    return np.asarray(values, dtype=np.intp)


def _owners(env: Any) -> list[Any]:
    """What a plan is resolved from: the sim and its model, each robot, its composite and part controllers."""
    out = [env.sim, env.sim.model]
    for robot in getattr(env, "robots", ()):
        composite = robot.composite_controller
        out += [robot, composite, *composite.part_controllers.values()]
    return out


def _plan(env: Any) -> _Plan | None:
    """The fast plan for `env` (None: it goes through env.step), resolved on first use and again whenever its
    sim, robots or controllers change. The owners are held weakly: a plan never keeps a dropped sim alive."""
    owners = _owners(env)
    seen = env.__dict__.get("_dtdata_step_owners")
    if seen is not None and len(seen) == len(owners) and all(r() is o for r, o in zip(seen, owners, strict=True)):
        return env.__dict__["_dtdata_step_plan"]
    plan = _Plan(env) if _supported(env) else None
    env.__dict__["_dtdata_step_plan"] = plan
    env.__dict__["_dtdata_step_owners"] = [weakref.ref(o) for o in owners]
    return plan


def _supported(env: Any) -> bool:
    import robosuite
    from robosuite.controllers.composite.composite_controller import CompositeController
    from robosuite.controllers.parts.arm.osc import OperationalSpaceController
    from robosuite.controllers.parts.controller import Controller
    from robosuite.controllers.parts.gripper.simple_grip import SimpleGripController
    from robosuite.environments.base import MujocoEnv
    from robosuite.environments.robot_env import RobotEnv
    from robosuite.robots.fixed_base_robot import FixedBaseRobot

    if robosuite.__version__ != CHECKED_ROBOSUITE or not isinstance(env, RobotEnv):
        return False
    kind = type(env)
    if kind.step is not MujocoEnv.step or kind._pre_action is not RobotEnv._pre_action:
        return False
    if not env.lite_physics or env.viewer is not None or env.has_renderer or len(env.robots) != 1:
        return False
    robot = env.robots[0]
    if type(robot).control is not FixedBaseRobot.control:
        return False
    composite = robot.composite_controller
    if type(composite) is not CompositeController:
        return False
    for name, c in composite.part_controllers.items():
        if name in composite.arms:
            if type(c) is not OperationalSpaceController or type(c).update is not Controller.update:
                return False
            if c.interpolator_pos is not None or c.interpolator_ori is not None or c.input_ref_frame != "base":
                return False
            if c.num_ref_sites != 1 or not c.lite_physics or not isinstance(c.ref_name, str):
                return False
        elif name in composite.grippers:
            if type(c) is not SimpleGripController or c.interpolator is not None:
                return False
        else:
            return False
    return True
