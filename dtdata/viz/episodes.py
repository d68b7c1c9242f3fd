"""Store episodes as `EpisodeView`s: every array one episode shows, computed once, keyed by its signal.

A signal is a time series over the episode's steps, shown in one time-series view with every selected episode
overlaid: `reward/<kind>` (the recorded `reward` as `recorded`, each relabelled `reward.<name>`), `rtg/<kind>`
(its return-to-go, Σ_{t' >= t} r_t'), `success`, `action/<dim>`, `gripper` (finger opening), and for
evaluation rollouts `rtg_target` (the target return-to-go the policy was given against the one achieved).
Paths are the end-effector and object positions, [N, 3]. Recorded camera frames go under `/obs/<camera>/<ep>`
(`dtdata.viz.cameras`), scenes rendered from states under `/camera/<ep>`. Entity paths are defined here and
nowhere else.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import pyarrow as pa

from dtdata import schemas as S
from dtdata.errors import StoreError
from dtdata.io.store import Store, column_to_numpy, episode_runs

TIMELINE = "step"
SERIES = "/series"
WORLD = "/world"
CAMERA = "/camera"  # scenes rendered from the recorded states (--render)
OBS = "/obs"  # camera observations as recorded in the store
META = "/meta"
TRAIN = "/train"

ACTION_NAMES = ("dx", "dy", "dz", "dax", "day", "daz", "gripper")
EEF_COLUMN = "obs.robot0_eef_pos"
OBJECT_COLUMN = "obs.object"  # its first three values are the object's position (Lift: the cube)
GRIPPER_COLUMN = "obs.robot0_gripper_qpos"
RTG_COLUMN = "rtg"  # evaluation rollouts: the return-to-go the policy was given
RTG_TARGET = "rtg_target"
SUCCESS = "success"

#: colour of each source when no percentile is there to colour by
SOURCE_COLORS = {"ph": (31, 119, 180), "mh": (255, 127, 14), "mg": (148, 103, 189), "eval": (23, 190, 207)}
OTHER_COLOR = (127, 127, 127)
# ColorBrewer RdYlGn, low (red) to high (green)
_RDYLGN = np.array([(165, 0, 38), (215, 48, 39), (244, 109, 67), (253, 174, 97), (254, 224, 139),
                    (217, 239, 139), (166, 217, 106), (102, 189, 99), (26, 152, 80), (0, 104, 55)], dtype=np.float64)


@dataclass(frozen=True)
class EpisodeView:
    """One episode, ready to log. Arrays are [N, ...] over its steps."""

    key: str  # entity name, `ep<id>`
    episode: int
    label: str  # legend name
    color: tuple[int, int, int]
    meta: dict[str, Any]  # what the episode's text document lists
    steps: np.ndarray  # [N] int64
    series: dict[str, np.ndarray] = field(default_factory=dict)  # signal -> [N] or [N, k]
    paths: dict[str, np.ndarray] = field(default_factory=dict)  # "eef" / "object" -> [N, 3]


def series_path(signal: str, key: str) -> str:
    return f"{SERIES}/{signal}/{key}"


def world_path(key: str, name: str) -> str:
    return f"{WORLD}/{key}/{name}"


def camera_path(key: str) -> str:
    return f"{CAMERA}/{key}"


def obs_camera_path(camera: str) -> str:
    """The recorded frames of one camera, every episode a tile under it."""
    return f"{OBS}/{camera}"


def obs_frame_path(camera: str, key: str) -> str:
    return f"{OBS}/{camera}/{key}"


def obs_label_path(camera: str, key: str) -> str:
    """The outline and label of an episode's tile; a child, so it moves with the tile."""
    return f"{OBS}/{camera}/{key}/label"


def meta_path(key: str) -> str:
    return f"{META}/{key}"


def reward_kinds(store: Store, task: str) -> list[str]:
    """`recorded` if the steps hold a recorded reward, then every relabelled reward, in manifest order."""
    meta = store.meta(task)
    return ([S.RECORDED] if meta.has_column(S.REWARD) else []) + list(meta.rewards)


def signal_name(kind: str) -> str:
    """`semi-sparse` -> `semi_sparse`: entity path parts keep to letters, digits and underscores."""
    return kind.replace("-", "_").replace(".", "_")


def return_to_go(rewards: np.ndarray) -> np.ndarray:
    """R_t = Σ_{t' >= t} r_t' of one episode, [N] float64."""
    r = np.asarray(rewards, dtype=np.float64)
    return np.cumsum(r[::-1])[::-1].copy()


def percentile_color(percentile: float | None) -> tuple[int, int, int] | None:
    """Red (0) → yellow (50) → green (100); None for a missing percentile."""
    if percentile is None or not math.isfinite(percentile):
        return None
    x = min(max(percentile / 100.0, 0.0), 1.0) * (len(_RDYLGN) - 1)
    lo = int(math.floor(x))
    hi = min(lo + 1, len(_RDYLGN) - 1)
    rgb = _RDYLGN[lo] + (x - lo) * (_RDYLGN[hi] - _RDYLGN[lo])
    return (int(round(rgb[0])), int(round(rgb[1])), int(round(rgb[2])))


def episode_color(row: dict[str, Any], color_by: str | None) -> tuple[int, int, int]:
    if color_by is not None:
        color = percentile_color(row.get(color_by))
        if color is not None:
            return color
    return SOURCE_COLORS.get(row.get("source", ""), OTHER_COLOR)


def split_by_episode(table: pa.Table, columns: Sequence[str]) -> dict[int, dict[str, np.ndarray]]:
    """Steps (any order) -> episode id -> column -> its array in step order."""
    table = table.sort_by([(S.EPISODE, "ascending"), (S.STEP, "ascending")])
    ids = table.column(S.EPISODE).to_numpy()
    arrays = {c: column_to_numpy(table.column(c)) for c in [S.STEP, *columns]}
    return {int(ids[lo]): {c: a[lo:hi] for c, a in arrays.items()} for lo, hi in episode_runs(ids)}


def step_columns(store: Store, task: str, kinds: Sequence[str]) -> list[str]:
    """The steps columns the views read, those of them the task has."""
    have = set(store.steps_schema(task).names)
    wanted = [S.steps_reward_column(k) for k in kinds] + [S.SUCCESS, S.ACTION, EEF_COLUMN, OBJECT_COLUMN, GRIPPER_COLUMN,
                                                  RTG_COLUMN]
    return [c for c in dict.fromkeys(wanted) if c in have]


def episode_series(cols: dict[str, np.ndarray], kinds: Sequence[str], trained: str | None) -> dict[str, np.ndarray]:
    """Every signal of one episode; `trained` names the reward a rollout's target return-to-go counts down."""
    out: dict[str, np.ndarray] = {}
    for kind in kinds:
        if S.steps_reward_column(kind) in cols:
            r = np.asarray(cols[S.steps_reward_column(kind)], dtype=np.float64)
            out[f"reward/{signal_name(kind)}"] = r
            out[f"rtg/{signal_name(kind)}"] = return_to_go(r)
    if S.SUCCESS in cols:
        out[SUCCESS] = np.asarray(cols[S.SUCCESS], dtype=np.float64)
    if S.ACTION in cols:
        actions = np.asarray(cols[S.ACTION], dtype=np.float64).reshape(len(cols[S.STEP]), -1)
        for i in range(actions.shape[1]):
            name = ACTION_NAMES[i] if actions.shape[1] == len(ACTION_NAMES) else f"a{i}"
            out[f"action/{name}"] = actions[:, i]
    if GRIPPER_COLUMN in cols:
        q = np.asarray(cols[GRIPPER_COLUMN], dtype=np.float64)
        out["gripper"] = q[:, 0] - q[:, 1] if q.shape[1] >= 2 else q[:, 0]  # Panda fingers move symmetrically
    if RTG_COLUMN in cols and trained is not None and S.steps_reward_column(trained) in cols:
        achieved = return_to_go(cols[S.steps_reward_column(trained)])
        out[RTG_TARGET] = np.stack([np.asarray(cols[RTG_COLUMN], np.float64), achieved], axis=1)
    return out


def episode_paths(cols: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    out: dict[str, np.ndarray] = {}
    if EEF_COLUMN in cols:
        out["eef"] = np.asarray(cols[EEF_COLUMN], dtype=np.float32)[:, :3]
    if OBJECT_COLUMN in cols and np.asarray(cols[OBJECT_COLUMN]).shape[1] >= 3:
        out["object"] = np.asarray(cols[OBJECT_COLUMN], dtype=np.float32)[:, :3]
    return out


META_FIELDS = ("source", "demo", "source_file", "length", "success", "success_step", "filter_keys")


def episode_meta(row: dict[str, Any]) -> dict[str, Any]:
    """What the text document of an episode lists: identity, returns, percentiles, filter keys, ep_meta."""
    meta = {k: row[k] for k in META_FIELDS if k in row}
    meta.update({k: v for k, v in row.items() if k.startswith(("return.", "percentile."))})
    if row.get("ep_meta"):
        try:
            meta["ep_meta"] = json.loads(row["ep_meta"])
        except (TypeError, json.JSONDecodeError):
            meta["ep_meta"] = row["ep_meta"]
    return meta


def episode_label(row: dict[str, Any], color_by: str | None) -> str:
    """`ep12 mg/demo_3 p40`; a rollout (ep_meta has its seed) is `ep2 seed 2 p40`."""
    pct = row.get(color_by) if color_by else None
    tail = f" p{pct:.0f}" if isinstance(pct, int | float) and math.isfinite(pct) else ""
    seed = _ep_meta(row).get("seed")
    if row.get("source") == "eval" and seed is not None:
        return f"ep{row['episode']} seed {seed}{tail}"
    return f"ep{row['episode']} {row.get('source', '')}/{row.get('demo', '')}{tail}"


def _ep_meta(row: dict[str, Any]) -> dict[str, Any]:
    try:
        meta = json.loads(row.get("ep_meta") or "{}")
    except (TypeError, json.JSONDecodeError):
        return {}
    return meta if isinstance(meta, dict) else {}


def load_views(store: Store, task: str, rows: Sequence[dict[str, Any]], *, color_by: str | None,
               trained: str | None = None) -> list[EpisodeView]:
    """The views of some episodes (rows of the episodes table), reading only the columns shown."""
    kinds = reward_kinds(store, task)
    columns = step_columns(store, task, kinds)
    ids = [int(r[S.EPISODE]) for r in rows]
    steps = split_by_episode(store.read_steps(task, columns, episodes=ids), columns)
    views = []
    for row in rows:
        cols = steps.get(int(row[S.EPISODE]))
        if cols is None:
            raise StoreError("has no steps", file=store.path / task, episode=row[S.EPISODE], field=S.STEP)
        views.append(EpisodeView(
            key=f"ep{row[S.EPISODE]}", episode=int(row[S.EPISODE]), label=episode_label(row, color_by),
            color=episode_color(row, color_by), meta=episode_meta(row), steps=cols[S.STEP].astype(np.int64),
            series=episode_series(cols, kinds, trained), paths=episode_paths(cols),
        ))
    return views


def signals_of(views: Sequence[EpisodeView]) -> list[str]:
    """Every signal any view has, in a stable reading order: rewards, returns-to-go, success, actions, gripper."""
    order = {"reward": 0, "rtg": 1, RTG_TARGET: 2, SUCCESS: 3, "action": 4, "gripper": 5}
    first: dict[str, int] = {}
    for v in views:
        for signal in v.series:
            first.setdefault(signal, len(first))
    return sorted(first, key=lambda s: (order.get(s.split("/")[0], 9), first[s]))
