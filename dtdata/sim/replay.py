"""Recorded MuJoCo states -> per-transition signals (success, dense reward) and replay fidelity.

Time alignment (robomimic's): states[t] is the state before actions[t]; transition t's signals describe
s_{t+1} = states[t+1], and the unstored s_N comes from one env.step of actions[N-1] from states[N-1]. Every
signal is evaluated on a forwarded state (set_state + mj_forward), not taken from env.step, whose reward is
one physics substep stale.

Lean by design: one model load per episode, and when the next episode's model has the same structure as the
loaded one (robomimic Lift demos differ only in cube size) the compiled model is swapped into the existing
simulator instead of rebuilding the robosuite env; observations are computed only for fidelity checks.
"""

from __future__ import annotations

import hashlib
import logging
from collections import OrderedDict
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtdata.errors import DtdataError, SimulationError
from dtdata.sim import env as E

log = logging.getLogger(__name__)

#: recorded observations checked against the replay, and the slices of `object` that are quaternions
#: (compared up to sign: q and -q are the same rotation)
FIDELITY_KEYS = ("robot0_eef_pos", "object")
OBJECT_QUATERNIONS = {"lift": [slice(3, 7)], "can": [slice(3, 7), slice(10, 14)]}


@dataclass(frozen=True)
class EpisodeInput:
    """What replay needs of one episode. Arrays are [N, ...] in step order."""

    episode: int
    model_xml: str
    states: np.ndarray  # [N, 1+nq+nv] float64
    actions: np.ndarray  # [N, A]
    recorded_obs: dict[str, np.ndarray] = field(default_factory=dict)  # FIDELITY_KEYS present in the store
    recorded_reward: np.ndarray | None = None  # [N]
    recorded_done: np.ndarray | None = None  # [N]


@dataclass(frozen=True)
class EpisodeSignals:
    episode: int
    signals: dict[str, np.ndarray]  # name -> [N]; "success" always
    fidelity: dict[str, Any]


class Replayer:
    """One robosuite env, reused across episodes, computing the signals that the rewards need."""

    def __init__(self, env_args: dict[str, Any], task: str, signals: frozenset[str], *, fidelity: bool = True):
        self.env = E.make_env(env_args)
        self.task = task
        self.signals = signals
        self.fidelity = fidelity
        self.reward_scale = env_args.get("env_kwargs", {}).get("reward_scale", 1.0)
        self._compiled: OrderedDict[str, Any] = OrderedDict()
        self._loaded_signature: bytes | None = None
        self.fast_loads = 0
        self.full_loads = 0

    # --- model loading --------------------------------------------------------------------------------

    def load_model(self, xml: str) -> None:
        """Put a recorded model into the env: a swap of compiled models when the structure is the same."""
        import copy

        import mujoco

        if self._loaded_signature is None:
            self._full_load(xml)
            return
        processed = E.edit_model_xml(self.env, xml)
        for processor in self.env._xml_processors:  # what robosuite applies before it compiles
            processed = processor(processed)
        key = hashlib.sha256(processed.encode()).hexdigest()
        model = self._compiled.get(key)
        if model is None:
            try:
                model = mujoco.MjModel.from_xml_string(processed)
            except ValueError as exc:
                raise SimulationError(f"MuJoCo cannot compile model_file ({exc})", field="model_file") from exc
            self._compiled[key] = model
            while len(self._compiled) > 4:
                self._compiled.popitem(last=False)
        if _structure(model) == self._loaded_signature:
            # Same bodies, joints, geoms and sites under the same names: every id robosuite cached is still
            # valid, so a fresh MjSim around the new model is all that changes (everyone holds `env.sim`).
            self.env.sim.__init__(copy.copy(model))
            self.fast_loads += 1
        else:
            self._full_load(xml)

    def _full_load(self, xml: str) -> None:
        E.restore_model(self.env, xml)
        self._loaded_signature = _structure(self.env.sim.model._model)
        self.full_loads += 1

    # --- per episode ----------------------------------------------------------------------------------

    def replay(self, ep: EpisodeInput) -> EpisodeSignals:
        n = ep.states.shape[0]
        self.load_model(ep.model_xml)
        width = E.state_width(self.env)
        if ep.states.ndim != 2 or ep.states.shape[1] != width:
            raise SimulationError(
                f"state width {ep.states.shape[-1]} does not fit the model (1 + nq + nv = {width})",
                episode=ep.episode,
                field="states",
            )
        want_dense = "dense" in self.signals
        success = np.zeros(n, dtype=bool)
        dense = np.zeros(n, dtype=np.float64) if want_dense else None
        obs_err = {k: 0.0 for k in ep.recorded_obs} if self.fidelity else {}
        for k in range(n):
            E.set_state(self.env, ep.states[k])
            if obs_err:
                self._compare_obs(ep, k, obs_err)
            if k > 0:
                self._signals_at(k - 1, success, dense)
        prepare_final_step(self.env, ep.actions[: n - 1])
        final = E.step_to_next_state(self.env, ep.states[n - 1], ep.actions[n - 1])
        E.set_state(self.env, final)
        self._signals_at(n - 1, success, dense)
        signals = {"success": success}
        if dense is not None:
            signals["dense"] = dense
        return EpisodeSignals(ep.episode, signals, self._fidelity(ep, success, obs_err))

    def _signals_at(self, t: int, success: np.ndarray, dense: np.ndarray | None) -> None:
        success[t] = bool(self.env._check_success())
        if dense is not None:
            shaping = self.env.reward_shaping
            self.env.reward_shaping = True
            try:
                dense[t] = float(self.env.reward(None))
            finally:
                self.env.reward_shaping = shaping

    def _compare_obs(self, ep: EpisodeInput, k: int, err: dict[str, float]) -> None:
        now = E.observe(self.env)
        for key, rec in ep.recorded_obs.items():
            a, b = np.asarray(now[key], np.float64), np.asarray(rec[k], np.float64)
            d = np.abs(a - b)
            if key == "object":
                for sl in OBJECT_QUATERNIONS.get(self.task, []):
                    d[sl] = np.minimum(d[sl], np.abs(a[sl] + b[sl]))
            err[key] = max(err[key], float(d.max()))

    def _fidelity(self, ep: EpisodeInput, success: np.ndarray, obs_err: dict[str, float]) -> dict[str, Any]:
        out: dict[str, Any] = {f"obs_err.{k}": v for k, v in obs_err.items()}
        if ep.recorded_reward is not None:
            recorded = np.asarray(ep.recorded_reward) >= 1.0 - 1e-9
            out["reward_mismatch"] = int(np.count_nonzero(recorded != success))
        if ep.recorded_done is not None:
            done = np.asarray(ep.recorded_done).astype(bool)
            allowed = success.copy()
            allowed[-1] = True  # robomimic's human datasets also mark the last step done
            out["done_mismatch"] = int(np.count_nonzero(done & ~allowed))
        return out


def prepare_final_step(env: Any, actions_before: np.ndarray) -> None:
    """Make the env's hidden controller state what the recording had before the last action.

    A flattened state holds no controller state, but robosuite's grippers integrate their command
    (PandaGripper: current_action += ±speed per step), so stepping from a restored state with a fresh
    gripper closes or opens it at the wrong force: in checks on generated Lift demos, the stepped state was
    off by up to 0.15 without this and by < 1e-7 with it. The command is rebuilt by running the gripper's own
    format_action over the recorded actions. The solver warm start is zeroed, so the result does not depend
    on which episode the env replayed before.
    """
    env.sim.data.qacc_warmstart[:] = 0.0
    offset = 0
    for robot in env.robots:
        for arm in robot.arms:
            gripper = robot.gripper.get(arm) if isinstance(robot.gripper, dict) else None
            split = robot._action_split_indexes.get(robot.get_gripper_name(arm))
            if gripper is None or split is None or not hasattr(gripper, "current_action"):
                continue
            lo, hi = split
            gripper.current_action = np.zeros(gripper.dof)
            for a in actions_before[:, offset + lo : offset + hi]:
                gripper.format_action(a)
        offset += robot.action_dim


def _structure(model: Any) -> bytes:
    """What must be equal for robosuite's cached ids to stay valid: sizes and every name."""
    sizes = (model.nq, model.nv, model.nu, model.nbody, model.njnt, model.ngeom, model.nsite, model.nmesh,
             model.nmat, model.ncam, model.nsensor, model.neq, model.ntendon)
    return repr(sizes).encode() + bytes(model.names)


# --- process-pool entry points (one Replayer per worker process, built on first use) ---

_WORKER: dict[str, Replayer] = {}


def replay_in_worker(key: str, env_args: dict[str, Any], task: str, signals: frozenset[str], fidelity: bool,
                     ep: EpisodeInput) -> EpisodeSignals:
    try:
        replayer = _WORKER.get(key)
        if replayer is None:
            replayer = _WORKER[key] = Replayer(env_args, task, signals, fidelity=fidelity)
        return replayer.replay(ep)
    except DtdataError as exc:
        raise type(exc)(exc.message, file=exc.file, episode=ep.episode, field=exc.field) from exc
