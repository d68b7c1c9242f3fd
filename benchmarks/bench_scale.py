"""robomimic's scale: relabel stores the size of all of robomimic's Lift and Can low-dim files end to end.

robomimic's Lift is 200 PH / 300 MH / 1500 MG demos and its Can 200 / 300 / 3900: 6,400 episodes, about 934k
states. Generated tier files (Lift 4 / 6 / 30, Can 4 / 6 / 78 demos) with every demo 50 times give those
episode counts per tier; their lengths are the generated demos' (the state count is reported beside
robomimic's). Each task is one store (convert of its three tiled files), relabelled by `dtdata relabel STORE
--workers N` as a user runs it (all three rewards, fidelity checks on), a fresh process on a fresh copy of
the store, 1 and 2 workers alternating; peak memory is the largest sum of the proportional set sizes of the
relabel process and its workers (a page they share counted once), sampled every 0.1 s.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

ROBOMIMIC = {"lift": {"ph": 200, "mh": 300, "mg": 1500}, "can": {"ph": 200, "mh": 300, "mg": 3900}}
ROBOMIMIC_STATES = 934_000
SCALE = 50
BASE = {"lift": {"ph": 4, "mh": 6, "mg": 30}, "can": {"ph": 4, "mh": 6, "mg": 78}}


def _tree_rss(pid: int) -> int:
    """Bytes resident in process `pid` and all its descendants, each page shared by n of them counted 1/n
    (their proportional set sizes, Linux /proc: forked workers share most of their parent's pages)."""
    total, todo, seen = 0, [pid], set()
    while todo:
        p = todo.pop()
        if p in seen:
            continue
        seen.add(p)
        try:
            for line in Path(f"/proc/{p}/smaps_rollup").read_text().splitlines():
                if line.startswith("Pss:"):
                    total += int(line.split()[1]) * 1024
            for task in Path(f"/proc/{p}/task").iterdir():
                todo += [int(c) for c in (task / "children").read_text().split()]
        except (OSError, ValueError):
            continue
    return total


def _relabel(store: Path, work: Path, workers: int) -> dict[str, Any]:
    dst = work / f"store-w{workers}"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(store, dst)
    t0 = time.perf_counter()
    proc = subprocess.Popen([sys.executable, "-m", "dtdata.cli", "relabel", str(dst), "--workers", str(workers),
                             "--json"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    peak, done = [0], threading.Event()

    def sample() -> None:
        while not done.wait(0.1):
            peak[0] = max(peak[0], _tree_rss(proc.pid))

    sampler = threading.Thread(target=sample, daemon=True)
    sampler.start()
    out, err = proc.communicate()
    seconds = time.perf_counter() - t0
    done.set()
    sampler.join()
    if proc.returncode != 0:
        raise RuntimeError(f"relabel failed: {err.strip().splitlines()[-1:]}")
    task = json.loads(out)["tasks"][0]
    shutil.rmtree(dst, ignore_errors=True)
    return {"seconds": seconds, "peak": peak[0], "episodes": task["episodes"], "states": task["states"]}


def prepare(workdir: Path, scale: int = SCALE, base: dict[str, dict[str, int]] | None = None) -> dict[str, Path]:
    """Per task, a store of its generated tier files with every demo `scale` times (kept between runs)."""
    from benchmarks.bench_images import write_image_file
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate

    base = base or BASE
    stores = {}
    for task, sizes in base.items():
        root = workdir / task
        stamp, store = root / "prepared.json", root / "store"
        want = {"sizes": sizes, "scale": scale}
        if not (stamp.is_file() and json.loads(stamp.read_text()) == want and store.is_dir()):
            shutil.rmtree(root, ignore_errors=True)
            files = generate(GenerateConfig(out_dir=root / "data", task=task, seed=0, workers=2, **sizes)).files
            tiled = [write_image_file(files[s], root / "tiled" / files[s].name, None, scale)
                     for s in ("ph", "mh", "mg") if s in files]
            convert(ConvertConfig(tuple(tiled), store))
            shutil.rmtree(root / "tiled")
            stamp.write_text(json.dumps(want))
        stores[task] = store
    return stores


def bench_scale(workdir: Path, repeats: int = 1, scale: int = SCALE,
                base: dict[str, dict[str, int]] | None = None) -> dict[str, Any]:
    from benchmarks.timing import summary

    stores = prepare(workdir, scale, base)
    runs: dict[str, dict[int, list[dict[str, Any]]]] = {t: {1: [], 2: []} for t in stores}
    for _ in range(repeats):
        for workers in (1, 2):
            for task, store in stores.items():
                runs[task][workers].append(_relabel(store, workdir, workers))
    out: dict[str, Any] = {"repeats": repeats, "scale": scale, "tasks": {}}
    for task, by in runs.items():
        first = by[1][0]
        out["tasks"][task] = {
            "episodes": first["episodes"], "states": first["states"],
            **{f"workers_{w}": {**summary([r["seconds"] for r in rs]),
                                "peak_gb": max(r["peak"] for r in rs) / 1e9} for w, rs in by.items()}}
    tasks = out["tasks"].values()
    for w in (1, 2):
        out[f"total_{w}"] = sum(t[f"workers_{w}"]["median"] for t in tasks)
    out["episodes"] = sum(t["episodes"] for t in tasks)
    out["states"] = sum(t["states"] for t in tasks)
    out["scaling_2_vs_1"] = out["total_1"] / out["total_2"]
    return out


def section(r: dict[str, Any]) -> list[str]:
    lines = ["## robomimic's scale: relabel of every Lift and Can low-dim demo", "",
             f"Stores of robomimic's size per tier (Lift 200 / 300 / 1500, Can 200 / 300 / 3900 PH / MH / MG; "
             f"generated demos, each {r['scale']} times): {r['episodes']:,} episodes, {r['states']:,} states "
             f"(robomimic's files: about {ROBOMIMIC_STATES:,}). `dtdata relabel STORE --workers N` end to end, a "
             f"fresh process each, {r['repeats']} round(s), medians; peak memory is the largest sum over the "
             "process and its workers (proportional set sizes: a shared page counted once).", "",
             "| task | episodes | states | 1 worker s | 2 workers s | 2 vs 1 | peak memory, 2 workers |",
             "|---|---|---|---|---|---|---|"]
    for task, t in r["tasks"].items():
        one, two = t["workers_1"], t["workers_2"]
        lines.append(f"| {task} | {t['episodes']:,} | {t['states']:,} | {one['median']:.1f} | {two['median']:.1f} | "
                     f"{one['median'] / two['median']:.2f}x | {two['peak_gb']:.2f} GB |")
    lines += [f"| both | {r['episodes']:,} | {r['states']:,} | {r['total_1']:.1f} | {r['total_2']:.1f} | "
              f"{r['scaling_2_vs_1']:.2f}x | |", ""]
    return lines


if __name__ == "__main__":  # python -m benchmarks.bench_scale [WORKDIR] [REPEATS]: this section alone
    result = bench_scale(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-out/scale"),
                         repeats=int(sys.argv[2]) if len(sys.argv) > 2 else 1)
    print(json.dumps(result, indent=1))
    print("\n".join(section(result)))
