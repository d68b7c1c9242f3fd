"""Scripted pick policies of tunable skill, the raw material of `dtdata generate`.

Owns: `Skill` (the parameters of one operator or policy), the named skill tiers (the PH expert, the six MH
operators, the MG policy distribution), and `PickPolicy`, a phase machine (approach above the object,
descend, close, lift, and for Can carry and drop) whose clumsiness comes from its Skill: slow or
overshooting gains, white and slowly drifting noise, tilting, aiming errors, pauses, premature closing and
a random walk mixed in. Failed grasps are retried the way a person would, up to `Skill.retries` times.

Nothing here imports robosuite; `task_inputs` reads positions off a robosuite env it is given.
"""

from __future__ import annotations

from dataclasses import dataclass, fields
from typing import Any

import numpy as np

from dtdata.errors import ConfigError

ACTION_DIM = 7
METRES_PER_ACTION = 0.05  # OSC_POSE output_max: an action of 1.0 moves the goal 5 cm

# Phase names; a plain string keeps the policy state readable in logs.
APPROACH, DESCEND, CLOSE, LIFT, CARRY, LOWER, RELEASE, RETREAT, GIVE_UP = (
    "approach", "descend", "close", "lift", "carry", "lower", "release", "retreat", "give_up",
)


@dataclass(frozen=True)
class Skill:
    """How one scripted operator moves. The defaults are the clean expert; larger numbers are clumsier."""

    name: str = "expert"
    gain: float = 1.0  # share of the remaining error commanded per step; < 1 is slow, > 1 overshoots
    max_speed: float = 1.0  # cap on each translation action component
    noise: float = 0.0  # sigma of white noise on translation actions (action units)
    tremor: float = 0.0  # sigma of a slowly drifting (AR(1), rho 0.9) offset on translation actions
    rot_noise: float = 0.0  # sigma of noise on rotation actions: the gripper tilts and misses
    aim_error: float = 0.0  # sigma (m) of a per-attempt xy offset of the grasp point
    pause_prob: float = 0.0  # chance per step of starting a pause (arm still, gripper as it was)
    pause_steps: int = 0  # longest pause, in steps
    close_steps: int = 12  # steps the gripper is held closed before lifting
    early_close: float = 0.0  # chance per attempt of closing before the descent is finished
    random_mix: float = 0.0  # weight of a random-walk action mixed in; 1 is a random policy
    retries: int = 2  # failed grasps retried before giving up
    linger: int = 0  # steps still recorded after the first success (people stop recording late)

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if f.name != "name" and (not np.isfinite(value) or value < 0):
                raise ConfigError(f"must be a finite number >= 0, got {value!r}", field=f"skill.{f.name}")
        if not 0 < self.gain <= 3:
            raise ConfigError(f"must be in (0, 3], got {self.gain}", field="skill.gain")
        if not 0 < self.max_speed <= 1:
            raise ConfigError(f"must be in (0, 1], got {self.max_speed}", field="skill.max_speed")
        for name in ("pause_prob", "early_close", "random_mix"):
            if getattr(self, name) > 1:
                raise ConfigError(f"is a probability or weight in [0, 1], got {getattr(self, name)}",
                                  field=f"skill.{name}")
        if self.close_steps < 1:
            raise ConfigError(f"must be >= 1, got {self.close_steps}", field="skill.close_steps")

    def as_dict(self) -> dict[str, Any]:
        return {f.name: getattr(self, f.name) for f in fields(self)}


EXPERT = Skill(name="expert", noise=0.02, linger=3)

# The six MH operators, two per tier, from a careful person to a clumsy one.
OPERATORS: dict[str, Skill] = {
    "better_operator_1": Skill("better_operator_1", gain=0.9, noise=0.05, tremor=0.03, aim_error=0.002,
                               pause_prob=0.01, pause_steps=3, close_steps=13, linger=5),
    "better_operator_2": Skill("better_operator_2", gain=0.8, noise=0.06, tremor=0.05, aim_error=0.003,
                               pause_prob=0.02, pause_steps=4, close_steps=14, linger=8),
    "okay_operator_1": Skill("okay_operator_1", gain=0.6, max_speed=0.7, noise=0.12, tremor=0.08,
                             rot_noise=0.03, aim_error=0.006, pause_prob=0.03, pause_steps=8, close_steps=15,
                             early_close=0.15, retries=3, linger=10),
    "okay_operator_2": Skill("okay_operator_2", gain=1.4, noise=0.15, tremor=0.12, rot_noise=0.05,
                             aim_error=0.009, pause_prob=0.06, pause_steps=10, close_steps=14, early_close=0.3,
                             retries=3, linger=12),
    "worse_operator_1": Skill("worse_operator_1", gain=0.45, max_speed=0.5, noise=0.2, tremor=0.12,
                              rot_noise=0.08, aim_error=0.016, pause_prob=0.05, pause_steps=12,
                              close_steps=18, early_close=0.3, retries=2, linger=15),
    "worse_operator_2": Skill("worse_operator_2", gain=1.8, max_speed=0.6, noise=0.3, tremor=0.15,
                              rot_noise=0.1, aim_error=0.016, pause_prob=0.08, pause_steps=15, close_steps=16,
                              early_close=0.4, retries=2, linger=15),
}
TIERS = ("better", "okay", "worse")


def sample_mg_skill(rng: np.random.Generator, index: int) -> Skill:
    """One MG policy: like a checkpoint of an RL run, anywhere from near-random to decent.

    Competence `u` in [0, 1] is drawn so that most policies are poor, as in robomimic's MG data.
    """
    return mg_skill(float(rng.beta(1.0, 1.6)), rng, index)


def mg_skill(u: float, rng: np.random.Generator, index: int) -> Skill:
    """The MG policy of competence `u` (0 near-random, 1 a decent but sloppy controller)."""
    bad = 1.0 - u
    return Skill(
        name=f"mg_policy_{index}",
        gain=float(np.clip(0.3 + 0.7 * u + rng.normal(0, 0.15), 0.2, 2.0)),
        noise=float(0.05 + 0.4 * bad * rng.uniform(0.5, 1.5)),
        tremor=float(0.15 * bad),
        rot_noise=float(0.15 * bad**2),
        aim_error=float(0.012 * bad),
        pause_prob=float(0.05 * bad),
        pause_steps=int(round(10 * bad)),
        close_steps=int(rng.integers(8, 20)),
        early_close=float(0.5 * bad),
        random_mix=float(np.clip(1.1 * bad**1.5 - 0.1, 0.0, 1.0)),
        retries=int(rng.integers(0, 4)),
    )


@dataclass(frozen=True)
class TaskGeometry:
    """Heights a pick policy needs, in metres (world frame)."""

    table_z: float
    hover: float = 0.08  # above the object before descending
    grasp_dz: float = -0.005  # grasp point relative to the object's centre
    lift_z: float = 0.25  # lift to this height above the table
    place: np.ndarray | None = None  # xyz to drop the object at, or None for lift-only tasks


class PickPolicy:
    """A phase machine over (eef position, object position) that returns 7-d OSC actions in [-1, 1]."""

    def __init__(self, skill: Skill, rng: np.random.Generator, geometry: TaskGeometry) -> None:
        self.skill = skill
        self.rng = rng
        self.geo = geometry
        self.phase = APPROACH
        self.phase_steps = 0
        self.attempts = 0
        self.grip = -1.0
        self.pause_left = 0
        self.drift = np.zeros(3)
        self.walk = np.zeros(ACTION_DIM)
        self.grasp_xy = np.zeros(2)
        self.lift_start_obj_z = 0.0
        self._new_attempt()

    def _new_attempt(self) -> None:
        self.aim = self.rng.normal(0.0, self.skill.aim_error, size=2) if self.skill.aim_error else np.zeros(2)
        self.close_early = bool(self.rng.random() < self.skill.early_close)

    def _goto(self, phase: str) -> None:
        self.phase, self.phase_steps = phase, 0

    def act(self, eef: np.ndarray, obj: np.ndarray) -> np.ndarray:
        """The action for the current positions; advances the phase machine."""
        target = self._target(eef, obj)
        self.phase_steps += 1
        s = self.skill
        move = np.clip(s.gain * (target - eef) / METRES_PER_ACTION, -s.max_speed, s.max_speed)
        if s.tremor:
            self.drift = 0.9 * self.drift + np.sqrt(1 - 0.81) * self.rng.normal(0.0, s.tremor, 3)
            move = move + self.drift
        if s.noise:
            move = move + self.rng.normal(0.0, s.noise, 3)
        rot = self.rng.normal(0.0, s.rot_noise, 3) if s.rot_noise else np.zeros(3)
        action = np.concatenate([move, rot, [self.grip]])
        if self.pause_left > 0 or (s.pause_prob and self.rng.random() < s.pause_prob):
            if self.pause_left == 0:
                self.pause_left = int(self.rng.integers(1, max(s.pause_steps, 1) + 1))
            self.pause_left -= 1
            action[:6] = 0.0
        if s.random_mix:
            self.walk = np.clip(0.8 * self.walk + self.rng.normal(0.0, 0.5, ACTION_DIM), -1.0, 1.0)
            action = (1 - s.random_mix) * action + s.random_mix * self.walk
        return np.clip(action, -1.0, 1.0)

    def _target(self, eef: np.ndarray, obj: np.ndarray) -> np.ndarray:
        geo, s = self.geo, self.skill
        aim = obj[:2] + self.aim
        if self.phase == APPROACH:
            self.grip = -1.0
            target = np.array([aim[0], aim[1], obj[2] + geo.hover])
            err = target - eef
            if (np.linalg.norm(err[:2]) < 0.01 and abs(err[2]) < 0.02) or self.phase_steps > 80:
                self._goto(DESCEND)
            return target
        if self.phase == DESCEND:
            target = np.array([aim[0], aim[1], obj[2] + geo.grasp_dz])
            done_at = 0.035 if self.close_early else 0.008
            if abs(eef[2] - target[2]) < done_at or self.phase_steps > 50:
                self._goto(CLOSE)
            return target
        if self.phase == CLOSE:
            self.grip = 1.0
            if self.phase_steps >= s.close_steps:
                self.grasp_xy = eef[:2].copy()
                self.lift_start_obj_z = float(obj[2])
                self._goto(LIFT)
            return eef.copy()
        if self.phase == LIFT:
            target = np.array([self.grasp_xy[0], self.grasp_xy[1], geo.table_z + geo.lift_z])
            lifted = obj[2] > self.lift_start_obj_z + 0.02
            if not lifted and eef[2] > obj[2] + 0.06 and self.phase_steps > 8:
                self._goto(RELEASE if self.attempts < s.retries else GIVE_UP)
            elif lifted and geo.place is not None and abs(eef[2] - target[2]) < 0.03:
                self._goto(CARRY)
            return target
        if self.phase in (CARRY, LOWER):
            return self._carry(eef, obj)
        if self.phase == RELEASE:
            self.grip = -1.0
            if self.phase_steps >= 6:
                self.attempts += 1
                self._new_attempt()
                self._goto(APPROACH)
            return eef + np.array([0.0, 0.0, 0.02])
        if self.phase == RETREAT:
            self.grip = -1.0
            return np.array([eef[0], eef[1], geo.table_z + geo.lift_z])
        return eef.copy()  # GIVE_UP: hold still, the episode runs out

    def _carry(self, eef: np.ndarray, obj: np.ndarray) -> np.ndarray:
        geo = self.geo
        place = np.asarray(geo.place, dtype=np.float64)
        if obj[2] < geo.table_z + 0.02:  # dropped on the way: pick it up again if allowed
            self._goto(RELEASE if self.attempts < self.skill.retries else GIVE_UP)
            return eef.copy()
        if self.phase == CARRY:
            target = np.array([place[0], place[1], geo.table_z + geo.lift_z])
            if np.linalg.norm((target - eef)[:2]) < 0.015:
                self._goto(LOWER)
            return target
        target = np.array([place[0], place[1], place[2]])
        if eef[2] - target[2] < 0.02 or self.phase_steps > 30:
            self.grip = -1.0
            self._goto(RETREAT)
        return target


def task_geometry(env: Any, task: str) -> TaskGeometry:
    """Heights and the drop point of `task` in a robosuite env."""
    if task == "lift":
        return TaskGeometry(table_z=float(env.model.mujoco_arena.table_offset[2]))
    if task == "can":
        obj_id = env.object_to_id["can"]
        bin_xy = np.asarray(env.target_bin_placements[obj_id], dtype=np.float64)
        bin_z = float(env.bin2_pos[2])
        return TaskGeometry(table_z=bin_z, hover=0.1, grasp_dz=0.0, lift_z=0.2,
                            place=np.array([bin_xy[0], bin_xy[1], bin_z + 0.12]))
    raise ConfigError(f"no scripted policy for task {task!r}", field="task")


def task_inputs(env: Any, task: str) -> tuple[np.ndarray, np.ndarray]:
    """(eef position, object position) in the world frame, read off the sim's current data."""
    data = env.sim.data
    eef = np.array(data.site_xpos[env.robots[0].eef_site_id["right"]])
    if task == "lift":
        obj = np.array(data.body_xpos[env.cube_body_id])
    elif task == "can":
        obj = np.array(data.body_xpos[env.obj_body_id["Can"]])
    else:
        raise ConfigError(f"no scripted policy for task {task!r}", field="task")
    return eef, obj
