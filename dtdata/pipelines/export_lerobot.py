"""`dtdata export --format lerobot`: chosen episodes of one task as a LeRobot v3.0 dataset, rewards, MuJoCo
states and episode quality kept.

Frames: `observation.state` (the chosen low-dim obs keys side by side), `observation.environment_state` (the
MuJoCo state), `action`, `next.reward` (a relabelled reward, or the recorded one), `next.done` (the episode's
last frame), `next.success` (when rewards were relabelled) and one `observation.images.<camera>` feature per
camera, upright as stored: an image feature (PNG, lossless), or with `video` a video feature (AV1 mp4 files
encoded as LeRobot encodes them, lossy; io/lerobot_video.py). Episodes carry dtdata's episode columns (source,
demo, success, return.*, percentile.*). Read a file's episodes a row group at a time; write into a staging
folder renamed into place.
"""

from __future__ import annotations

import logging
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.errors import ConfigError
from dtdata.io import lerobot as lr
from dtdata.io import lerobot_video
from dtdata.io.atomic import swap_dir
from dtdata.io.store import Store, column_to_numpy, episode_runs
from dtdata.quality import store as quality_store

log = logging.getLogger(__name__)

STATE, ENV_STATE, ACTION = "observation.state", "observation.environment_state", "action"
REWARD, DONE, SUCCESS = "next.reward", "next.done", "next.success"
IMAGE_PREFIX = "observation.images."
#: dtdata episode columns copied into LeRobot's episodes table (besides every return.* and percentile.*)
EPISODE_COLUMNS = ("source", "source_file", "demo", "success", "success_step")


@dataclass(frozen=True)
class LeRobotResult:
    path: Path
    task: str
    episodes: int
    frames: int
    reward: str
    state_keys: tuple[str, ...]
    cameras: tuple[str, ...]
    video: bool = False  # cameras written as video features


def run(config: Any) -> LeRobotResult:
    """Export per `config` (an ExportConfig with format "lerobot")."""
    store = Store.open(config.store)
    task = config.task or store.only_task()
    out = Path(config.out)
    if out.exists() and not config.force:
        raise ConfigError(f"{out} exists; pass --force to replace it")
    plan = _plan(store, task, config)
    staging = out.parent / f".{out.name}.staging-{uuid.uuid4().hex[:8]}"
    out.parent.mkdir(parents=True, exist_ok=True)
    try:
        staging.mkdir()
        frames = _write(store, task, plan, staging, config)
        swap_dir(staging, out)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return LeRobotResult(out, task, plan["episodes"].height, frames, plan["reward"], plan["state_keys"],
                         plan["cameras"], video=config.video)


def _plan(store: Store, task: str, config: Any) -> dict[str, Any]:
    """Everything checked before anything is written: episodes, columns, features."""
    meta = store.meta(task)
    schema = store.steps_schema(task)
    specs = store.column_specs(task)
    episodes = quality_store.chosen_episodes(
        store, task, select=config.select, where=config.where, source=config.source, file=config.file)
    keys = config.state_keys or tuple(k for k in S.DEFAULT_OBS_KEYS if f"obs.{k}" in schema.names)
    obs_keys = sorted(c.removeprefix("obs.") for c in schema.names if c.startswith("obs."))
    for key in keys:
        if f"obs.{key}" not in schema.names:
            raise ConfigError(f"--state-keys: obs key {key!r} is not in task {task!r} (obs keys: {', '.join(obs_keys)})")
        if S.is_heavy(specs[f"obs.{key}"].dtype, specs[f"obs.{key}"].shape):
            raise ConfigError(f"--state-keys: obs key {key!r} is a camera, not a low-dim key")
    if not keys:
        raise ConfigError(f"--state-keys: task {task!r} has none of the default keys; name some ({', '.join(obs_keys)})")
    if config.reward is None:
        reward_col = S.REWARD
    elif config.reward in meta.rewards:
        reward_col = S.reward_column(config.reward)
    else:
        have = ", ".join(meta.rewards) or "none; run `dtdata relabel` first"
        raise ConfigError(f"--reward: task {task!r} has no relabelled reward {config.reward!r} (relabelled: {have})")
    cameras = tuple(c for c, spec in specs.items() if c.startswith("obs.") and np.dtype(spec.dtype) == np.uint8
                    and len(spec.shape) == 3 and spec.shape[-1] in (1, 3))
    features = {STATE: lr.Feature("float32", (sum(_width(specs[f"obs.{k}"]) for k in keys),), _names(specs, keys))}
    if S.STATE in schema.names:
        features[ENV_STATE] = lr.Feature("float32", (_width(specs[S.STATE]),), None)
    features[ACTION] = lr.Feature("float32", (_width(specs[S.ACTION]),), None)
    features[REWARD] = lr.Feature("float32", (1,), None)
    features[DONE] = lr.Feature("bool", (1,), None)
    if S.SUCCESS in schema.names:
        features[SUCCESS] = lr.Feature("bool", (1,), None)
    if config.video:
        _check_video(task, cameras, specs)
    for col in cameras:
        features[IMAGE_PREFIX + _camera(col)] = lr.Feature("video" if config.video else "image",
                                                           tuple(specs[col].shape), ["height", "width", "channels"])
    return {"episodes": episodes, "state_keys": tuple(keys), "reward": config.reward or S.RECORDED,
            "reward_col": reward_col, "cameras": tuple(_camera(c) for c in cameras), "camera_cols": cameras,
            "features": features, "env_name": meta.env_name, "env_args": meta.env_args()}


def _check_video(task: str, cameras: tuple[str, ...], specs: dict[str, S.ColumnSpec]) -> None:
    """--video needs PyAV and cameras it can encode: RGB (LeRobot's videos are), even sizes (yuv420p)."""
    lerobot_video.require_av()
    if not cameras:
        raise ConfigError(f"--video: task {task!r} has no camera observations to encode (add some with "
                          "`dtdata obs STORE --cameras CAM,...`, or export without --video)")
    for col in cameras:
        height, width, channels = specs[col].shape
        if channels != 3 or height % 2 or width % 2:
            raise ConfigError(f"--video: camera {col!r} is {height}x{width}x{channels}; a video needs 3 channels "
                              "and an even height and width (export it without --video, as images)")


def _width(spec: S.ColumnSpec) -> int:
    return int(np.prod(spec.shape)) if spec.shape else 1


def _names(specs: dict[str, S.ColumnSpec], keys: tuple[str, ...]) -> list[str]:
    return [f"{k}_{i}" for k in keys for i in range(_width(specs[f"obs.{k}"]))]


def _camera(column: str) -> str:
    return column.removeprefix("obs.").removesuffix("_image")


def _write(store: Store, task: str, plan: dict[str, Any], root: Path, config: Any) -> int:
    features = plan["features"]
    env_args = plan["env_args"]
    robots = (env_args.get("env_kwargs") or {}).get("robots")
    robot_type = robots[0] if isinstance(robots, list) and robots else robots
    text = config.task_text or plan["env_name"]
    writer = lr.LeRobotWriter(root, features, fps=config.fps, robot_type=robot_type, tasks=[text])
    try:
        _write_episodes(store, task, plan, writer)
    except BaseException:
        writer.abort()
        raise
    writer.close()
    return writer.frames


def _write_episodes(store: Store, task: str, plan: dict[str, Any], writer: lr.LeRobotWriter) -> None:
    state_cols = [f"obs.{k}" for k in plan["state_keys"]]
    columns = [*state_cols, S.ACTION, plan["reward_col"], *plan["camera_cols"]]
    columns += [c for c in (S.STATE, S.SUCCESS) if c in store.steps_schema(task).names]
    chosen = plan["episodes"]
    rows = {r[S.EPISODE]: r for r in chosen.iter_rows(named=True)}
    extra_cols = [c for c in chosen.columns if c in EPISODE_COLUMNS or c.startswith((S.RETURN_PREFIX, S.PERCENTILE_PREFIX))]
    specs = store.column_specs(task)
    for entry in store.meta(task).files():
        ids = chosen.filter(chosen["source_file"] == entry.name)[S.EPISODE].to_list()
        if not ids:
            continue
        for table in store.iter_file_steps(entry, columns, episodes=ids):
            for lo, hi in episode_runs(table[S.EPISODE].to_numpy()):
                part = table.slice(lo, hi - lo)
                row = rows[int(part[S.EPISODE][0].as_py())]
                writer.add_episode(_frame_columns(part, plan, specs), 0,
                                   {"dtdata_episode": row[S.EPISODE], **{c: row[c] for c in extra_cols}})


def _frame_columns(part, plan: dict[str, Any], specs: dict[str, S.ColumnSpec]) -> dict[str, np.ndarray]:
    n = part.num_rows
    state = [column_to_numpy(part[f"obs.{k}"]).reshape(n, -1) for k in plan["state_keys"]]
    out = {STATE: np.concatenate(state, axis=1), ACTION: column_to_numpy(part[S.ACTION]).reshape(n, -1)}
    if ENV_STATE in plan["features"]:
        out[ENV_STATE] = column_to_numpy(part[S.STATE]).reshape(n, -1)
    out[REWARD] = column_to_numpy(part[plan["reward_col"]]).reshape(n)
    out[DONE] = np.arange(n) == n - 1
    if SUCCESS in plan["features"]:
        out[SUCCESS] = column_to_numpy(part[S.SUCCESS]).reshape(n).astype(bool)
    for col, cam in zip(plan["camera_cols"], plan["cameras"], strict=True):
        out[IMAGE_PREFIX + cam] = column_to_numpy(part[col], specs[col].shape)
    return out


