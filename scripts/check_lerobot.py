"""Check a `dtdata export --format lerobot` folder with LeRobot's own loader (run in the .venv-lerobot of
`make check-lerobot`: LeRobot needs numpy>=2 and rerun-sdk>=0.24, which dtdata's venv does not have).

Loads the export with `LeRobotDataset(repo_id, root=DIR)`, iterates a torch DataLoader over every frame and
compares each with the store (read here with pyarrow alone, not through dtdata), then loads the episodes at or
above a percentile of the exported reward (LeRobot's `episodes=` filter) and iterates those, and deletes an
episode with LeRobot's own `delete_episodes` (behind `lerobot-edit-dataset`), checking that the result loads with
statistics equal to numpy's. Exits 1 on any mismatch.

    python scripts/check_lerobot.py STORE EXPORT_DIR [--reward semi-sparse] [--percentile 50]
"""

from __future__ import annotations

import argparse
import json
import shutil
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import torch
from lerobot.datasets.lerobot_dataset import LeRobotDataset, LeRobotDatasetMetadata


def store_episode(store: Path, task: str, entry: dict, episode: int, columns: list[str]) -> dict[str, np.ndarray]:
    """One episode's columns from the store's steps part (and frames part), sorted by step."""
    specs = json.loads((store / "dtdata.json").read_text())["tasks"][task]["columns"]
    steps = pq.read_table(store / entry["part"], filters=[("episode", "=", episode)])
    order = np.argsort(steps["step"].to_numpy())
    out = {}
    heavy = [c for c in columns if c not in steps.column_names]
    for c in columns:
        if c in steps.column_names:
            out[c] = np.stack([np.asarray(v, dtype=np.float64) for v in steps[c].to_pylist()])[order]
    if heavy:
        frames = pq.read_table(store / entry["frames"]["part"], filters=[("episode", "=", episode)])
        forder = np.argsort(frames["step"].to_numpy())
        for c in heavy:
            shape = tuple(specs[c]["shape"])
            blobs = frames[c].to_pylist()
            out[c] = np.stack([np.frombuffer(b, np.uint8).reshape(shape) for b in blobs])[forder]
    return out


def check_all(ds: LeRobotDataset, store: Path, task: str, reward_col: str) -> int:
    info = ds.meta.info
    names = info["features"]["observation.state"]["names"]
    keys = list(dict.fromkeys(n.rsplit("_", 1)[0] for n in names))
    cams = [k for k, f in info["features"].items() if f["dtype"] in ("image", "video")]
    manifest = json.loads((store / "dtdata.json").read_text())["tasks"][task]
    entries = {e["name"]: e for e in manifest["files"]}
    eps = ds.meta.episodes
    loader = torch.utils.data.DataLoader(ds, batch_size=64, shuffle=False, num_workers=2)
    got: dict[str, list] = {}
    for batch in loader:
        for k in ["observation.state", "action", "next.reward", "next.done", "episode_index", "frame_index", *cams]:
            got.setdefault(k, []).append(batch[k])
    got = {k: torch.cat(v).numpy() for k, v in got.items()}
    bad = 0
    worst = {"state": 0.0, "action": 0.0, "reward": 0.0, "image": 0}
    for i in range(len(eps)):
        row = eps[i]
        sel = got["episode_index"] == i
        cols = [f"obs.{k}" for k in keys] + ["action", reward_col] + [f"obs.{c.split('.')[-1]}_image" for c in cams]
        want = store_episode(store, task, entries[row["source_file"]], int(row["dtdata_episode"]), cols)
        state = np.concatenate([want[f"obs.{k}"].reshape(len(want["action"]), -1) for k in keys], axis=1)
        n = len(state)
        if sel.sum() != n or not np.array_equal(got["frame_index"][sel], np.arange(n)):
            print(f"episode {i}: {sel.sum()} frames in the export, {n} in the store")
            bad += 1
            continue
        worst["state"] = max(worst["state"], float(np.abs(got["observation.state"][sel] - state.astype(np.float32)).max()))
        worst["action"] = max(worst["action"], float(np.abs(got["action"][sel] - want["action"].astype(np.float32)).max()))
        worst["reward"] = max(worst["reward"], float(np.abs(got["next.reward"][sel].reshape(-1) - want[reward_col].astype(np.float32).reshape(-1)).max()))
        done = got["next.done"][sel].reshape(-1)
        bad += int(not (done[-1] and not done[:-1].any()))
        for c in cams:
            frames = np.round(got[c][sel] * 255).astype(np.uint8).transpose(0, 2, 3, 1)  # CHW float -> HWC uint8
            worst["image"] = max(worst["image"], int(np.abs(frames.astype(int) - want[f"obs.{c.split('.')[-1]}_image"]).max()))
    print(f"DataLoader: {len(got['episode_index'])} frames in {len(eps)} episodes; largest difference from the store: "
          f"state {worst['state']:.3g}, action {worst['action']:.3g}, reward {worst['reward']:.3g}, "
          f"image {worst['image']} (uint8 levels; cameras: {', '.join(cams) or 'none'})")
    bad += int(any(v != 0 for v in worst.values()))
    return bad


def check_filtered(repo: str, root: Path, reward: str, percentile: float) -> int:
    meta = LeRobotDatasetMetadata(repo, root=root)
    col = f"percentile.{reward.replace('-', '_')}"
    eps = meta.episodes
    if col not in eps.column_names:
        print(f"no column {col} in meta/episodes (run `dtdata quality` before exporting)")
        return 1
    pick = [i for i, p in enumerate(eps[col]) if p is not None and p >= percentile]
    ds = LeRobotDataset(repo, root=root, episodes=pick, delta_timestamps={"action": [0.0, 1 / meta.fps]})
    want = sum(eps["length"][i] for i in pick)
    seen = set()
    frames = 0
    for batch in torch.utils.data.DataLoader(ds, batch_size=64, shuffle=True, num_workers=0):
        seen |= set(batch["episode_index"].tolist())
        frames += len(batch["episode_index"])
        assert batch["action"].shape[1] == 2
    sources = sorted({eps["source"][i] for i in pick})
    print(f"episodes with {col} >= {percentile:g}: {len(pick)} of {len(eps)} (sources {', '.join(sources)}); "
          f"LeRobotDataset(episodes=...) has {ds.num_episodes} episodes, {len(ds)} frames (expected {want}); "
          f"DataLoader saw {frames} frames of {len(seen)} episodes; action chunks of 2 via delta_timestamps")
    return int(len(ds) != want or frames != want or seen != set(pick))


#: features delete_episodes renumbers while copying each kept episode's statistics as they were
RENUMBERED = ("index", "episode_index")


def all_frames(ds: LeRobotDataset, features: list[str]) -> dict[str, np.ndarray]:
    got: dict[str, list] = {}
    for batch in torch.utils.data.DataLoader(ds, batch_size=64, shuffle=False, num_workers=0):
        for k in features:
            got.setdefault(k, []).append(batch[k])
    return {k: torch.cat(v).numpy().astype(np.float64) for k, v in got.items()}


def check_deleted(ds: LeRobotDataset, root: Path, delete: int) -> int:
    """LeRobot's own editing tool deletes an episode; the result loads, its frames are the others' and its
    stats.json, which LeRobot rebuilds from the per-episode `stats/...` columns, equals numpy's over them (min,
    max, mean, std, count; LeRobot's quantiles are count-weighted means of the episodes' own, so only reported)."""
    from lerobot.datasets.dataset_tools import delete_episodes

    out = root.parent / f"{root.name}-deleted"
    shutil.rmtree(out, ignore_errors=True)
    new = delete_episodes(ds, [delete], output_dir=out, repo_id=f"dtdata/{out.name}")
    new = LeRobotDataset(f"dtdata/{out.name}", root=out)
    feats = [k for k, f in new.meta.features.items() if f["dtype"] != "string"]
    old, now = all_frames(ds, feats), all_frames(new, feats)
    keep = old["episode_index"] != delete
    bad = int(new.meta.total_episodes != ds.meta.total_episodes - 1 or len(now["action"]) != int(keep.sum()))
    same = all(np.array_equal(now[k], old[k][keep]) for k in ("observation.state", "action", "next.reward"))
    bad += int(not same)
    stats = new.meta.stats or {}
    worst, quant = 0.0, 0.0
    missing = [k for k in feats if k not in stats]
    for k in feats:
        if k in missing or k in RENUMBERED:
            continue
        x = now[k]
        image = new.meta.features[k]["dtype"] in ("image", "video")
        axes = (0, 2, 3) if image else 0
        rows = x if image else x.reshape(len(x), -1)
        want = {"min": rows.min(axes), "max": rows.max(axes), "mean": rows.mean(axes), "std": rows.std(axes)}
        for name, value in want.items():
            got = np.asarray(stats[k][name], np.float64).reshape(value.shape)
            worst = max(worst, float(np.abs(got - value).max() / max(1.0, float(np.abs(value).max()))))
        bad += int(int(np.asarray(stats[k]["count"]).reshape(-1)[0]) != len(x))
        if not image:
            q = np.asarray(stats[k]["q50"], np.float64).reshape(-1)
            quant = max(quant, float(np.abs(q - np.quantile(rows, 0.5, axis=0)).max()))
    print(f"delete_episodes([{delete}]): {new.meta.total_episodes} episodes, {new.meta.total_frames} frames, the "
          f"others' frames {'unchanged' if same else 'CHANGED'}; stats.json rebuilt for {len(stats)} features "
          f"(missing: {', '.join(missing) or 'none'}); largest relative difference of min/max/mean/std from "
          f"numpy's ({', '.join(RENUMBERED)} apart): {worst:.3g}; q50 (LeRobot's count-weighted mean of episode medians) off numpy's median by "
          f"up to {quant:.3g}")
    return bad + int(bool(missing) or worst > 1e-6)


def main() -> int:
    p = argparse.ArgumentParser()
    p.add_argument("store", type=Path)
    p.add_argument("export", type=Path)
    p.add_argument("--reward", default=None, help="the reward the export was made with (default: recorded)")
    p.add_argument("--task", default="lift")
    p.add_argument("--percentile", type=float, default=50.0)
    a = p.parse_args()
    repo = f"dtdata/{a.export.name}"
    ds = LeRobotDataset(repo, root=a.export)
    m = ds.meta
    print(f"LeRobotDataset({repo!r}, root={str(a.export)!r}): codebase {m.info['codebase_version']}, "
          f"{m.total_episodes} episodes, {m.total_frames} frames, {m.fps} fps, robot {m.robot_type}, "
          f"tasks {list(m.tasks.index)}")
    print("features:", ", ".join(f"{k} {m.features[k]['dtype']}{list(m.features[k]['shape'])}" for k in m.features))
    print("stats of action:", {k: np.round(v[:3], 3).tolist() for k, v in m.stats["action"].items()})
    item = ds[0]
    print("ds[0]:", {k: (tuple(v.shape), str(v.dtype)) if hasattr(v, "shape") else v for k, v in item.items()})
    reward_col = "reward" if a.reward is None else f"reward.{a.reward.replace('-', '_')}"
    bad = check_all(ds, a.store, a.task, reward_col)
    if a.reward is not None:
        bad += check_filtered(repo, a.export, a.reward, a.percentile)
    bad += check_deleted(ds, a.export, delete=1)
    print("OK" if bad == 0 else f"FAILED ({bad} problems)")
    return int(bad != 0)


if __name__ == "__main__":
    sys.exit(main())
