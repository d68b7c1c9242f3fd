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
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from dtdata.errors import DtdataError, SimulationError
from dtdata.sim import env as E
from dtdata.sim import fast_signals as FS
from dtdata.sim import workers
from dtdata.sim.models import ModelPatcher

log = logging.getLogger(__name__)

#: recorded observations checked against the replay, and the slices of `object` that are quaternions
#: (compared up to sign: q and -q are the same rotation)
FIDELITY_KEYS = ("robot0_eef_pos", "object")
OBJECT_QUATERNIONS = {"lift": [slice(3, 7)], "can": [slice(3, 7), slice(10, 14)]}
OBS_ERR = "obs_err."  # a fidelity row's per-key observation errors: `obs_err.<key>`
OBS_TOL = 1e-3  # recorded obs further than this from both semantics: the replay diverged from the recording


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
class Fidelity:
    """What replaying an episode found against its recording (None where nothing was checked).

    `obs_mode`: the observation semantics the recorded obs follow (`classify_obs`); `obs_err`: per obs key, the
    worst state's error against that mode; `obs_lag`: how far robomimic's single-pass reads stand from the
    state's own; `reward_mismatch` / `done_mismatch`: steps whose recorded reward / done disagree with the
    replayed success (the last step apart: `final_reward_mismatch`).
    """

    obs_mode: str | None = None
    obs_err: Mapping[str, float] = field(default_factory=dict)
    obs_lag: float | None = None
    reward_mismatch: int | None = None
    final_reward_mismatch: int | None = None
    done_mismatch: int | None = None

    @property
    def worst_obs_err(self) -> float:
        return max(self.obs_err.values(), default=0.0)

    def to_row(self) -> dict[str, Any]:
        """The record as the store's `fidelity.<check>` columns name it (`obs_err.<key>` per key), checked
        fields only."""
        row: dict[str, Any] = {} if self.obs_mode is None else {"obs_mode": self.obs_mode}
        row.update({f"{OBS_ERR}{k}": v for k, v in self.obs_err.items()})
        for name in ("obs_lag", "reward_mismatch", "final_reward_mismatch", "done_mismatch"):
            if getattr(self, name) is not None:
                row[name] = getattr(self, name)
        return row

    @classmethod
    def of_row(cls, row: Mapping[str, Any]) -> Fidelity:
        return cls(row.get("obs_mode"), {k.removeprefix(OBS_ERR): v for k, v in row.items() if k.startswith(OBS_ERR)},
                   row.get("obs_lag"), row.get("reward_mismatch"), row.get("final_reward_mismatch"),
                   row.get("done_mismatch"))


@dataclass(frozen=True)
class EpisodeSignals:
    episode: int
    signals: dict[str, np.ndarray]  # name -> [N]; "success" always
    fidelity: Fidelity


class Replayer:
    """One robosuite env, reused across episodes, computing the signals that the rewards need."""

    def __init__(self, env_args: dict[str, Any], task: str, signals: frozenset[str], *, fidelity: bool = True,
                 fast: bool = True):
        self.env = E.make_env(env_args)
        self.task = task
        self.signals = signals
        self.fidelity = fidelity
        self._patcher: ModelPatcher | None = None
        # signals from cached ids (sim/fast_signals.py) where the task has them, else robosuite's own
        self._fast_name = env_args.get("env_name") if fast else None
        self._fast: Any = None

    # --- model loading --------------------------------------------------------------------------------

    def load_model(self, xml: str) -> None:
        """Put a recorded model into the env: patched in place when only numbers differ, else loaded in full."""
        self._patcher, full = E.load_recorded_model(self.env, xml, self._patcher)
        if full:
            self._fast = FS.build(self.env, self._fast_name) if self._fast_name else None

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
        check = self.fidelity and bool(ep.recorded_obs)
        seen: dict[str, dict[str, list[np.ndarray]]] = {m: {k: [] for k in ep.recorded_obs} for m in E.OBS_MODES}
        if check:
            E.prime_observations(self.env)  # robomimic's first read sees the cache a model load leaves
            plan = E.fidelity_plan(self.env)
        observe = getattr(self._fast, "observe", None)  # the fast path's own, where it reads them as robosuite
        # kinematics and contacts are all that the fast path reads; robosuite's observables get a full forward,
        # unless the task's fidelity observables read only poses (FS.PickPlaceSignals.kinematic_observables)
        light = self._fast is not None and (not check or observe is not None
                                            or getattr(self._fast, "kinematic_observables", False))
        for k in range(n):
            if light:
                FS.light_forward(self.env, ep.states[k])
            else:
                E.set_state(self.env, ep.states[k])
            if check:
                for mode, now in (observe() if observe else E.observe_fidelity(self.env, plan)).items():
                    for key, values in seen[mode].items():
                        values.append(now[key])
            if k > 0:
                self._signals_at(k - 1, success, dense)
        obs_err = self._compare_obs(ep, seen) if check else None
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
        if self._fast is not None:
            success[t], value = self._fast(dense is not None)
        else:
            success[t], value = E.read_signals(self.env, dense=dense is not None)
        if dense is not None:
            dense[t] = value

    def _compare_obs(self, ep: EpisodeInput, seen: dict[str, dict[str, list[np.ndarray]]]
                     ) -> dict[str, dict[str, float]]:
        """Per mode and key, the worst state's largest difference between replayed and recorded values."""
        err: dict[str, dict[str, float]] = {}
        for mode, keys in seen.items():
            err[mode] = {}
            for key, values in keys.items():
                a = np.asarray(values, np.float64)
                b = np.asarray(ep.recorded_obs[key], np.float64)[: a.shape[0]]
                d = np.abs(a - b)
                if key == "object":
                    for sl in OBJECT_QUATERNIONS.get(self.task, []):
                        d[:, sl] = np.minimum(d[:, sl], np.abs(a[:, sl] + b[:, sl]))
                worst = d.reshape(d.shape[0], -1).max(axis=1)
                worst = worst[~np.isnan(worst)]  # a NaN state never raised the running maximum
                err[mode][key] = max(0.0, float(worst.max())) if worst.size else 0.0
        return err

    def _fidelity(self, ep: EpisodeInput, success: np.ndarray,
                  obs_err: dict[str, dict[str, float]] | None) -> Fidelity:
        out = classify_obs(obs_err) if obs_err is not None else Fidelity()
        last = success.shape[0] - 1
        if ep.recorded_reward is not None:
            wrong = (np.asarray(ep.recorded_reward) >= 1.0 - 1e-9) != success
            # robomimic's extraction steps the last action without bringing the controller up to date with the
            # restored state, so its last reward can disagree with the true s_N: counted apart, never flagged
            out = replace(out, reward_mismatch=int(np.count_nonzero(wrong[:last])),
                          final_reward_mismatch=int(wrong[last]))
        if ep.recorded_done is not None:
            done = np.asarray(ep.recorded_done).astype(bool)
            # any done is allowed on the last step (robomimic's done modes 1 and 2 mark it), otherwise only
            # on a success
            out = replace(out, done_mismatch=int(np.count_nonzero((done & ~success)[:last])))
        return out


def classify_obs(err: dict[str, dict[str, float]], tol: float = OBS_TOL) -> Fidelity:
    """Which semantics the recorded observations follow, and the error against it, from the per-mode errors.

    `obs_mode` is the mode (sim.env.OBS_MODES) with the smaller worst error, `robomimic` on a tie (on Lift
    the two coincide), or `diverged` when even that one is over `tol`; `obs_err.<key>` is the error against
    the closer mode; `obs_lag` is how far the recorded values stand from the current state's own when the
    file follows robomimic's single pass (on robomimic's Can files: its lagging object-to-eef reads, not a
    fault of the file), else 0.
    """
    worst = {m: max(e.values(), default=0.0) for m, e in err.items()}
    mode = min(("robomimic", "fresh"), key=lambda m: worst[m])
    return Fidelity(obs_mode=mode if worst[mode] <= tol else "diverged", obs_err=dict(err[mode]),
                    obs_lag=worst["fresh"] if mode == "robomimic" else 0.0)


# --- process-pool entry points (one Replayer per worker process and env_args, built on first use) ---


def prewarm(task: str, env_args: dict[str, Any], signals: frozenset[str], fidelity: bool) -> Replayer:
    """The Replayer replay_in_worker will use, built in this process (forked workers inherit it)."""
    return workers.get("replay", [task, env_args, sorted(signals), fidelity],
                       lambda: Replayer(env_args, task, signals, fidelity=fidelity), close=lambda r: r.env.close())


def replay_in_worker(task: str, signals: frozenset[str], fidelity: bool,
                     item: tuple[dict[str, Any], EpisodeInput]) -> EpisodeSignals:
    """One episode, in a worker that keeps one Replayer per env_args (sources of a task may differ)."""
    env_args, ep = item
    try:
        return prewarm(task, env_args, signals, fidelity).replay(ep)
    except DtdataError as exc:
        raise type(exc)(exc.message, file=exc.file, episode=ep.episode, field=exc.field) from exc
