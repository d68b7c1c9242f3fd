"""`dtdata export --format minari`: chosen episodes of one task as a Minari dataset (Minari 0.5's HDF5
storage), for the offline-RL libraries that load datasets through Minari (d3rlpy, CORL, TorchRL).

Layout (Minari's `MinariStorage` and `HDF5Storage`): `ROOT/<dataset id>/data/metadata.json` and
`ROOT/<dataset id>/data/main_data.hdf5`, where ROOT is `--out` (default: Minari's datasets root,
`MINARI_DATASETS_PATH` or `~/.minari/datasets`), so `minari.load_dataset(ID)` finds it.

Each episode group `episode_<i>` holds, for L exported steps:
- `observations/<key>` [L+1, ...]: every obs key of the task that has next_obs, in its recorded dtype (low-dim
  keys and camera frames, raw uint8 upright as stored; `jpeg_encoding` false), obs[0..L-1] then next_obs[L-1];
- `actions` [L, A]; `rewards` [L] (the chosen relabelled reward);
- `terminations` [L]: True at the first success, where the episode ends (Gymnasium's semantics: nothing follows a
  terminal state, as in dtdata's evaluation); `truncations` [L]: True at the last step of an episode that never
  succeeds;
- `infos/success` [L+1] (infos[0] describes the initial state: False; infos[t+1] the state after action t) and
  `infos/state` [L+1, S] (the MuJoCo state of each observation; the final state s_N of an episode that never
  succeeds is not recorded in robomimic files: NaN);
- attributes: `id`, `total_steps`, Minari's reward summary (`rewards_sum`, `_mean`, `_std`, `_min`, `_max`) and
  dtdata's episode columns (source, demo, success, return.*, percentile.*), read back by
  `MinariStorage.get_episode_metadata`.

robosuite's environments are not registered with Gymnasium, so the metadata has no `env_spec`; it carries the
robosuite environment as robomimic's `env_args` under `dtdata.env_args`. Written into a staging folder renamed
into place.
"""

from __future__ import annotations

import json
import logging
import math
import os
import re
import shutil
import uuid
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from dtdata import schemas as S
from dtdata.errors import ConfigError, StoreError
from dtdata.io.atomic import swap_dir
from dtdata.io.store import Store, column_to_numpy, episode_runs
from dtdata.quality import store as quality_store

log = logging.getLogger(__name__)

#: the Minari release whose layout and metadata this writes (its `supported_dataset_versions` name it)
MINARI_VERSION = "0.5.4"
DATA_DIR, DATA_FILE, METADATA_FILE = "data", "main_data.hdf5", "metadata.json"
DEFAULT_REWARD = S.DEFAULT_REWARD
#: Minari's dataset id syntax, `(namespace/)name-v(version)`, the version required (minari_dataset.py)
DATASET_ID_RE = re.compile(r"^(?:(?P<namespace>[-_\w][-_\w/]*[-_\w]+)/)?(?P<dataset>[-_\w]+?)-v(?P<version>\d+)$")
#: dtdata episode columns kept as Minari episode metadata (besides every return.* and percentile.*)
EPISODE_COLUMNS = ("source", "source_file", "demo", "success", "success_step", "length")
NEVER = 0  # success_step of an episode that never succeeds (HDF5 attributes cannot hold null)


@dataclass(frozen=True)
class MinariResult:
    path: Path  # the dataset folder (holding data/)
    dataset_id: str
    task: str
    episodes: int
    steps: int
    reward: str
    observation_keys: tuple[str, ...]
    left_out: tuple[str, ...]  # obs keys without next_obs, not exported
    terminated: int  # episodes that end at a success
    truncated: int


def default_root() -> Path:
    """Minari's local datasets root (minari/storage/datasets_root_dir.py)."""
    env = os.environ.get("MINARI_DATASETS_PATH")
    return Path(env) if env else Path("~/.minari/datasets").expanduser()


def check_dataset_id(dataset_id: str) -> str:
    if not DATASET_ID_RE.fullmatch(dataset_id) or "//" in dataset_id:
        raise ConfigError(f"--dataset-id must be Minari's (namespace/)name-v(version), e.g. dtdata/lift/mixed-v0; "
                          f"got {dataset_id!r}")
    return dataset_id


def run(config: Any) -> MinariResult:
    """Export per `config` (an ExportConfig with format "minari")."""
    store = Store.open(config.store)
    task = config.task or store.only_task()
    reward = config.reward or DEFAULT_REWARD
    dataset_id = check_dataset_id(config.dataset_id or f"dtdata/{task}/{reward}-v0")
    out = (Path(config.out) if config.out is not None else default_root()) / dataset_id
    if out.exists() and not config.force:
        raise ConfigError(f"{out} exists; pass --force to replace it")
    plan = _plan(store, task, reward, config)
    created = [p for p in [out.parent, *out.parent.parents] if not p.exists()]
    out.parent.mkdir(parents=True, exist_ok=True)
    staging = out.parent / f".{out.name}.staging-{uuid.uuid4().hex[:8]}"
    try:
        staging.mkdir()
        counts = _write(store, task, plan, staging / DATA_DIR, dataset_id)
        swap_dir(staging, out)
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)
        for p in created:  # namespace folders made for this dataset only
            if p.exists() and not any(p.iterdir()):
                p.rmdir()
        raise
    return MinariResult(out, dataset_id, task, plan["episodes"].height, counts["steps"], reward, plan["obs_keys"],
                        plan["left_out"], counts["terminated"], counts["truncated"])


def _plan(store: Store, task: str, reward: str, config: Any) -> dict[str, Any]:
    """Everything checked before anything is written: episodes, columns, spaces."""
    meta = store.meta(task)
    names = store.steps_schema(task).names
    specs = store.column_specs(task)
    if reward not in meta.rewards:
        have = ", ".join(meta.rewards) or "none; run `dtdata relabel` first"
        raise ConfigError(f"--reward: task {task!r} has no relabelled reward {reward!r} (relabelled: {have})")
    for col in (S.SUCCESS, S.STATE, S.ACTION):
        if col not in names:
            raise StoreError(f"has no steps column {col!r} (run `dtdata relabel` first)", file=store.path / task,
                             field=col)
    recorded = sorted(c.removeprefix("obs.") for c in names if c.startswith("obs."))
    # a Minari episode ends with the observation after its last action: only keys with next_obs have it
    keys = tuple(k for k in recorded if f"next_obs.{k}" in names)
    if not keys:
        raise StoreError("has no observations with next_obs: a Minari episode ends with the observation after its "
                         "last action (run `dtdata obs STORE --next-obs`)", file=store.path / task, field="next_obs")
    left_out = tuple(k for k in recorded if k not in keys)
    if left_out:
        log.warning("obs keys without next_obs left out of the Minari observations: %s", ", ".join(left_out))
    episodes = quality_store.chosen_episodes(
        store, task, select=config.select, where=config.where, source=config.source, file=config.file)
    obs_space = {"type": "Dict", "subspaces": {k: _box_space(specs[f"obs.{k}"]) for k in keys}}
    return {"episodes": episodes, "reward": reward, "reward_col": S.reward_column(reward), "obs_keys": keys,
            "left_out": left_out,
            "observation_space": obs_space, "env_name": meta.env_name, "env_args": meta.env_args(),
            "reward_parameters": meta.reward(reward)}


def _box_space(spec: S.ColumnSpec) -> dict[str, Any]:
    """A Box in Minari's serialized form (minari/serialization.py): camera frames [0, 255], the rest unbounded."""
    shape = list(spec.shape) or [1]
    image = np.dtype(spec.dtype) == np.uint8 and len(shape) == 3
    low, high = (0, 255) if image else (-math.inf, math.inf)
    return {"type": "Box", "dtype": str(np.dtype(spec.dtype)), "shape": shape,
            "low": np.full(shape, low).tolist(), "high": np.full(shape, high).tolist()}


def _write(store: Store, task: str, plan: dict[str, Any], data: Path, dataset_id: str) -> dict[str, int]:
    import h5py

    keys = plan["obs_keys"]
    columns = [*(f"obs.{k}" for k in keys), *(f"next_obs.{k}" for k in keys), S.ACTION, S.STATE, S.SUCCESS,
               plan["reward_col"]]
    specs = store.column_specs(task)
    chosen = plan["episodes"]
    rows = {r[S.EPISODE]: r for r in chosen.iter_rows(named=True)}
    extra = [c for c in chosen.columns if c in EPISODE_COLUMNS or c.startswith((S.RETURN_PREFIX, S.PERCENTILE_PREFIX))]
    counts = {"episodes": 0, "steps": 0, "terminated": 0, "truncated": 0}
    action_bounds = [math.inf, -math.inf]
    data.mkdir(parents=True)
    with h5py.File(data / DATA_FILE, "w", track_order=True) as h5:
        for entry in store.meta(task).files():
            ids = chosen.filter(chosen["source_file"] == entry.name)[S.EPISODE].to_list()
            if not ids:
                continue
            for table in store.iter_file_steps(entry, columns, episodes=ids):
                for lo, hi in episode_runs(table[S.EPISODE].to_numpy()):
                    part = table.slice(lo, hi - lo)
                    row = rows[int(part[S.EPISODE][0].as_py())]
                    ep = _episode(part, keys, specs, plan["reward_col"])
                    _write_episode(h5.create_group(f"episode_{counts['episodes']}"), counts["episodes"], ep,
                                   {c: row[c] for c in extra} | {"dtdata_episode": row[S.EPISODE]})
                    counts["episodes"] += 1
                    counts["steps"] += len(ep["rewards"])
                    counts["terminated" if ep["terminations"][-1] else "truncated"] += 1
                    action_bounds = [min(action_bounds[0], float(ep["actions"].min())),
                                     max(action_bounds[1], float(ep["actions"].max()))]
    if counts["episodes"] != chosen.height:
        raise StoreError(f"steps hold {counts['episodes']} of the {chosen.height} chosen episodes",
                         file=store.path / task)
    metadata = _metadata(plan, dataset_id, counts, specs[S.ACTION], action_bounds)
    metadata["dataset_size"] = round(sum(p.stat().st_size for p in data.iterdir()) / 1e6, 1)
    (data / METADATA_FILE).write_text(json.dumps(metadata))
    return counts


def _episode(part, keys: tuple[str, ...], specs: dict[str, S.ColumnSpec], reward_col: str) -> dict[str, Any]:
    """One store episode as Minari arrays, ended at its first success."""
    n = part.num_rows
    success = column_to_numpy(part[S.SUCCESS]).astype(bool)
    hit = np.flatnonzero(success)
    length = int(hit[0]) + 1 if len(hit) else n
    obs = {}
    for k in keys:
        shape = specs[f"obs.{k}"].shape or (1,)
        now = column_to_numpy(part[f"obs.{k}"], shape).reshape(n, *shape)
        after = column_to_numpy(part[f"next_obs.{k}"], shape).reshape(n, *shape)
        obs[k] = np.concatenate([now[:length], after[length - 1:length]]).astype(np.dtype(specs[f"obs.{k}"].dtype))
    states = column_to_numpy(part[S.STATE]).reshape(n, -1)
    last = states[length:length + 1] if length < n else np.full((1, states.shape[1]), np.nan)
    ended = bool(len(hit))
    return {
        "observations": obs,
        "actions": column_to_numpy(part[S.ACTION]).reshape(n, -1)[:length],
        "rewards": column_to_numpy(part[reward_col]).reshape(n)[:length].astype(np.float64),
        "terminations": np.arange(length) == length - 1 if ended else np.zeros(length, bool),
        "truncations": np.zeros(length, bool) if ended else np.arange(length) == length - 1,
        "infos": {"success": np.r_[False, success[:length]], "state": np.concatenate([states[:length], last])},
    }


def _write_episode(group, index: int, ep: dict[str, Any], columns: dict[str, Any]) -> None:
    for name in ("observations", "infos"):
        sub = group.create_group(name)
        for k, v in ep[name].items():
            sub.create_dataset(k, data=v)
    for name in ("actions", "rewards", "terminations", "truncations"):
        group.create_dataset(name, data=ep[name])
    r = ep["rewards"]
    group.attrs.update({"id": index, "total_steps": len(r), "rewards_sum": float(r.sum()),
                        "rewards_mean": float(r.mean()), "rewards_std": float(r.std()),
                        "rewards_min": float(r.min()), "rewards_max": float(r.max())})
    for k, v in columns.items():
        if v is None:  # HDF5 attributes hold no null: a missing number is NaN, a never-reached step 0
            v = NEVER if k == S.SUCCESS_STEP else math.nan
        group.attrs[k] = v


def _metadata(plan: dict[str, Any], dataset_id: str, counts: dict[str, int], action: S.ColumnSpec,
              bounds: list[float]) -> dict[str, Any]:
    width = action.width or 1
    # robosuite's action space is [-1, 1]; recorded actions outside it leave the Box unbounded
    low, high = (-1.0, 1.0) if bounds[0] >= -1.0 and bounds[1] <= 1.0 else (-math.inf, math.inf)
    action_space = {"type": "Box", "dtype": str(np.dtype(action.dtype)), "shape": [width],
                    "low": [low] * width, "high": [high] * width}
    return {
        "dataset_id": dataset_id,
        "total_episodes": counts["episodes"],
        "total_steps": counts["steps"],
        "data_format": "hdf5",
        "jpeg_encoding": False,
        "observation_space": json.dumps(plan["observation_space"]),
        "action_space": json.dumps(action_space),
        "minari_version": MINARI_VERSION,
        "description": (f"{plan['env_name']} demonstrations exported by dtdata: rewards {plan['reward']}, episodes "
                        "end at their first success (terminated) or their last step (truncated)"),
        "dtdata": {"env_name": plan["env_name"], "env_args": plan["env_args"], "reward": plan["reward"],
                   "reward_parameters": plan["reward_parameters"], "observation_keys": list(plan["obs_keys"]),
                   "terminated": counts["terminated"], "truncated": counts["truncated"]},
    }
