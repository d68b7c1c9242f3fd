"""convert throughput beside a plain h5py read of the same file (the floor: reading every dataset once)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path
from typing import Any

import h5py


def plain_h5py_read(path: Path) -> int:
    """Read every dataset of every demo into memory; returns the number of steps."""
    steps = 0
    arrays: list = []

    def read(_name: str, obj: h5py.HLObject) -> None:  # returning a value would stop visititems
        if isinstance(obj, h5py.Dataset):
            arrays.append(obj[()])

    with h5py.File(path, "r") as h5:
        for name in h5["data"]:
            grp = h5["data"][name]
            grp.visititems(read)
            steps += grp["actions"].shape[0]
            arrays.clear()
    return steps


def bench_convert(files: list[Path], workdir: Path, repeats: int = 3) -> dict[str, Any]:
    from dtdata.pipelines.convert import ConvertConfig, run

    size = sum(f.stat().st_size for f in files)
    best_read = best_convert = float("inf")
    steps = 0
    for _ in range(repeats):  # alternating, best of each: the machines are shared
        t0 = time.perf_counter()
        steps = sum(plain_h5py_read(f) for f in files)
        best_read = min(best_read, time.perf_counter() - t0)
        out = workdir / "convert-store"
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        run(ConvertConfig(tuple(files), out))
        best_convert = min(best_convert, time.perf_counter() - t0)
    store_bytes = sum(p.stat().st_size for p in (workdir / "convert-store").rglob("*") if p.is_file())
    return {
        "files": ", ".join(f.name for f in files),
        "steps": steps,
        "hdf5_MB": size / 1e6,
        "store_MB": store_bytes / 1e6,
        "h5py_read_s": best_read,
        "h5py_read_steps_per_s": steps / best_read,
        "convert_s": best_convert,
        "convert_steps_per_s": steps / best_convert,
        "convert_MB_per_s": size / 1e6 / best_convert,
        "convert_time_vs_plain_read": best_convert / best_read,
    }
