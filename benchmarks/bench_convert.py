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
    from benchmarks.timing import alternate
    from dtdata.pipelines.convert import ConvertConfig, run

    size = sum(f.stat().st_size for f in files)
    steps = sum(plain_h5py_read(f) for f in files)
    out = workdir / "convert-store"

    def read() -> float:
        t0 = time.perf_counter()
        plain_h5py_read_all(files)
        return time.perf_counter() - t0

    def convert() -> float:
        shutil.rmtree(out, ignore_errors=True)
        t0 = time.perf_counter()
        run(ConvertConfig(tuple(files), out))
        return time.perf_counter() - t0

    t = alternate({"read": read, "convert": convert}, repeats)  # alternating rounds: the machines are shared
    store_bytes = sum(p.stat().st_size for p in out.rglob("*") if p.is_file())
    r, c = t["read"], t["convert"]
    return {
        "files": ", ".join(f.name for f in files),
        "steps": steps,
        "repeats": repeats,
        "hdf5_MB": size / 1e6,
        "store_MB": store_bytes / 1e6,
        "h5py_read_s": r["median"],
        "h5py_read_s_best": r["min"],
        "h5py_read_steps_per_s": steps / r["median"],
        "convert_s": c["median"],
        "convert_s_best": c["min"],
        "convert_steps_per_s": steps / c["median"],
        "convert_MB_per_s": size / 1e6 / c["median"],
        "convert_time_vs_plain_read": c["median"] / r["median"],
        "convert_time_vs_plain_read_of_best": c["min"] / r["min"],
    }


def plain_h5py_read_all(files: list[Path]) -> int:
    return sum(plain_h5py_read(f) for f in files)
