"""`dtdata inspect` logging speed against per-step logging, on the same hand-built store, in the same run.

The store: hand-built Lift-shaped files (tests.factories.make_file), N episodes of 200 steps, converted, given
fake relabelled rewards (dense, sparse, semi-sparse, success) and ranked by `dtdata quality`. dtdata is timed
end to end as a user runs it: `dtdata inspect --save` in a fresh process, from start to exit (imports, store
reads, every signal, paths, markers, text, blueprint, the .rrd written and closed); its logging alone is
reported too. The reference is the row-wise way (rr.set_time + rr.log per step and entity, as LeRobot's
viewer script does) on the same episodes, also a fresh process timed to exit with its recording closed.
The two alternate for `repeats` rounds; min and median of each.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
import uuid
from pathlib import Path
from typing import Any

import numpy as np


def build_store(workdir: Path, episodes: int = 100, length: int = 200, seed: int = 0) -> Path:
    """A store of `episodes` × `length` steps with fake dense/sparse/semi-sparse rewards and quality columns."""
    import pyarrow as pa

    from dtdata import rewards as R
    from dtdata import schemas as S
    from dtdata.io.store import Store
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from dtdata.pipelines.quality import QualityConfig
    from dtdata.pipelines.quality import run as quality
    from tests.factories import make_file

    workdir.mkdir(parents=True, exist_ok=True)
    h5 = make_file(workdir / "bench_mg.hdf5", n_demos=episodes, lengths=[length] * episodes, seed=seed)
    store_path = workdir / "store"
    shutil.rmtree(store_path, ignore_errors=True)
    convert(ConvertConfig((h5,), store_path, source="mg"))
    store = Store.open(store_path)
    task = store.only_task()
    rng = np.random.default_rng(seed)
    with store.transaction() as txn:
        for entry in store.files(task):
            n = entry.steps
            success = rng.random(n) < 0.01
            dense = rng.random(n)
            txn.set_step_columns(entry.part, {
                S.reward_column("dense"): pa.array(dense), S.reward_column("sparse"): pa.array(success * 1.0),
                S.reward_column("semi-sparse"): pa.array(dense + 300.0 * success), S.SUCCESS: pa.array(success),
            })
        for name in R.REWARDS:
            txn.manifest["tasks"][task]["rewards"][name] = {}
        txn.commit()
    quality(QualityConfig(store_path))
    return store_path


def time_dtdata(store_path: Path, out: Path, episodes: int) -> tuple[float, dict[str, Any]]:
    """`dtdata inspect --save` as a user runs it: a fresh process from start to exit (imports, store reads,
    logging, closing the recording), and its --json summary."""
    out.unlink(missing_ok=True)
    seconds, stdout = _timed([sys.executable, "-m", "dtdata.cli", "inspect", str(store_path), "--max-episodes",
                              str(episodes), "--save", str(out), "--json"])
    doc = json.loads(stdout)
    return seconds, {"episodes": len(doc["episodes"]), "steps": doc["steps"], "entities": doc["entities"],
                     "log_seconds": doc["log_seconds"], "rrd_bytes": out.stat().st_size}


def reference_inspect(store_path: Path, out: Path, episodes: int) -> dict[str, Any]:
    """Per step and per signal: rr.set_time + rr.log of one Scalars / Points3D, as row-wise viewers do; the
    same episodes dtdata shows, read the same way, and the recording closed."""
    import rerun as rr

    from dtdata.io.store import Store
    from dtdata.viz import episodes as V

    store = Store.open(store_path)
    task = store.only_task()
    rows = store.episodes(task).sort("episode").head(episodes).to_dicts()
    views = V.load_views(store, task, rows, color_by=None)
    rec = rr.RecordingStream("dtdata-bench", recording_id=str(uuid.uuid4()))
    rec.save(out)
    for view in views:
        for i, step in enumerate(view.steps):
            rec.set_time(V.TIMELINE, sequence=int(step))
            for signal, values in view.series.items():
                rec.log(V.series_path(signal, view.key), rr.Scalars(values[i]))
            for name, positions in view.paths.items():
                rec.log(V.world_path(view.key, name), rr.Points3D(positions[i : i + 1]))
    rec.flush(blocking=True)
    rec.disconnect()
    return {"episodes": len(views), "steps": int(sum(len(v.steps) for v in views))}


def time_reference(store_path: Path, out: Path, episodes: int) -> tuple[float, dict[str, Any]]:
    """The reference in a fresh process from start to exit, as dtdata is timed."""
    out.unlink(missing_ok=True)
    seconds, stdout = _timed([sys.executable, "-m", "benchmarks.bench_inspect", "--reference", str(store_path),
                              str(out), str(episodes)])
    return seconds, json.loads(stdout)


def _timed(cmd: list[str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, done.stdout


def bench_inspect(workdir: Path, episodes: int = 100, length: int = 200, repeats: int = 3) -> dict[str, Any]:
    """dtdata and the reference on the same `episodes`, each end to end in its own process, `repeats`
    alternating rounds; min and median of each."""
    from benchmarks.timing import alternate, ratio

    store_path = build_store(workdir, episodes, length)
    info: dict[str, Any] = {}

    def ours() -> float:
        seconds, info["dtdata"] = time_dtdata(store_path, workdir / "inspect.rrd", episodes)
        return seconds

    def reference() -> float:
        seconds, info["reference"] = time_reference(store_path, workdir / "reference.rrd", episodes)
        return seconds

    t = alternate({"dtdata": ours, "reference": reference}, repeats)
    d = info["dtdata"]
    assert (info["reference"]["episodes"], info["reference"]["steps"]) == (d["episodes"], d["steps"])
    per100 = 100.0 / d["episodes"]
    speedup = ratio(t["reference"], t["dtdata"])
    return {
        "episodes": d["episodes"], "length": length, "steps": d["steps"], "entities": d["entities"],
        "rrd_mb": d["rrd_bytes"] / 1e6, "repeats": repeats,
        "dtdata_s_per_100_episodes": t["dtdata"]["median"] * per100,
        "dtdata_s_per_100_episodes_best": t["dtdata"]["min"] * per100,
        "dtdata_logging_s_per_100_episodes": d["log_seconds"] * per100,
        "reference_s_per_100_episodes": t["reference"]["median"] * per100,
        "reference_s_per_100_episodes_best": t["reference"]["min"] * per100,
        "speedup_vs_reference": speedup["median"],
        "speedup_vs_reference_of_best": speedup["min"],
    }


def inspect_section(r: dict[str, Any]) -> str:
    """The BENCHMARKS.md section for `bench_inspect`'s result."""
    return "\n".join([
        "## Inspect (logging to rerun)",
        "",
        f"Hand-built Lift store, {r['episodes']} episodes × {r['length']} steps, {r['entities']} entities "
        f"({r['rrd_mb']:.1f} MB .rrd). dtdata: `dtdata inspect --save`, columnar (`send_columns`); reference: "
        f"`rr.set_time` + `rr.log` per step and entity, on the same {r['episodes']} episodes. Both are timed as "
        f"a user runs them: a fresh process from start to exit (imports, store reads, logging, closing the "
        f"recording), {r['repeats']} alternating rounds.",
        "",
        "| run | seconds per 100 episodes, median | best |",
        "|---|---|---|",
        f"| dtdata inspect (CLI), end to end | {r['dtdata_s_per_100_episodes']:.2f} | "
        f"{r['dtdata_s_per_100_episodes_best']:.2f} |",
        f"| reference, per-step logging, end to end | {r['reference_s_per_100_episodes']:.2f} | "
        f"{r['reference_s_per_100_episodes_best']:.2f} |",
        f"| ratio | {r['speedup_vs_reference']:.1f}x | {r['speedup_vs_reference_of_best']:.1f}x |",
        "",
        f"dtdata's logging alone (its own timer, last round): {r['dtdata_logging_s_per_100_episodes']:.2f} s "
        "per 100 episodes.",
    ])


if __name__ == "__main__":
    if sys.argv[1:2] == ["--reference"]:  # one fresh process per timed run: see time_reference
        print(json.dumps(reference_inspect(Path(sys.argv[2]), Path(sys.argv[3]), int(sys.argv[4]))))
        sys.exit(0)
    workdir = Path(sys.argv[1] if len(sys.argv) > 1 else "bench-out/inspect")
    args = [int(a) for a in sys.argv[2:5]]  # episodes, length, repeats
    res = bench_inspect(workdir, *args)
    print(json.dumps(res, indent=1))
    print(inspect_section(res))
