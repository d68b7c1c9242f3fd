"""Scene frames of recorded episodes: each episode's model XML loaded, its states set, rendered offscreen.

MuJoCo renders through EGL on the CPU (~50 ms a frame at 84 or 128 px, plus ~1 s to load each episode's
model and ~2 s to build the env), so only every K-th state may be rendered. Frames are
upright (`render_frame` flips MuJoCo's bottom-up rows). One env per source's env_args, reused across episodes.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.errors import SimulationError, StoreError
from dtdata.io.store import Store
from dtdata.progress import Progress
from dtdata.sim import env as E
from dtdata.viz import episodes as V

log = logging.getLogger(__name__)



@dataclass(frozen=True)
class Frames:
    key: str
    steps: np.ndarray  # [F] int64: the steps rendered
    frames: np.ndarray  # [F, H, W, 3] uint8, upright


def render_steps(length: int, every: int) -> np.ndarray:
    """0, K, 2K, ... below `length`."""
    return np.arange(0, length, every, dtype=np.int64)


def render_episodes(store: Store, task: str, rows: Sequence[dict[str, Any]], *, every: int, size: int,
                    camera: str, progress: Progress | None = None) -> Iterator[Frames]:
    """Frames of each episode (rows of the episodes table), one episode at a time."""

    ids = [int(r[S.EPISODE]) for r in rows]
    states = V.split_by_episode(store.read_steps(task, [S.STATE], episodes=ids), [S.STATE])
    envs: dict[str, Any] = {}
    total = sum(len(render_steps(int(r["length"]), every)) for r in rows)
    done = 0
    for row in rows:
        source = row["source"]
        if source not in envs:
            envs[source] = _make_env(store, task, source, size, camera)
        env = envs[source]
        E.restore_model(env, store.model_xml(task, row["model_sha256"]))
        ep_states = states[int(row[S.EPISODE])][S.STATE]
        steps = render_steps(len(ep_states), every)
        frames = np.empty((len(steps), size, size, 3), dtype=np.uint8)
        for i, t in enumerate(steps):
            E.set_state(env, ep_states[t])
            frames[i] = E.render_frame(env, camera, size)
            done += 1
            if progress:
                progress("render", done, total)
        yield Frames(f"ep{row[S.EPISODE]}", steps, frames)
    for env in envs.values():
        env.close()


def _make_env(store: Store, task: str, source: str, size: int, camera: str) -> Any:
    try:
        env_args = store.meta(task).env_args(source)
    except KeyError:
        raise StoreError(f"has no env_args for source {source!r}", file=store.path, field="env_args") from None
    try:
        return E.make_env(env_args, render=True, camera=camera, image_size=size)
    except SimulationError:
        raise
    except Exception as exc:  # robosuite raises plain errors for unknown cameras and missing GL
        raise SimulationError(f"cannot render camera {camera!r} ({exc})", field="--camera") from exc
