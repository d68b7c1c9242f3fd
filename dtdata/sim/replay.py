"""Recorded MuJoCo states -> per-transition signals (success, dense reward) and replay fidelity.

Time alignment (robomimic's): states[t] is the state before actions[t]; transition t's signals describe
s_{t+1} = states[t+1], and the unstored s_N comes from one env.step of actions[N-1] from states[N-1]. Every
signal is evaluated on a forwarded state (set_state + mj_forward), not taken from env.step, whose reward is
one physics substep stale.

Lean by design: the robosuite env is built once; a later episode whose model differs from the loaded one only
in numbers (robomimic Lift demos differ in cube size) gets it by patching the live model (sim/models.py)
instead of a full compile and env reset; only the observations that fidelity compares are computed.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtdata.errors import DtdataError, SimulationError
from dtdata.sim import env as E
from dtdata.sim.models import ModelPatcher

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
        self._patcher: ModelPatcher | None = None

    # --- model loading --------------------------------------------------------------------------------

    def load_model(self, xml: str) -> None:
        """Put a recorded model into the env: patched in place when only numbers differ, else loaded in full."""
        import mujoco

        # The patch compiles no mesh, so it needs no asset paths: the recorded XML is compared as it is.
        if self._patcher is not None and self._patcher.patch(xml):
            mujoco.mj_resetData(self._patcher.model, self.env.sim.data._data)
            return
        E.restore_model(self.env, xml)
        self._patcher = ModelPatcher(xml, self.env.sim.model._model)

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
        # a flattened state holds no controller state: rebuild it from the episode (E.restore_controllers), and
        # zero the solver warm start so the result does not depend on what the env replayed before
        self.env.sim.data.qacc_warmstart[:] = 0.0
        final = E.step_to_next_state(self.env, ep.states[n - 1], ep.actions[n - 1],
                                     initial_state=ep.states[0], previous_actions=ep.actions[: n - 1])
        E.set_state(self.env, final)
        self._signals_at(n - 1, success, dense)
        signals = {"success": success}
        if dense is not None:
            signals["dense"] = dense
        return EpisodeSignals(ep.episode, signals, self._fidelity(ep, success, obs_err))

    def _signals_at(self, t: int, success: np.ndarray, dense: np.ndarray | None) -> None:
        success[t], value = E.read_signals(self.env, dense=dense is not None)
        if dense is not None:
            dense[t] = value

    def _compare_obs(self, ep: EpisodeInput, k: int, err: dict[str, float]) -> None:
        now = observe_fidelity(self.env)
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


def observe_fidelity(env: Any) -> dict[str, np.ndarray]:
    """Only the observations fidelity compares (end-effector and object), for the current forwarded state.

    Object sensors read other sensors' values from the observation cache: the end-effector pose, and in
    PickPlace the object pose and an inactive gripper-frame pose, both registered after the sensors that read
    them. So eef sensors update first and object sensors twice, inactive ones included: one pass in
    robosuite's order left Can's object-to-eef values off by up to 0.87.
    """
    obs = env._observables
    pf = env.robots[0].robot_model.naming_prefix
    eef = [n for n in obs if n.startswith(pf) and "eef" in n]
    objects = [n for n, o in obs.items() if o.modality == "object"]
    for name in eef + objects + objects:  # objects twice: some read sensors registered after them
        obs[name].update(timestep=env.model_timestep, obs_cache=env._obs_cache, force=True)
    objects = [n for n in objects if obs[n].is_enabled() and obs[n].is_active()]
    out = {"robot0_eef_pos": np.array(obs[f"{pf}eef_pos"].obs)}
    if objects:
        out["object"] = np.concatenate([np.atleast_1d(np.array(obs[n].obs)) for n in objects])
    return out


# --- process-pool entry points (one Replayer per worker process, built on first use) ---

_WORKER: dict[str, Replayer] = {}


def _worker_key(task: str, env_args: dict[str, Any], signals: frozenset[str], fidelity: bool) -> str:
    import json

    return json.dumps([task, env_args, sorted(signals), fidelity], sort_keys=True, default=str)


def prewarm(task: str, env_args: dict[str, Any], signals: frozenset[str], fidelity: bool) -> None:
    """Build the Replayer replay_in_worker will use, in this process (forked workers inherit it)."""
    key = _worker_key(task, env_args, signals, fidelity)
    if key not in _WORKER:
        _WORKER[key] = Replayer(env_args, task, signals, fidelity=fidelity)


def replay_in_worker(task: str, signals: frozenset[str], fidelity: bool,
                     item: tuple[dict[str, Any], EpisodeInput]) -> EpisodeSignals:
    """One episode, in a worker that keeps one Replayer per env_args (sources of a task may differ)."""
    env_args, ep = item
    try:
        prewarm(task, env_args, signals, fidelity)
        return _WORKER[_worker_key(task, env_args, signals, fidelity)].replay(ep)
    except DtdataError as exc:
        raise type(exc)(exc.message, file=exc.file, episode=ep.episode, field=exc.field) from exc
