"""`dtdata inspect` of an image store: .rrd size and time for N episodes × 2 cameras of 84×84 recorded frames.

The store: hand-built Lift-shaped files (tests.factories.make_file), N episodes of L steps, with obs
`agentview_image` and `robot0_eye_in_hand_image` [L, 84, 84, 3] uint8. `rendered` frames are real robosuite
renders (robomimic's orientation: MuJoCo's rows flipped) of the states of one generated Lift PH demo, cycled
over the episodes' steps (each episode starts at a different offset) and made distinct (`unique`), so the JPEG
sizes are those of real frames; `synthetic` frames are tests.image_store's flat two-colour frames (much smaller as JPEG). dtdata is
timed end to end through `dtdata inspect --save` (store reads, signals, frames read a batch at a time and
encoded, .rrd written). The reference logs the same frames as raw RGB (rr.Image, the `--render` path), timed
on a few episodes and scaled. The store is built once, before the clock; dtdata's inspect, the same inspect
without cameras and the reference then alternate for `repeats` rounds (benchmarks.timing.alternate), each
round writing its own .rrd over the last, and each time is the median of its rounds (`_best`: the minimum).
"""

from __future__ import annotations

import json
import shutil
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np

CAMERAS = ("agentview", "robot0_eye_in_hand")
SIZE = 84


def rendered_frames(workdir: Path, size: int = SIZE) -> dict[str, np.ndarray]:
    """camera -> [R, size, size, 3] uint8: every state of one generated Lift PH demo, rendered upright."""
    from dtdata.io import robomimic as rm
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate
    from dtdata.sim import env as E

    files = generate(GenerateConfig(out_dir=workdir / "generated", task="lift", seed=0, ph=1, mh=0, mg=0)).files
    with rm.RobomimicReader(files["ph"]) as reader:
        meta, demo = reader.meta, next(reader.iter_demos())
    out = {}
    for camera in CAMERAS:
        env = E.make_env(meta.env_args, render=True, camera=camera, image_size=size)
        E.restore_model(env, demo.attrs["model_file"])
        frames = []
        for state in demo.datasets["states"]:
            E.set_state(env, state)
            frames.append(E.render_frame(env, camera, size))
        env.close()
        out[camera] = np.stack(frames)
    return out


def unique(frames: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Cycled frames made distinct: ±3 grey levels of noise in each frame's first 8×8 block. It shifts the
    rest of the JPEG bit stream, so rerun's LZ4 finds no repeated frames to fold (real episodes have none)."""
    out = frames.copy()
    noise = rng.integers(-3, 4, size=(len(frames), 8, 8, frames.shape[-1]))
    out[:, :8, :8] = np.clip(out[:, :8, :8].astype(np.int16) + noise, 0, 255).astype(np.uint8)
    return out


def build_image_store(workdir: Path, episodes: int, length: int, frames: str = "rendered", seed: int = 0) -> Path:
    from dtdata.io import robomimic as rm
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from tests import image_store as IS
    from tests.factories import make_file

    workdir.mkdir(parents=True, exist_ok=True)
    source = rendered_frames(workdir) if frames == "rendered" else None
    rng = np.random.default_rng(seed)
    low_dim = make_file(workdir / "low_dim_ph.hdf5", n_demos=episodes, lengths=[length] * episodes, seed=seed)
    with rm.RobomimicReader(low_dim) as reader:
        meta, demos = reader.meta, list(reader.iter_demos())
    for i, demo in enumerate(demos):
        for camera in CAMERAS:
            if source is None:
                demo.datasets[f"obs/{camera}_image"] = IS.synthetic_frames(length, camera, i, SIZE)
            else:
                pick = (np.arange(length) + 7 * i) % len(source[camera])
                demo.datasets[f"obs/{camera}_image"] = unique(source[camera][pick], rng)
    h5 = rm.write_file(workdir / "image_ph.hdf5", meta, demos)
    store_path = workdir / "store"
    shutil.rmtree(store_path, ignore_errors=True)
    convert(ConvertConfig((h5,), store_path, source="ph"))
    return store_path


def time_reference(store_path: Path, out: Path, episodes: int) -> dict[str, Any]:
    """The same frames logged raw (rr.Image via viz.log.log_frames), one entity per episode and camera."""
    from dtdata.io.store import Store
    from dtdata.viz import cameras as C
    from dtdata.viz import log as L

    store = Store.open(store_path)
    task = store.only_task()
    rows = store.episodes(task).sort("episode").head(episodes).to_dicts()
    cams = C.recorded_cameras(store, task)
    import rerun as rr

    t0 = time.perf_counter()
    stream = rr.RecordingStream("dtdata-bench", recording_id=str(uuid.uuid4()))
    stream.save(out)
    frames = 0
    for ep, steps, got in C.iter_frames(store, task, [(int(r["episode"]), int(r["length"])) for r in rows], cams):
        for cam in cams:
            L.log_frames(stream, f"{cam.name}/ep{ep}", steps, got[cam.name])
            frames += len(steps)
    stream.flush(blocking=True)
    stream.disconnect()
    return {"episodes": len(rows), "frames": frames, "seconds": time.perf_counter() - t0,
            "rrd_bytes": out.stat().st_size}


def bench_inspect_images(workdir: Path, episodes: int = 100, length: int = 200, frames: str = "rendered",
                         reference_episodes: int = 5, repeats: int = 3) -> dict[str, Any]:
    from benchmarks.timing import alternate, ratio, summary
    from dtdata.pipelines.inspect import InspectConfig, run

    store_path = build_image_store(workdir, episodes, length, frames)  # outside the timed rounds
    out, no_cameras, raw = workdir / "images.rrd", workdir / "no_cameras.rrd", workdir / "raw.rrd"
    last: dict[str, Any] = {}
    camera_s: list[float] = []

    def inspect() -> float:
        out.unlink(missing_ok=True)
        t0 = time.perf_counter()
        last["inspect"] = run(InspectConfig(store_path, max_episodes=episodes, save=out))
        seconds = time.perf_counter() - t0
        camera_s.append(last["inspect"].camera_seconds)
        return seconds

    def bare() -> float:  # the pipeline's own timer, as before the rounds
        no_cameras.unlink(missing_ok=True)
        last["bare"] = run(InspectConfig(store_path, max_episodes=episodes, cameras=(), save=no_cameras))
        return last["bare"].seconds

    def reference() -> float:
        raw.unlink(missing_ok=True)
        last["reference"] = time_reference(store_path, raw, reference_episodes)
        return last["reference"]["seconds"]

    t = alternate({"inspect": inspect, "no_cameras": bare, "reference": reference}, repeats)
    result, ref = last["inspect"], last["reference"]
    scale = result.camera_frames / max(ref["frames"], 1)
    ref_scaled = {k: t["reference"][k] * scale for k in ("min", "median")}
    slower = ratio(ref_scaled, t["inspect"])
    cameras = summary(camera_s)
    rrd = out.stat().st_size
    return {
        "frames_kind": frames, "episodes": len(result.episodes), "length": length, "cameras": len(result.cameras),
        "repeats": repeats,
        "frames": result.camera_frames, "rrd_mb": rrd / 1e6, "rrd_bytes_per_frame": rrd / result.camera_frames,
        "jpeg_bytes_per_frame": result.camera_bytes / result.camera_frames, "raw_bytes_per_frame": SIZE * SIZE * 3,
        "rrd_mb_without_cameras": no_cameras.stat().st_size / 1e6,
        "inspect_s": t["inspect"]["median"], "inspect_s_best": t["inspect"]["min"], "inspect_runs_s": t["inspect"]["runs"],
        "camera_s": cameras["median"], "camera_s_best": cameras["min"],
        "inspect_s_without_cameras": t["no_cameras"]["median"], "inspect_s_without_cameras_best": t["no_cameras"]["min"],
        "raw_rgb_rrd_mb_scaled": ref["rrd_bytes"] * scale / 1e6,
        "raw_rgb_s_scaled": ref_scaled["median"], "raw_rgb_s_scaled_best": ref_scaled["min"],
        "raw_rgb_runs_s_scaled": [round(r * scale, 6) for r in t["reference"]["runs"]],
        "raw_rgb_time_vs_inspect": slower["median"], "raw_rgb_time_vs_inspect_of_best": slower["min"],
        "raw_reference_episodes": ref["episodes"], "raw_reference_frames": ref["frames"],
    }


if __name__ == "__main__":
    import argparse

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("workdir", type=Path, nargs="?", default=Path("bench-out/inspect_images"))
    parser.add_argument("--episodes", type=int, default=100)
    parser.add_argument("--length", type=int, default=200)
    parser.add_argument("--frames", choices=("rendered", "synthetic"), default="rendered")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds of inspect and the reference")
    args = parser.parse_args()
    print(json.dumps(bench_inspect_images(args.workdir, args.episodes, args.length, args.frames,
                                          repeats=args.repeats), indent=1))
