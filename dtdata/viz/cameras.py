"""Camera observations recorded in a store, logged as encoded frames on the `step` timeline.

robomimic's image layout: obs `<camera>_image`, uint8 [H, W, 3] (84×84 in its released image files). Each camera
gets one 2D view, in which every shown episode is a tile outlined in the episode's colour (its label on hover),
so scrubbing the timeline plays all episodes side by side against their rewards and returns-to-go.

Which way up: robomimic's image files are written by dataset_states_to_obs.py through its EnvRobosuite, whose
`get_observation` flips every rgb observation (`di[k][::-1]`), because robosuite 1.5 renders bottom-up by
default (`macros.IMAGE_CONVENTION = "opengl"`: its camera sensor returns `img[::1]`, MuJoCo's rows from the
bottom). Stored frames are therefore upright, row 0 the top of the picture, and are shown as stored. (A file
written with robosuite's macro set to "opencv" would be flipped twice; nothing in a file records the macro.)

Frames are read a bounded batch of episodes at a time and JPEG-encoded once (4:4:4 chroma: the frames are
small, and colour edges are what one looks at): ~2 kB an 84×84 frame instead of 21 kB of raw RGB.
"""

from __future__ import annotations

import io
import logging
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.errors import StoreError
from dtdata.io.store import Store
from dtdata.progress import Progress
from dtdata.viz import episodes as V
from dtdata.viz import log as L

log = logging.getLogger(__name__)

OBS_PREFIX = "obs/"
IMAGE_SUFFIX = "_image"
BATCH_BYTES = 64 << 20  # decoded frames held at once: episodes are read in batches of about this size
JPEG_QUALITY = 90
MEDIA_TYPE = "image/jpeg"


@dataclass(frozen=True)
class Camera:
    name: str  # robosuite camera name, e.g. agentview
    column: str  # steps column, e.g. obs.agentview_image
    shape: tuple[int, int, int]  # H, W, C per frame (C 3: RGB, 1: grey)

    @property
    def frame_bytes(self) -> int:
        return int(np.prod(self.shape))


@dataclass(frozen=True)
class Logged:
    cameras: list[str]
    frames: int  # over all cameras
    encoded_bytes: int  # JPEG bytes of those frames
    seconds: float


def recorded_cameras(store: Store, task: str) -> list[Camera]:
    """The task's image observations: obs `<camera>_image` of uint8 [H, W, 3] (or [H, W, 1]), by name."""
    out = []
    for spec in store.column_specs(task).values():
        ds = spec.dataset
        if not (ds.startswith(OBS_PREFIX) and ds.endswith(IMAGE_SUFFIX)):
            continue
        if np.dtype(spec.dtype) != np.uint8 or len(spec.shape) != 3 or spec.shape[2] not in (1, 3):
            log.info("%s is %s%s, not uint8 frames [H, W, 3]: not shown", ds, spec.dtype, list(spec.shape))
            continue
        h, w, c = spec.shape
        out.append(Camera(ds[len(OBS_PREFIX):-len(IMAGE_SUFFIX)], spec.column, (h, w, c)))
    return sorted(out, key=lambda c: c.name)


def choose_cameras(cameras: Sequence[Camera], asked: Sequence[str] | None, *, file: Any) -> list[Camera]:
    """All recorded cameras (`asked` None), none (empty), or the named ones (`agentview` or `agentview_image`)."""
    if asked is None:
        return list(cameras)
    by_name = {c.name: c for c in cameras}
    chosen = []
    for name in dict.fromkeys(asked):
        camera = by_name.get(name.removesuffix(IMAGE_SUFFIX))
        if camera is None:
            have = ", ".join(by_name) or "none"
            raise StoreError(f"has no recorded camera {name!r} (recorded: {have})", file=file, field="--cameras")
        chosen.append(camera)
    return chosen


def batches(lengths: Sequence[tuple[int, int]], step_bytes: int, budget: int) -> Iterator[list[int]]:
    """Episode ids, (episode, length) in order, grouped so a group's frames stay within `budget` bytes
    (a longer episode goes alone)."""
    batch: list[int] = []
    size = 0
    for episode, length in lengths:
        n = length * step_bytes
        if batch and size + n > budget:
            yield batch
            batch, size = [], 0
        batch.append(episode)
        size += n
    if batch:
        yield batch


def iter_frames(store: Store, task: str, lengths: Sequence[tuple[int, int]], cameras: Sequence[Camera], *,
                budget: int = BATCH_BYTES) -> Iterator[tuple[int, np.ndarray, dict[str, np.ndarray]]]:
    """(episode, steps [N] int64, camera -> frames [N, H, W, C] uint8) per episode, in order, read a batch at a
    time through `Store.read_steps`."""
    columns = [c.column for c in cameras]
    for ids in batches(lengths, sum(c.frame_bytes for c in cameras), budget):
        steps = V.split_by_episode(store.read_steps(task, columns, episodes=ids), columns)
        for episode in ids:
            cols = steps.get(episode)
            if cols is None:
                raise StoreError("has no steps", file=store.path / task, episode=episode, field=S.STEP)
            frames = {c.name: np.asarray(cols[c.column]).reshape(-1, *c.shape) for c in cameras}
            yield episode, cols[S.STEP].astype(np.int64), frames


def encode_jpeg(frames: np.ndarray, quality: int = JPEG_QUALITY) -> list[bytes]:
    """Frames [N, H, W, C] uint8 -> one JPEG each."""
    from PIL import Image

    out = []
    for frame in frames:
        image = Image.fromarray(np.ascontiguousarray(frame[..., 0] if frame.shape[-1] == 1 else frame))
        buf = io.BytesIO()
        image.save(buf, format="JPEG", quality=quality, subsampling=0)
        out.append(buf.getvalue())
    return out


def tile_origins(n: int, height: int, width: int) -> np.ndarray:
    """Top-left corners [n, 2] (x, y pixels) of n tiles in a near-square grid, row by row, room for labels."""
    cols = max(1, math.ceil(math.sqrt(n)))
    i = np.arange(n)
    return np.stack([(i % cols) * (width + width // 8), (i // cols) * (height + height // 4)], axis=1).astype(
        np.float32)


def log_recorded(rec: Any, store: Store, task: str, views: Sequence[V.EpisodeView], cameras: Sequence[Camera], *,
                 quality: int = JPEG_QUALITY, budget: int = BATCH_BYTES,
                 progress: Progress | None = None) -> Logged:
    """Every frame of `cameras` for the episodes of `views`, each episode a tile of its camera's view."""

    t0 = time.perf_counter()
    for camera in cameras:
        corners = tile_origins(len(views), camera.shape[0], camera.shape[1])
        for view, corner in zip(views, corners, strict=True):
            L.log_camera_tile(rec, camera.name, view, corner, camera.shape[:2], MEDIA_TYPE)
    keys = {v.episode: v.key for v in views}
    frames = nbytes = 0
    lengths = [(v.episode, len(v.steps)) for v in views]
    for done, (episode, steps, got) in enumerate(iter_frames(store, task, lengths, cameras, budget=budget), 1):
        for camera in cameras:
            blobs = encode_jpeg(got[camera.name], quality)
            L.log_encoded_frames(rec, V.obs_frame_path(camera.name, keys[episode]), steps, blobs)
            frames += len(blobs)
            nbytes += sum(len(b) for b in blobs)
        if progress:
            progress("cameras", done, len(views))
    seconds = time.perf_counter() - t0
    log.info("logged %d recorded frames (%.1f MB as JPEG) in %.1f s", frames, nbytes / 1e6, seconds)
    return Logged([c.name for c in cameras], frames, nbytes, seconds)
