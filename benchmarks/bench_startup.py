"""Start-up of the env-building commands with and without the compiled-model cache (dtdata.sim.model_cache).

On a small generated Lift store (bench_eval's: 2 PH + 4 MG episodes and a run trained on it for 20 steps), each
command is run as a user runs it, a fresh process each time, timed from start to exit:

- relabel: `dtdata relabel STORE --workers 1` on a fresh copy of the converted store;
- obs: `dtdata obs STORE --workers 1` (low-dim keys) on a fresh copy of the relabelled store;
- evaluate: `dtdata evaluate RUN --episodes 1 --eval-horizon 5 --workers 1 --no-record`;
- train: `dtdata train STORE --model bc --steps 1 --eval-episodes 1 --eval-horizon 5 --workers 1`.

"off" runs with DTDATA_MODEL_CACHE=0 (every model compiled: MuJoCo's first compile in a process decodes every
mesh and texture); "warm" with a cache folder that one untimed run of the same command filled (what every run
after a user's first one meets). The sides alternate for `repeats` rounds; medians and minimums per side.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from benchmarks.bench_eval import prepare
from benchmarks.timing import alternate, ratio


def _commands(paths: dict[str, Path], scratch: Path) -> dict[str, tuple[list[str], Path | None, Path | None]]:
    """name -> (dtdata arguments, store copied to `target` before each run (or None), target)."""
    return {
        "relabel": (["relabel", str(scratch / "relabel"), "--workers", "1"], paths["raw"], scratch / "relabel"),
        "obs": (["obs", str(scratch / "obs"), "--workers", "1"], paths["store"], scratch / "obs"),
        "evaluate": (["evaluate", str(paths["run"]), "--episodes", "1", "--eval-horizon", "5", "--workers", "1",
                      "--no-record"], None, None),
        "train": (["train", str(paths["store"]), "--model", "bc", "--steps", "1", "--eval-episodes", "1",
                   "--eval-horizon", "5", "--workers", "1", "--out", str(scratch / "train")], None, scratch / "train"),
    }


def _side(args: list[str], source: Path | None, target: Path | None, env: dict[str, str]):
    def run() -> float:
        if target is not None:
            shutil.rmtree(target, ignore_errors=True)
        if source is not None:
            shutil.copytree(source, target)
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-m", "dtdata.cli", *args], check=True, capture_output=True, env=env)
        return time.perf_counter() - t0
    return run


def bench_startup(workdir: Path, repeats: int = 3) -> dict[str, Any]:
    paths = prepare(workdir / "data")
    scratch, cache = workdir / "scratch", workdir / "cache"
    shutil.rmtree(cache, ignore_errors=True)
    base = {**os.environ, "OMP_NUM_THREADS": "1"}
    off = {**base, "DTDATA_MODEL_CACHE": "0"}
    warm = {**base, "DTDATA_MODEL_CACHE": "1", "DTDATA_CACHE_DIR": str(cache)}
    out: dict[str, Any] = {"repeats": repeats, "commands": {}}
    for name, (args, source, target) in _commands(paths, scratch).items():
        _side(args, source, target, warm)()  # fills the cache with this command's models
        sides = alternate({"off": _side(args, source, target, off), "warm": _side(args, source, target, warm)},
                          repeats)
        out["commands"][name] = {"command": "dtdata " + " ".join(a.replace(str(workdir), "WORK") for a in args),
                                 **sides, "speedup": ratio(sides["off"], sides["warm"]),
                                 "saved_s": sides["off"]["median"] - sides["warm"]["median"]}
    out["cache_mb"] = sum(f.stat().st_size for f in cache.rglob("*.mjb")) / 2**20
    out["models"] = len(list(cache.rglob("*.mjb")))
    return out


def section(r: dict[str, Any]) -> list[str]:
    lines = ["## Start-up: the compiled-model cache", "",
             "Each env-building command on a small generated Lift store (2 PH + 4 MG episodes), a fresh process "
             "per run timed from start to exit: with the cache off (`DTDATA_MODEL_CACHE=0`: every model compiled) "
             f"and warm (filled by one earlier run of the same command); {r['repeats']} alternating rounds. The "
             f"warm cache held {r['models']} models, {r['cache_mb']:.0f} MiB.", "",
             "| command | off, median s | warm, median s | saved | ratio (median) | ratio (best) |",
             "|---|---|---|---|---|---|"]
    for c in r["commands"].values():
        lines.append(f"| `{c['command']}` | {c['off']['median']:.2f} | {c['warm']['median']:.2f} | "
                     f"{c['saved_s']:.2f} s | {c['speedup']['median']:.2f}x | {c['speedup']['min']:.2f}x |")
    return [*lines, ""]


if __name__ == "__main__":  # python -m benchmarks.bench_startup [WORKDIR] [REPEATS]: this section alone
    import sys as _sys

    result = bench_startup(Path(_sys.argv[1] if len(_sys.argv) > 1 else "bench-out/startup"),
                           repeats=int(_sys.argv[2]) if len(_sys.argv) > 2 else 3)
    print("\n".join(section(result)))
