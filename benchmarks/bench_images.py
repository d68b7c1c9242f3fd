"""Image-scale stores: peak RSS and wall time of each command, as a user runs it, on an image file and one 4x larger.

The file is the generated Lift MG file (120 demos by default) with two 84x84x3 uint8 cameras added to every
step's obs (`agentview_image`, `robot0_eye_in_hand_image`; uncompressed, as robomimic's extraction writes
them). The 4x file holds every demo four times (new names, new frames). Every command is a fresh process under
`/usr/bin/time -v`: peak RSS is its "Maximum resident set size", wall time its elapsed time.

Frames: rendering ~14k frames per camera costs 15+ min on CPU, so a few keyframes per camera are rendered
(MuJoCo offscreen, the demo's own model and states) and every step shows its nearest keyframe shifted by
(t mod 8) pixels, with each pixel's lowest bit drawn at random. The pixels are real renders and the random
bit keeps compression from doing better than on real camera frames (which have sensor-free but
step-to-step-varying pixels). Where nothing can render, synthetic frames stand in and the results say so.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

CAMERAS = {"agentview": "agentview_image", "robot0_eye_in_hand": "robot0_eye_in_hand_image"}
SIZE = 84


def keyframes(src: Path, n: int = 8) -> tuple[dict[str, np.ndarray], str]:
    """`n` rendered frames per camera at states spread over the first demo, and how they were made."""
    import h5py

    with h5py.File(src, "r") as h5:
        env_args = json.loads(h5["data"].attrs["env_args"])
        demo = h5["data"]["demo_0"]
        xml, states = demo.attrs["model_file"], demo["states"][()]
    picks = np.linspace(0, len(states) - 1, n).astype(int)
    try:
        from dtdata.sim import env as E

        out = {}
        for camera, key in CAMERAS.items():
            env = E.make_env(env_args, render=True, camera=camera, image_size=SIZE)
            E.restore_model(env, xml)
            frames = []
            for t in picks:
                E.set_state(env, states[t])
                frames.append(E.render_frame(env, camera, SIZE))
            env.close()
            out[key] = np.stack(frames)
        return out, f"{n} rendered keyframes per camera"
    except Exception as exc:  # no GL on this machine: synthetic scenes instead
        rng = np.random.default_rng(0)
        smooth = rng.integers(0, 256, (n, SIZE // 4, SIZE // 4, 3), dtype=np.uint8)
        frames = smooth.repeat(4, axis=1).repeat(4, axis=2)
        return {key: frames for key in CAMERAS.values()}, f"synthetic keyframes (rendering failed: {exc})"


def step_frames(keys: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """(n, 84, 84, 3) frames: the nearest keyframe, shifted by t mod 8 pixels, random lowest bit."""
    t = np.arange(n)
    frames = keys[(t * len(keys)) // max(n, 1)]
    for s in range(1, 8):
        sel = t % 8 == s
        frames[sel] = np.roll(frames[sel], s, axis=2)
    return frames ^ rng.integers(0, 2, frames.shape, dtype=np.uint8)


def write_image_file(src: Path, dst: Path, keys: dict[str, np.ndarray] | None, repeat: int = 1,
                     seed: int = 0) -> Path:
    """`src` with every demo `repeat` times (demo_<r*N+i>) and, given keyframes, camera frames in obs."""
    import h5py

    rng = np.random.default_rng(seed)
    dst.parent.mkdir(parents=True, exist_ok=True)
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        for k, v in a.attrs.items():
            b.attrs[k] = v
        names = sorted(a["data"], key=lambda s: int(s.split("_")[1]))
        data = b.create_group("data")
        for k, v in a["data"].attrs.items():
            data.attrs[k] = v
        data.attrs["total"] = int(a["data"].attrs.get("total", 0)) * repeat
        rename = {}
        for r in range(repeat):
            for i, name in enumerate(names):
                new = f"demo_{r * len(names) + i}"
                rename.setdefault(name, []).append(new)
                a.copy(a["data"][name], data, name=new)
                if keys:
                    n = a["data"][name]["actions"].shape[0]
                    for key, k in keys.items():
                        data[new]["obs"].create_dataset(key, data=step_frames(k.copy(), n, rng))
        if "mask" in a:
            mask = b.create_group("mask")
            for k, v in a["mask"].items():
                mask.create_dataset(k, data=np.array([m.encode() for x in v[()] for m in rename[x.decode()]]))
    return dst


_RSS = re.compile(r"Maximum resident set size \(kbytes\): (\d+)")
_CPU = re.compile(r"(User|System) time \(seconds\): ([\d.]+)")


def timed(cmd: list[str], cwd: Path) -> dict[str, float]:
    """Peak RSS (GB) and wall time (s) of one fresh process, started with no writes of an earlier one pending
    (os.sync first: the disk's write-back of the last command's gigabytes would land on this one)."""
    os.sync()
    t0 = time.perf_counter()
    proc = subprocess.run(["/usr/bin/time", "-v", *cmd], cwd=cwd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    cpu = dict(_CPU.findall(proc.stderr))
    return {"rss_GB": int(_RSS.search(proc.stderr).group(1)) / 1e6, "wall_s": wall,
            "user_s": float(cpu["User"]), "sys_s": float(cpu["System"])}


def memory_backing(src: Path, workdir: Path, rounds: int = 3, idle_s: float = 5.0) -> dict[str, Any]:
    """What writing `src`'s bytes costs into memory freed just before against memory freed `idle_s` earlier.

    A virtual machine that reports free memory back to its host (virtio free page reporting, a balloon) has
    the host take it back within seconds; writing into it again faults every page in from the host. The two
    `cp` times show how much of a write-heavy command's wall time this machine adds that way: about the same
    on a machine whose memory stays its own."""
    from benchmarks.timing import alternate

    src, copy = src.resolve(), workdir.resolve() / "backing-probe.bin"
    subprocess.run(["cp", str(src), str(copy)], check=True)  # the memory to free

    def cp_after(wait: float) -> Callable[[], float]:
        def side() -> float:
            copy.unlink()
            os.sync()
            time.sleep(wait)
            return timed(["cp", str(src), str(copy)], workdir)["wall_s"]
        return side

    runs = alternate({"just_freed": cp_after(0.0), "freed_before": cp_after(idle_s)}, rounds)
    copy.unlink()
    return {"just_freed_s": runs["just_freed"]["median"], "freed_before_s": runs["freed_before"]["median"],
            "idle_s": idle_s, "rounds": rounds}


def _dtdata(*args: str) -> list[str]:
    return [sys.executable, "-m", "dtdata.cli", *args]


def _row_groups(store: Path) -> dict[str, Any]:
    import pyarrow.parquet as pq

    out: dict[str, Any] = {}
    for kind in ("steps", "frames"):
        files = sorted((store / "lift" / kind).rglob("*.parquet"))
        groups = [pf.metadata.row_group(i) for pf in map(pq.ParquetFile, files) for i in range(pf.num_row_groups)]
        out[f"{kind}_row_groups"] = len(groups)
        out[f"{kind}_max_row_group_MB"] = max((g.total_byte_size for g in groups), default=0) / 1e6
        out[f"{kind}_MB_on_disk"] = sum(f.stat().st_size for f in files) / 1e6
    return out


def bench_size(mg: Path, keys: dict[str, np.ndarray], repeat: int, workdir: Path, repeats: int = 3) -> dict[str, Any]:
    """Every command on the image file that repeats `mg` `repeat` times, and relabel on its image-free twin."""
    workdir.mkdir(parents=True, exist_ok=True)
    images = write_image_file(mg, workdir / "lift_mg.hdf5", keys, repeat)
    plain = write_image_file(mg, workdir / "plain" / "lift_mg.hdf5", None, repeat) if repeat > 1 else mg
    store, bare, run = workdir / "store", workdir / "store-no-images", workdir / "run"
    for old in (store, bare, run):  # every command measured on a fresh store, as a first run makes it
        shutil.rmtree(old, ignore_errors=True)
    read = f"from benchmarks.bench_convert import plain_h5py_read; plain_h5py_read(__import__('pathlib').Path({str(images)!r}))"
    root = Path(__file__).resolve().parents[1]
    r: dict[str, Any] = {"hdf5_MB": images.stat().st_size / 1e6}
    copy = workdir / "copy.hdf5"  # what writing as many bytes costs here: a bound for any convert that writes them

    def convert() -> dict[str, float]:
        shutil.rmtree(store, ignore_errors=True)
        return timed(_dtdata("convert", str(images), "--out", str(store)), root)

    def file_copy() -> dict[str, float]:
        copy.unlink(missing_ok=True)
        return timed(["cp", str(images), str(copy)], root)

    # the two the convert target compares: alternating rounds, medians (the store of the last convert stays).
    # The plain cp, for scale only, has rounds of its own after them, so that its gigabytes of writes do not
    # fall between the two compared.
    rounds = [{"h5py_read": timed([sys.executable, "-c", read], root), "convert": convert()} for _ in range(repeats)]
    copies = [{"file_copy": file_copy()} for _ in range(repeats)]
    copy.unlink(missing_ok=True)
    for name, runs in (("h5py_read", rounds), ("file_copy", copies), ("convert", rounds)):
        walls = [x[name]["wall_s"] for x in runs]
        mid = sorted(range(len(walls)), key=walls.__getitem__)[len(walls) // 2]  # the median round
        r[name] = {"rss_GB": max(x[name]["rss_GB"] for x in runs), "wall_s": walls[mid],
                   "user_s": runs[mid][name]["user_s"], "sys_s": runs[mid][name]["sys_s"],
                   "wall_s_best": min(walls), "wall_s_rounds": walls}
    r["relabel"] = timed(_dtdata("relabel", str(store), "--reward", "all"), root)
    r["quality"] = timed(_dtdata("quality", str(store)), root)
    r["info"] = timed(_dtdata("info", str(store)), root)
    r["train"] = timed(_dtdata("train", str(store), "--model", "bc", "--steps", "10", "--eval-episodes", "1",
                               "--out", str(run)), root)
    timed(_dtdata("convert", str(plain), "--out", str(bare)), root)
    r["relabel_no_images"] = timed(_dtdata("relabel", str(bare), "--reward", "all"), root)
    r.update(_row_groups(store))
    import h5py

    with h5py.File(images, "r") as h5:
        r["episodes"] = len(h5["data"])
        r["steps"] = int(sum(h5["data"][d]["actions"].shape[0] for d in h5["data"]))
    return r


def bench_images(workdir: Path, demos: int = 120, scale: int = 4, seed: int = 0, repeats: int = 5) -> dict[str, Any]:
    """The image-store table at 1x and `scale`x, with what the targets ask of it."""
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate

    workdir.mkdir(parents=True, exist_ok=True)
    mg = workdir / "data" / "lift_mg.hdf5"
    if not mg.exists():
        generate(GenerateConfig(out_dir=workdir / "data", task="lift", ph=0, mh=0, mg=demos, seed=seed))
    keys, how = keyframes(mg)
    out: dict[str, Any] = {"frames": how, "repeats": repeats, "sizes": {}}
    for repeat in (1, scale):
        out["sizes"][f"{repeat}x"] = bench_size(mg, keys, repeat, workdir / f"x{repeat}", repeats)
    out["memory_backing"] = memory_backing(workdir / f"x{scale}" / "lift_mg.hdf5", workdir)
    return out


COMMANDS = ("h5py_read", "file_copy", "convert", "relabel", "quality", "info", "train", "relabel_no_images")
REFERENCES = ("h5py_read", "file_copy")


def report(r: dict[str, Any], row_group_MB: float = 128 * 2**20 / 1e6) -> str:
    """The table at each size, then each target met or missed."""
    sizes = r["sizes"]
    head = "| command | " + " | ".join(f"{k}: peak RSS GB | {k}: wall s" for k in sizes) + " |"
    lines = [f"Frames: {r['frames']}.", ""]
    lines += [" · ".join(f"{k}: {s['episodes']} episodes, {s['steps']:,} steps, {s['hdf5_MB']:,.0f} MB of HDF5, "
                         f"frames in {s['frames_row_groups']} row groups (largest {s['frames_max_row_group_MB']:.0f} "
                         f"MB)" for k, s in sizes.items()), ""]
    lines += [head, "|---|" + "---|---|" * len(sizes)]
    for c in COMMANDS:
        if all(c in s for s in sizes.values()):
            lines.append(f"| {c} | " + " | ".join(f"{s[c]['rss_GB']:.2f} | {s[c]['wall_s']:.1f}"
                                                 for s in sizes.values()) + " |")
    for k, s in sizes.items():
        if "wall_s_rounds" in s["convert"]:
            lines += ["", f"{k}, each round in order (s): " + "; ".join(
                f"{c} " + " ".join(f"{w:.2f}" for w in s[c]["wall_s_rounds"]) for c in ("h5py_read", "convert",
                                                                                       "file_copy"))]
    lines += ["", "CPU seconds of the median round (user + system), beside its wall time:", "",
              "| command | " + " | ".join(f"{k}: wall s | {k}: user s | {k}: system s" for k in sizes) + " |",
              "|---|" + "---|---|---|" * len(sizes)]
    for c in ("h5py_read", "convert", "file_copy"):
        if all("user_s" in s.get(c, {}) for s in sizes.values()):
            lines.append(f"| {c} | " + " | ".join(f"{s[c]['wall_s']:.2f} | {s[c]['user_s']:.2f} | {s[c]['sys_s']:.2f}"
                                                 for s in sizes.values()) + " |")
    backing = r.get("memory_backing")
    if backing:
        lines += ["", f"This machine's memory: a `cp` of the {list(sizes)[-1]} file into memory freed just before "
                  f"takes {backing['just_freed_s']:.2f} s, into memory freed {backing['idle_s']:.0f} s before "
                  f"{backing['freed_before_s']:.2f} s (medians of {backing['rounds']}; "
                  "`memory_backing` in benchmarks/bench_images.py). A ratio well above 1 means the host takes "
                  "freed memory back and every command that writes pays to fault it in again."]
    lines += ["", "| target | measured | |", "|---|---|---|"]
    bound = 1.0 + row_group_MB / 1e3
    for k, s in sizes.items():
        worst = max((c for c in COMMANDS if c not in REFERENCES and c in s), key=lambda c: s[c]["rss_GB"])
        rss = s[worst]["rss_GB"]
        lines.append(f"| {k}: peak RSS <= {bound:.2f} GB (1 GB + one row group) | {rss:.2f} GB ({worst}) | "
                     f"{'met' if rss <= bound else 'missed'} |")
        rel = s["relabel"]["wall_s"] / s["relabel_no_images"]["wall_s"]
        lines.append(f"| {k}: relabel with images / without <= 1.3 | {rel:.2f} | {'met' if rel <= 1.3 else 'missed'} |")
        conv = s["h5py_read"]["wall_s"] / s["convert"]["wall_s"]
        lines.append(f"| {k}: convert speed / plain h5py read >= 0.5 | {conv:.2f} | "
                     f"{'met' if conv >= 0.5 else 'missed'} |")
        if "file_copy" in s:  # not a target: what the disk allows a command that writes the file's bytes
            lines.append(f"| {k}: (for scale) a plain `cp` of the HDF5 file / plain h5py read | "
                         f"{s['h5py_read']['wall_s'] / s['file_copy']['wall_s']:.2f} | |")
    first, last = list(sizes.values())[0], list(sizes.values())[-1]
    for c in (c for c in COMMANDS[1:-1] if c not in REFERENCES):
        growth = last[c]["rss_GB"] / first[c]["rss_GB"]
        lines.append(f"| {c}: peak RSS {list(sizes)[-1]} / {list(sizes)[0]} (must not grow with the store) | "
                     f"{growth:.2f} | {'met' if growth <= 1.25 else 'missed'} |")
    return "\n".join(lines)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("bench-out/images"))
    parser.add_argument("--demos", type=int, default=120)
    parser.add_argument("--scale", type=int, default=4)
    args = parser.parse_args()
    results = bench_images(args.workdir, args.demos, args.scale)
    (args.workdir / "results.json").write_text(json.dumps(results, indent=1))
    print(report(results))


if __name__ == "__main__":
    main()
