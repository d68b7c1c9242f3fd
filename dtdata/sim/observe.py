"""Recorded states -> robomimic observations (low-dim keys and camera frames), as dataset_states_to_obs.py makes them.

Two semantics (sim.env OBS_MODES). `robomimic`: what robomimic's extraction records: from freshly reset sim
data (zero ctrl) with the observation cache a model load leaves, each state is set, forwarded and read in one
pass (Can's object-to-eef sensors lag one state). `fresh`: two forced passes, every entry describes its state.

Frames are MuJoCo's offscreen renders flipped to robomimic's orientation (`ORIENTATION`: row 0 is the top of
the picture; robosuite 1.5 renders bottom-up and robomimic's EnvRobosuite flips every rgb observation), uint8
[H, W, 3]. One renderer per worker process: the env is built once and later episodes whose models differ only
in numbers are patched into the live model (sim/models.py), which keeps the simulator and its GL context.

next_obs[t] is obs[t+1]; the last one is the observation of the true s_N, stepped from states[N-1] with the
controllers restored (as relabel does; robomimic's own last next_obs comes from a stale controller).
"""

from __future__ import annotations

import ctypes.util
import logging
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtdata.errors import DtdataError, SimulationError
from dtdata.sim import env as E
from dtdata.sim import workers
from dtdata.sim.models import ModelPatcher

log = logging.getLogger(__name__)

ORIENTATION = "top-down"  # row 0 of a stored frame is the top of the picture (robomimic's [::-1] of MuJoCo's rows)
IMAGE_SUFFIX = "_image"


@dataclass(frozen=True)
class ObsRequest:
    """What to extract. `keys` None: every low-dim key robomimic records; () none."""

    keys: tuple[str, ...] | None = None
    cameras: tuple[str, ...] = ()
    size: int = 84
    mode: str = "robomimic"
    next_obs: bool = False


@dataclass(frozen=True)
class EpisodeStates:
    episode: int
    model_xml: str
    states: np.ndarray  # [N, 1+nq+nv] float64
    actions: np.ndarray  # [N, A]


@dataclass
class EpisodeObs:
    episode: int
    obs: dict[str, np.ndarray]  # observation key (robomimic's, e.g. agentview_image) -> [N, ...]
    next_obs: dict[str, np.ndarray] = field(default_factory=dict)
    blank: list[tuple[str, str, int]] = field(default_factory=list)  # (group, key, step): all pixels equal


def render_backend() -> str:
    """The OpenGL platform MuJoCo renders through: MUJOCO_GL if set, else EGL, else OSMesa where only it exists.

    Must run before robosuite is imported (it reads MUJOCO_GL then, and sets it to egl when unset).
    """
    chosen = os.environ.get("MUJOCO_GL")
    if chosen:
        return chosen
    if ctypes.util.find_library("EGL") is None and ctypes.util.find_library("OSMesa") is not None:
        os.environ["MUJOCO_GL"] = "osmesa"
        os.environ.setdefault("PYOPENGL_PLATFORM", "osmesa")
        return "osmesa"
    return "egl"


def low_dim_keys(env: Any) -> list[str]:
    """The low-dim keys robomimic's extraction records for this env, in its order."""
    return list(E.observe(env, "fresh"))


class Observer:
    """One robosuite env (with an offscreen renderer when cameras are asked for), reused across episodes."""

    def __init__(self, env_args: dict[str, Any], request: ObsRequest, *, render: bool = True) -> None:
        """`render` False builds no renderer: enough to check the request's keys and camera names."""
        self.request = request
        self.backend = render_backend() if request.cameras and render else None
        E.check_obs_mode(request.mode)
        try:
            self.env = E.make_env(env_args, render=bool(request.cameras) and render,
                                  camera=request.cameras[0] if request.cameras else "agentview",
                                  image_size=request.size)
        except DtdataError:
            raise
        except Exception as exc:  # EGL/OSMesa failures surface as plain errors from robosuite's GL contexts
            raise SimulationError(f"cannot build a rendering env through {self.backend} ({exc}); set MUJOCO_GL="
                                  "osmesa (needs libosmesa6) or egl", field="--cameras") from exc
        self._patcher: ModelPatcher | None = None
        self._check_request()

    def _check_request(self) -> None:
        known = low_dim_keys(self.env)
        for key in self.request.keys or ():
            if key not in known:
                raise SimulationError(f"no low-dim observation {key!r} (known: {', '.join(known)})", field="--keys")
        self.keys = list(self.request.keys) if self.request.keys is not None else known
        model = self.env.sim.model
        cams = [model.camera_id2name(i) for i in range(model.ncam)]
        for cam in self.request.cameras:
            if cam not in cams:
                raise SimulationError(f"no camera {cam!r} (known: {', '.join(cams)})", field="--cameras")

    # --- model loading --------------------------------------------------------------------------------

    def load_model(self, xml: str) -> None:
        """A recorded model into the env: patched in place when only numbers differ (the renderer stays)."""
        self._patcher, _ = E.load_recorded_model(self.env, xml, self._patcher)

    # --- per episode ----------------------------------------------------------------------------------

    def observe(self, ep: EpisodeStates) -> EpisodeObs:
        self.load_model(ep.model_xml)
        width = E.state_width(self.env)
        if ep.states.ndim != 2 or ep.states.shape[1] != width:
            raise SimulationError(f"state width {ep.states.shape[-1]} does not fit the model (1 + nq + nv = "
                                  f"{width})", episode=ep.episode, field="states")
        mode = self.request.mode
        self.env.sim.data.ctrl[:] = 0.0
        if mode == "robomimic":
            E.prime_observations(self.env)  # robomimic's first read sees the cache a model load leaves
        rows = [self._read(state, mode) for state in ep.states]
        out = EpisodeObs(ep.episode, _stack(rows))
        if self.request.next_obs:
            final = self._final(ep, mode)
            out.next_obs = {k: np.concatenate([v[1:], final[k][None]]) for k, v in out.obs.items()}
        out.blank = [(group, key, t) for group, obs in (("obs", out.obs), ("next_obs", out.next_obs))
                     for key, frames in obs.items() if key.endswith(IMAGE_SUFFIX)
                     for t in blank_frames(frames)]
        return out

    def _read(self, state: np.ndarray, mode: str) -> dict[str, np.ndarray]:
        E.set_state(self.env, state)
        low = E.observe(self.env, mode) if self.keys else {}
        row = {k: low[k] for k in self.keys}
        for cam in self.request.cameras:
            row[cam + IMAGE_SUFFIX] = E.render_frame(self.env, cam, self.request.size)
        return row

    def _final(self, ep: EpisodeStates, mode: str) -> dict[str, np.ndarray]:
        """The observation of s_N: stepped with the controllers restored, read as extraction reads a state
        (zero ctrl, zero warm start, the observation cache the read of states[N-1] left)."""
        data = self.env.sim.data
        cache = E.observation_cache(self.env)
        data.qacc_warmstart[:] = 0.0
        final = E.step_to_next_state(self.env, ep.states[-1], ep.actions[-1], initial_state=ep.states[0],
                                     previous_actions=ep.actions[:-1])
        E.restore_observation_cache(self.env, cache)
        data.ctrl[:] = 0.0
        data.qacc_warmstart[:] = 0.0
        return self._read(final, mode)


def blank_frames(frames: np.ndarray) -> list[int]:
    """Steps whose frame [H, W, C] has every pixel value equal (a black or empty render)."""
    flat = frames.reshape(frames.shape[0], -1)
    return np.flatnonzero((flat == flat[:, :1]).all(axis=1)).tolist()


def _stack(rows: list[dict[str, np.ndarray]]) -> dict[str, np.ndarray]:
    return {k: np.stack([r[k] for r in rows]) for k in rows[0]} if rows else {}


# --- process-pool entry points (one Observer per worker process and env_args, built on first use) ---


def prewarm(env_args: dict[str, Any], request: ObsRequest) -> Observer:
    """The Observer observe_in_worker will use, built in this process (a forked worker inherits it)."""
    return workers.get("observe", [env_args, request.__dict__], lambda: Observer(env_args, request),
                       close=lambda o: o.env.close())


def observe_in_worker(request: ObsRequest, item: tuple[dict[str, Any], EpisodeStates]) -> EpisodeObs:
    env_args, ep = item
    try:
        return prewarm(env_args, request).observe(ep)
    except DtdataError as exc:
        raise type(exc)(exc.message, file=exc.file, episode=ep.episode, field=exc.field) from exc
