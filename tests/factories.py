"""Tiny hand-built robomimic files for edge cases: real HDF5 through dtdata's own writer, random contents."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from dtdata.io import robomimic as rm

LIFT_ENV_ARGS = {
    "env_name": "Lift",
    "env_version": "1.5.2",
    "type": 1,
    "env_kwargs": {"robots": ["Panda"], "control_freq": 20, "reward_shaping": False, "ignore_done": True},
}
OBS_WIDTHS = {"object": 10, "robot0_eef_pos": 3, "robot0_eef_quat": 4, "robot0_gripper_qpos": 2}


def make_demo(rng: np.random.Generator, name: str, n: int, *, next_obs: bool = True, obs: bool = True,
              image: bool = False, extras: bool = False) -> rm.Demo:
    ds: dict[str, np.ndarray] = {
        "actions": rng.uniform(-1, 1, (n, 7)),
        "states": rng.normal(size=(n, 32)),
        "rewards": (np.arange(n) >= n - 2).astype(np.float64),
        "dones": (np.arange(n) == n - 1).astype(np.int64),
    }
    if obs:
        for key, w in OBS_WIDTHS.items():
            ds[f"obs/{key}"] = rng.normal(size=(n, w))
            if next_obs:
                ds[f"next_obs/{key}"] = rng.normal(size=(n, w))
        ds["obs/robot0_eef_quat_site"] = rng.normal(size=(n, 4)).astype(np.float32)
    if image:
        ds["obs/agentview_image"] = rng.integers(0, 256, (n, 8, 8, 3), dtype=np.uint8)
    if extras:
        ds["actions_abs"] = rng.normal(size=(n, 7))
        ds["action_dict/abs_pos"] = rng.normal(size=(n, 3))
        ds["action_dict/gripper"] = rng.normal(size=(n, 1))
    attrs = {"num_samples": n, "model_file": f"<mujoco model='{name}'/>"}
    return rm.Demo(name=name, attrs=attrs, datasets=ds)


def make_file(path: Path, n_demos: int = 4, *, seed: int = 0, lengths: list[int] | None = None,
              env_args: dict | None = None, masks: dict[str, list[str]] | None = None, ep_meta: bool = False,
              **demo_kw) -> Path:
    rng = np.random.default_rng(seed)
    lengths = lengths or [int(rng.integers(5, 12)) for _ in range(n_demos)]
    demos = [make_demo(rng, f"demo_{i}", n, **demo_kw) for i, n in enumerate(lengths)]
    if ep_meta:
        for d in demos:
            d.attrs["ep_meta"] = json.dumps({"lang": "lift the cube", "layout": 3})
    names = [d.name for d in demos]
    if masks is None:
        masks = {"train": names[:-1], "valid": names[-1:]}
    meta = rm.FileMeta(
        root_attrs={},
        data_attrs={"total": int(sum(lengths)), "env_args": json.dumps(env_args or LIFT_ENV_ARGS)},
        masks={k: rm.make_mask(v) for k, v in masks.items()},
        demo_names=names,
    )
    return rm.write_file(path, meta, demos)


CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")


def camera_frames(n: int, size: int = 84, *, seed: int = 0) -> np.ndarray:
    """Synthetic uint8 (n, size, size, 3) camera frames: a fixed scene that shifts and flickers step by step."""
    rng = np.random.default_rng(seed)
    scene = rng.integers(0, 256, (size, 2 * size, 3), dtype=np.uint8)
    shift = np.arange(n) % size
    frames = np.stack([scene[:, s : s + size] for s in shift])
    return frames ^ rng.integers(0, 4, frames.shape, dtype=np.uint8)  # a little per-pixel noise


def add_cameras(src: Path, dst: Path, size: int = 84, cameras: tuple[str, ...] = CAMERAS) -> Path:
    """A copy of a robomimic file with camera frames added to every demo's obs and next_obs."""
    import shutil

    import h5py

    shutil.copyfile(src, dst)
    with h5py.File(dst, "r+") as h5:
        for i, name in enumerate(sorted(h5["data"], key=rm.demo_sort_key)):
            demo = h5["data"][name]
            n = demo["actions"].shape[0]
            for j, cam in enumerate(cameras):
                frames = camera_frames(n + 1, size, seed=1000 * i + j)
                if "obs" in demo:
                    demo["obs"].create_dataset(cam, data=frames[:-1])
                if "next_obs" in demo:
                    demo["next_obs"].create_dataset(cam, data=frames[1:])
    return dst
