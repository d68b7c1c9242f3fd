"""Image files in robomimic's layout for tests: real demos with synthetic uint8 camera observations added.

Each frame is [H, W, 3]: the top half one colour and the bottom half another (per camera), so that a frame shown
upside down is plain, and a square in the top half whose grey level changes by 37 a step (and by 11 an
episode), so that a frame shown at the wrong step or under the wrong episode is plain too.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from dtdata.io import robomimic as rm

CAMERAS = ("agentview", "robot0_eye_in_hand")
TOP = {"agentview": (200, 40, 40), "robot0_eye_in_hand": (40, 200, 40)}
BOTTOM = {"agentview": (40, 40, 200), "robot0_eye_in_hand": (220, 220, 220)}


def synthetic_frames(n: int, camera: str, episode: int, size: int = 84) -> np.ndarray:
    """[n, size, size, 3] uint8: top half TOP[camera], bottom half BOTTOM[camera], a step-coded grey square on top."""
    frames = np.empty((n, size, size, 3), dtype=np.uint8)
    half = size // 2
    frames[:, :half] = TOP[camera]
    frames[:, half:] = BOTTOM[camera]
    lo, hi = size // 8, size // 8 + size // 4
    grey = (37 * np.arange(n) + 11 * episode) % 256
    frames[:, lo:hi, lo:hi] = grey[:, None, None, None].astype(np.uint8)
    return frames


def step_grey(frame: np.ndarray) -> float:
    """The mean grey level of the step-coded square of one frame [H, W, 3] (its inner part: JPEG blurs edges)."""
    size = frame.shape[0]
    lo, hi = size // 8 + 2, size // 8 + size // 4 - 2
    return float(frame[lo:hi, lo:hi].mean())


def add_cameras(src: Path, dst: Path, *, cameras: tuple[str, ...] = CAMERAS, size: int = 84) -> Path:
    """A copy of robomimic file `src` with obs `<camera>_image` [N, size, size, 3] uint8 in every demo."""
    with rm.RobomimicReader(src) as reader:
        meta = reader.meta
        demos = []
        for i, demo in enumerate(reader.iter_demos()):
            for camera in cameras:
                demo.datasets[f"obs/{camera}_image"] = synthetic_frames(demo.length, camera, i, size)
            demos.append(demo)
    return rm.write_file(dst, meta, demos)


def recorded_frames(src: Path, demo: str, camera: str) -> np.ndarray:
    """The frames as a file holds them, [N, H, W, 3] uint8."""
    import h5py

    with h5py.File(src, "r") as h5:
        return h5[f"data/{demo}/obs/{camera}_image"][()]


def robomimic_image_file(src: Path, dst: Path, *, steps: int = 6, size: int = 84) -> tuple[Path, dict[str, np.ndarray]]:
    """The first demo of `src`, cut to `steps` states, with camera observations made as robomimic's
    dataset_states_to_obs.py makes them (its EnvRobosuite: reset_to each state, get_observation); also returns
    camera -> the raw MuJoCo renders [steps, size, size, 3] of the same states. Needs robomimic."""
    import robomimic.utils.env_utils as EnvUtils

    with rm.RobomimicReader(src) as reader:
        meta, demo = reader.meta, next(reader.iter_demos())
    env = EnvUtils.create_env_for_data_processing(env_meta=meta.env_args, camera_names=list(CAMERAS),
                                                  camera_height=size, camera_width=size, reward_shaping=False)
    states = demo.datasets["states"][:steps]
    env.reset_to({"model": demo.attrs["model_file"], "states": states[0]})
    images: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    raw: dict[str, list[np.ndarray]] = {c: [] for c in CAMERAS}
    for state in states:
        obs = env.reset_to({"states": state})
        for camera in CAMERAS:
            images[camera].append(obs[f"{camera}_image"])
            raw[camera].append(env.env.sim.render(camera_name=camera, width=size, height=size))
    demo.datasets = {k: v[:steps] for k, v in demo.datasets.items()}
    demo.datasets.update({f"obs/{c}_image": np.stack(images[c]) for c in CAMERAS})
    demo.attrs["num_samples"] = steps
    meta.demo_names = [demo.name]
    meta.masks = {}
    meta.data_attrs["total"] = steps
    return rm.write_file(dst, meta, [demo]), {c: np.stack(v) for c, v in raw.items()}
