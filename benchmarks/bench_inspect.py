"""`dtdata inspect` logging speed against per-step logging, on the same hand-built store, in the same run.

The store: hand-built Lift-shaped files (tests.factories.make_file), N episodes of 200 steps, converted, given
fake relabelled rewards (dense, sparse, semi-sparse, success) and ranked by `dtdata quality`. dtdata is timed
end to end through `dtdata inspect --save` (store reads, every signal, paths, markers, text, blueprint, .rrd
written); its logging alone is reported too. The reference is the row-wise way (rr.set_time + rr.log per
step and entity, as LeRobot's viewer script does) on a few of the same episodes, scaled to 100 episodes.
"""

from __future__ import annotations

import json
import shutil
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
    convert(ConvertConfig((h5,), store_path, "mg"))
    store = Store.open(store_path)
    task = store.only_task()
    rng = np.random.default_rng(seed)
    with store.transaction() as txn:
        for entry in store.files(task):
            n = entry["steps"]
            success = rng.random(n) < 0.01
            dense = rng.random(n)
            txn.set_step_columns(entry["part"], {
                S.reward_column("dense"): pa.array(dense), S.reward_column("sparse"): pa.array(success * 1.0),
                S.reward_column("semi-sparse"): pa.array(dense + 300.0 * success), S.SUCCESS: pa.array(success),
            })
        for name in R.REWARDS:
            txn.manifest["tasks"][task]["rewards"][name] = {}
        txn.commit()
    quality(QualityConfig(store_path))
    return store_path


def time_dtdata(store_path: Path, out: Path, episodes: int) -> dict[str, Any]:
    from dtdata.pipelines.inspect import InspectConfig, run

    t0 = time.perf_counter()
    result = run(InspectConfig(store_path, max_episodes=episodes, save=out))
    seconds = time.perf_counter() - t0
    return {"episodes": len(result.episodes), "steps": result.steps, "entities": result.entities,
            "seconds": seconds, "log_seconds": result.log_seconds, "rrd_bytes": out.stat().st_size}


def time_reference(store_path: Path, out: Path, episodes: int) -> dict[str, Any]:
    """Per step and per signal: rr.set_time + rr.log of one Scalars / Points3D, as row-wise viewers do."""
    import rerun as rr

    from dtdata.io.store import Store
    from dtdata.viz import episodes as V

    store = Store.open(store_path)
    task = store.only_task()
    rows = store.episodes(task).sort("episode").head(episodes).to_dicts()
    views = V.load_views(store, task, rows, color_by=None)
    rec = rr.RecordingStream("dtdata-bench", recording_id=str(uuid.uuid4()))
    rec.save(out)
    t0 = time.perf_counter()
    for view in views:
        for i, step in enumerate(view.steps):
            rec.set_time(V.TIMELINE, sequence=int(step))
            for signal, values in view.series.items():
                rec.log(V.series_path(signal, view.key), rr.Scalars(values[i]))
            for name, positions in view.paths.items():
                rec.log(V.world_path(view.key, name), rr.Points3D(positions[i : i + 1]))
    rec.flush(blocking=True)
    rec.disconnect()
    seconds = time.perf_counter() - t0
    return {"episodes": len(views), "steps": int(sum(len(v.steps) for v in views)), "seconds": seconds}


def bench_inspect(workdir: Path, episodes: int = 100, length: int = 200, reference_episodes: int = 5) -> dict[str, Any]:
    store_path = build_store(workdir, episodes, length)
    ours = time_dtdata(store_path, workdir / "inspect.rrd", episodes)
    ref = time_reference(store_path, workdir / "reference.rrd", reference_episodes)
    per100 = 100.0 / ours["episodes"]
    ref_per100 = ref["seconds"] * 100.0 / ref["episodes"]
    return {
        "episodes": ours["episodes"], "length": length, "steps": ours["steps"], "entities": ours["entities"],
        "rrd_mb": ours["rrd_bytes"] / 1e6,
        "dtdata_s_per_100_episodes": ours["seconds"] * per100,
        "dtdata_logging_s_per_100_episodes": ours["log_seconds"] * per100,
        "reference_s_per_100_episodes": ref_per100,
        "reference_episodes_timed": ref["episodes"],
        "speedup_vs_reference": ref_per100 / (ours["log_seconds"] * per100),
    }


def inspect_section(r: dict[str, Any]) -> str:
    """The BENCHMARKS.md section for `bench_inspect`'s result."""
    return "\n".join([
        "## Inspect (logging to rerun)",
        "",
        f"Hand-built Lift store, {r['episodes']} episodes × {r['length']} steps, {r['entities']} entities "
        f"({r['rrd_mb']:.1f} MB .rrd). dtdata: `dtdata inspect --save`, columnar (`send_columns`); reference: "
        f"`rr.set_time` + `rr.log` per step and entity, timed on {r['reference_episodes_timed']} episodes.",
        "",
        "| run | seconds per 100 episodes |",
        "|---|---|",
        f"| dtdata inspect, end to end | {r['dtdata_s_per_100_episodes']:.2f} |",
        f"| dtdata inspect, logging only | {r['dtdata_logging_s_per_100_episodes']:.2f} |",
        f"| reference, per-step logging | {r['reference_s_per_100_episodes']:.2f} "
        f"({r['speedup_vs_reference']:.0f}x dtdata's logging) |",
    ])


if __name__ == "__main__":
    import sys

    res = bench_inspect(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-out/inspect"))
    print(json.dumps(res, indent=1))
    print(inspect_section(res))
