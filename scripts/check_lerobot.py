"""Check a `dtdata export --format lerobot` folder with LeRobot's own loader (run in the .venv-lerobot of
`make check-lerobot`: LeRobot needs numpy>=2 and rerun-sdk>=0.24, which dtdata's venv does not have).

Loads the export with `LeRobotDataset(repo_id, root=DIR)`, iterates a torch DataLoader over every frame and
compares each with the store (read here with pyarrow alone, not through dtdata), then loads the episodes at or
above a percentile of the exported reward (LeRobot's `episodes=` filter) and iterates those, and deletes an
episode with LeRobot's own `delete_episodes` (behind `lerobot-edit-dataset`), checking that the result loads with
statistics equal to numpy's. Exits 1 on any mismatch.

Video features (`dtdata export --video`) are decoded by LeRobot's own backend, torchcodec (its `pyav` backend
needs torchvision's VideoReader, which torchvision 0.28 no longer has), and compared with the store's frames:
every frame must decode, with LeRobot's shape and dtype, within VIDEO_MAE_BOUND on average; the largest pixel
difference is printed, as is PyAV's decoding of the same files against LeRobot's.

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

#: the largest mean absolute error (uint8 levels) of a decoded video frame against the store's, per episode
#: and camera: as tests/test_export_lerobot.py's VIDEO_MAE_BOUND (AV1 crf 30, yuv420p; measured there 2.1-3.3)
VIDEO_MAE_BOUND = 5.0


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
    videos = [c for c in cams if info["features"][c]["dtype"] == "video"]
    bad = 0
    for c in cams:  # LeRobot's frames: float32 [N, C, H, W] in [0, 1]
        h, w, ch = info["features"][c]["shape"]
        if got[c].shape != (len(got["episode_index"]), ch, h, w) or got[c].dtype != np.float32:
            print(f"{c}: frames {got[c].shape} {got[c].dtype}, expected float32 [N, {ch}, {h}, {w}]")
            bad += 1
    worst = {"state": 0.0, "action": 0.0, "reward": 0.0, "image": 0}
    video_err = {c: [] for c in videos}  # per episode: (mean, max) absolute error in uint8 levels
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
            err = np.abs(frames.astype(int) - want[f"obs.{c.split('.')[-1]}_image"])
            if c in video_err:
                video_err[c].append((float(err.mean()), int(err.max())))
            else:
                worst["image"] = max(worst["image"], int(err.max()))
    print(f"DataLoader: {len(got['episode_index'])} frames in {len(eps)} episodes; largest difference from the store: "
          f"state {worst['state']:.3g}, action {worst['action']:.3g}, reward {worst['reward']:.3g}, "
          f"image {worst['image']} (uint8 levels; cameras: {', '.join(c for c in cams if c not in videos) or 'none'})")
    bad += int(any(v != 0 for v in worst.values()))
    for c, errs in video_err.items():
        means = np.array([m for m, _ in errs])
        print(f"video {c}: {len(errs)} episodes decoded by LeRobot ({ds.video_backend}), every frame; mean absolute "
              f"error against the store {means.mean():.3f} uint8 levels (per episode {means.min():.3f} to "
              f"{means.max():.3f}; bound {VIDEO_MAE_BOUND:g}), largest pixel difference {max(x for _, x in errs)}")
        bad += int(not len(errs) or means.max() >= VIDEO_MAE_BOUND)
    if videos:
        bad += check_pyav(ds, videos, got)
    return bad


def check_pyav(ds: LeRobotDataset, videos: list[str], got: dict[str, np.ndarray]) -> int:
    """PyAV decodes each episode's frames between its from/to timestamps: as many as LeRobot's, and the same."""
    import av

    worst = 0.0
    bad = 0
    for c in videos:
        for i in range(ds.meta.total_episodes):
            ep = ds.meta.episodes[i]
            path = ds.root / ds.meta.get_video_file_path(i, c)
            lo, hi = ep[f"videos/{c}/from_timestamp"], ep[f"videos/{c}/to_timestamp"]
            with av.open(str(path)) as container:
                frames = [f.to_ndarray(format="rgb24") for f in container.decode(container.streams.video[0])
                          if lo - 1e-4 <= float(f.pts * f.time_base) < hi - 1e-4]
            theirs = np.round(got[c][got["episode_index"] == i] * 255).astype(int).transpose(0, 2, 3, 1)
            if len(frames) != len(theirs):
                print(f"{c} episode {i}: PyAV decodes {len(frames)} frames, LeRobot {len(theirs)}")
                bad += 1
                continue
            worst = max(worst, float(np.abs(np.stack(frames).astype(int) - theirs).max()))
    print(f"PyAV {av.__version__} decodes the same frames per episode; largest difference from LeRobot's: {worst:g} "
          "uint8 levels")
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
    videos = [k for k in feats if new.meta.features[k]["dtype"] == "video"]
    old, now = all_frames(ds, feats), all_frames(new, feats)
    keep = old["episode_index"] != delete
    bad = int(new.meta.total_episodes != ds.meta.total_episodes - 1 or len(now["action"]) != int(keep.sum()))
    same = all(np.array_equal(now[k], old[k][keep]) for k in ("observation.state", "action", "next.reward"))
    bad += int(not same)
    for k in videos:  # delete_episodes re-encodes a video file that held a deleted episode (with SVT-AV1's own
        # defaults, not LeRobot's crf 30): the frames kept are close to, not equal to, the ones before
        err = np.abs(now[k] - old[k][keep]) * 255
        print(f"delete_episodes re-encoded {k}: {len(now[k])} frames decode, off the export's by {err.mean():.3f} "
              f"uint8 levels on average (largest {err.max():.0f})")
        bad += int(len(now[k]) != int(keep.sum()) or err.mean() >= VIDEO_MAE_BOUND)
    stats = new.meta.stats or {}
    worst, quant = 0.0, 0.0
    missing = [k for k in feats if k not in stats]
    for k in feats:
        if k in missing or k in RENUMBERED or k in videos:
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
    if videos:  # their statistics are the store's frames' (before encoding): compare with the kept ones'
        bad += check_video_stats(new, stats, videos, now)
    return bad + int(bool(missing) or worst > 1e-6)


def check_video_stats(new: LeRobotDataset, stats: dict, videos: list[str], now: dict[str, np.ndarray]) -> int:
    """A video feature's rebuilt stats.json is of the frames as the store held them (the episodes' own
    statistics, before encoding); the decoded frames' per-channel mean and std differ from them by the coding
    error only."""
    bad, worst = 0, 0.0
    for k in videos:
        x = now[k]
        for name, value in (("mean", x.mean((0, 2, 3))), ("std", x.std((0, 2, 3)))):
            worst = max(worst, float(np.abs(np.asarray(stats[k][name]).reshape(-1) - value).max()))
        bad += int(int(np.asarray(stats[k]["count"]).reshape(-1)[0]) != len(x))
    print(f"video statistics rebuilt by delete_episodes ({', '.join(videos)}): per-channel mean and std off "
          f"those of the decoded frames by up to {worst * 255:.3f} uint8 levels")
    return bad + int(worst * 255 >= VIDEO_MAE_BOUND)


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
    reward_col = "reward" if a.reward is None else f"reward.{a.reward.replace('-', '_')}"
    # before any frame is read here: LeRobot caches a video decoder (and its open file) per process, and a
    # DataLoader worker forked after that shares the file's offset with this process (torchcodec then reads
    # garbage: "Could not push packet to decoder")
    bad = check_all(ds, a.store, a.task, reward_col)
    item = ds[0]
    print("ds[0]:", {k: (tuple(v.shape), str(v.dtype)) if hasattr(v, "shape") else v for k, v in item.items()})
    if a.reward is not None:
        bad += check_filtered(repo, a.export, a.reward, a.percentile)
    bad += check_deleted(ds, a.export, delete=1)
    print("OK" if bad == 0 else f"FAILED ({bad} problems)")
    return int(bad != 0)


if __name__ == "__main__":
    sys.exit(main())
