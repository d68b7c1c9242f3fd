"""The seed project's result table on generated Lift-All and Can-All (PH + MH + MG), written to RESULTS.md.

Every stage is a plain dtdata command a user could type (generate, convert, relabel, quality, train, evaluate,
compare), run one after another on both cores; one store per task is shared by all its rows. A run whose folder
holds the outcome of the same command is kept and not run again, so an interrupted reproduction resumes.

    python scripts/reproduce.py                  # the whole table (make reproduce)
    python scripts/reproduce.py --tiny --tasks lift --rows bc,dt3   # a few-minute check that it all runs
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))
from reproduce_report import write_results  # noqa: E402


@dataclass(frozen=True)
class Row:
    key: str
    label: str
    args: tuple[str, ...]
    seed: dict[str, tuple[int, int] | None] = field(default_factory=dict)  # task -> (success %, return)


def _dt(context: int, *extra: str) -> tuple[str, ...]:
    return ("--model", "dt", "--context", str(context), *extra)


# The seed's figures (Lift-All and Can-All, success % and mean semi-sparse return); Can's DT rows are its Small
# transformer's (the size trained here), its Large DT-3 reached 81% / 362.
ROWS: tuple[Row, ...] = (
    Row("bc", "Naive BC (state only)", ("--model", "bc"), {"lift": (35, 189), "can": (14, 72)}),
    Row("bc-action", "BC + previous action", ("--model", "bc-action"), {"lift": (20, 113), "can": (15, 74)}),
    Row("pbc10", "%BC 10% (by steps)", ("--model", "bc", "--top", "10%", "--by", "steps")),
    Row("pbc25", "%BC 25% (by steps)", ("--model", "bc", "--top", "25%", "--by", "steps")),
    Row("pbc40", "%BC 40% (by steps)", ("--model", "bc", "--top", "40%", "--by", "steps")),
    Row("dt1", "DT-1 (GMM)", _dt(1), {"lift": (85, 397)}),
    Row("dt3", "DT-3 (GMM)", _dt(3), {"lift": (92, 428), "can": (65, 292)}),
    Row("dt10", "DT-10 (GMM)", _dt(10), {"lift": (92, 433), "can": (57, 262)}),
    Row("dt20", "DT-20 (GMM)", _dt(20), {"lift": (94, 421), "can": (61, 278)}),
    Row("dt20-gaussian", "DT-20 Gaussian", _dt(20, "--head", "gaussian"), {"lift": (81, 386)}),
    Row("dt20-det", "DT-20 deterministic", _dt(20, "--head", "deterministic")),
    Row("dt1-ph", "DT-1 on PH only", _dt(1, "--sources", "ph"), {"lift": (100, 463)}),
)
#: %BC-25% ranked by each reward's return (the semi-sparse one is row pbc25)
RANKINGS: tuple[Row, ...] = (
    Row("pbc25-dense", "%BC 25% by dense return", ("--model", "bc", "--top", "25%", "--by", "steps", "--reward", "dense")),
    Row("pbc25-sparse", "%BC 25% by sparse return", ("--model", "bc", "--top", "25%", "--by", "steps", "--reward", "sparse")),
)
TARGETS = ("p10", "p50", "p95", "max")
#: return conditioning is checked on other seeds than the ones the best DT was picked on
CONDITIONING_SEED = 1000

FULL = {"lift": {"ph": 20, "mh": 30, "mg": 40}, "can": {"ph": 20, "mh": 30, "mg": 40}}
TINY = {"lift": {"ph": 2, "mh": 6, "mg": 3}, "can": {"ph": 2, "mh": 6, "mg": 3}}


class Runner:
    """Runs dtdata commands, logging each with its wall time; stops at the first failure."""

    def __init__(self, dtdata: list[str], log: Path) -> None:
        self.dtdata, self.log = dtdata, log
        self.timings: list[tuple[str, float]] = []

    def __call__(self, *args: str, what: str) -> str:
        cmd = [*self.dtdata, *args]
        print(f"== {what}: dtdata {' '.join(args)}", flush=True)
        t0 = time.perf_counter()
        done = subprocess.run(cmd, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        with self.log.open("a") as f:
            f.write(f"$ dtdata {' '.join(args)}\n{done.stdout}{done.stderr}[{seconds:.1f} s, exit {done.returncode}]\n")
        if done.returncode != 0:
            sys.exit(f"error: `dtdata {' '.join(args)}` failed (exit {done.returncode}): "
                     f"{(done.stderr.strip().splitlines() or ['no output'])[-1]}  (log: {self.log})")
        self.timings.append((what, seconds))
        print(f"   {seconds:.1f} s", flush=True)
        return done.stdout


def _fresh(run_dir: Path, command: list[str]) -> bool:
    """True unless `run_dir` already holds the evaluated outcome of exactly this command."""
    stamp = run_dir / "reproduce.json"
    if (run_dir / "eval.json").is_file() and stamp.is_file():
        if json.loads(stamp.read_text()).get("command") == command:
            return False
    shutil.rmtree(run_dir, ignore_errors=True)
    return True


def prepare_store(run: Runner, task: str, sizes: dict[str, int], work: Path, workers: int) -> Path:
    data, store = work / "data", work / "store"
    files = [data / f"{task}_{s}.hdf5" for s in ("ph", "mh", "mg")]
    gen = ["generate", str(data), "--task", task, "--seed", "0", "--workers", str(workers),
           *(x for s in ("ph", "mh", "mg") for x in (f"--{s}", str(sizes[s])))]
    stamp = work / "data.json"
    if not (stamp.is_file() and json.loads(stamp.read_text()) == gen and all(f.is_file() for f in files)):
        shutil.rmtree(data, ignore_errors=True)
        shutil.rmtree(store, ignore_errors=True)
        run(*gen, what=f"{task}: generate")
        stamp.write_text(json.dumps(gen))
    run("convert", *map(str, files), "--out", str(store), what=f"{task}: convert")
    run("relabel", str(store), "--workers", str(workers), what=f"{task}: relabel")
    run("quality", str(store), what=f"{task}: quality")
    return store


def train_row(run: Runner, task: str, row: Row, store: Path, runs: Path, common: list[str]) -> dict[str, Any]:
    run_dir = runs / row.key
    command = ["train", str(store), "--out", str(run_dir), *row.args, *common]
    if _fresh(run_dir, command):
        run(*command, what=f"{task}: {row.label}")
        (run_dir / "reproduce.json").write_text(json.dumps({"command": command}))
    result = json.loads(run("compare", str(run_dir), "--json", what=f"{task}: read {row.key}"))["runs"][0]
    return {"key": row.key, "label": row.label, "seed": row.seed.get(task), **result}


def conditioning(run: Runner, task: str, best: dict[str, Any], runs: Path, episodes: int, workers: int,
                 targets: list[str]) -> list[dict[str, Any]]:
    """The best DT's success and achieved return at several target returns, on seeds it was not picked on."""
    out = []
    source = Path(best["path"])
    for target in targets:
        copy = runs / f"{best['key']}@{target}"
        command = ["evaluate", str(copy), "--target-return", target, "--episodes", str(episodes),
                   "--seed", str(CONDITIONING_SEED), "--workers", str(workers), "--no-record"]
        if _fresh(copy, command):
            shutil.copytree(source, copy, ignore=shutil.ignore_patterns("rollouts", "eval.json", "reproduce.json"))
            run(*command, what=f"{task}: {best['key']} at target {target}")
            (copy / "reproduce.json").write_text(json.dumps({"command": command}))
        ev = json.loads((copy / "eval.json").read_text())
        out.append({"target": target, "target_return": ev["target_return"], "success_rate": ev["success_rate"],
                    "success_ci95": ev["success_ci95"], "return_mean": ev["return_mean"], "episodes": ev["episodes"]})
    return out


def reproduce_task(run: Runner, task: str, args: argparse.Namespace, sizes: dict[str, int]) -> dict[str, Any]:
    work = args.out / task
    t0 = time.perf_counter()
    store = prepare_store(run, task, sizes, work, args.workers)
    common = ["--steps", str(args.steps), "--eval-episodes", str(args.episodes), "--workers", str(args.workers)]
    wanted = [r for r in ROWS + RANKINGS if not args.rows or r.key in args.rows]
    rows = [train_row(run, task, r, store, work / "runs", common) for r in wanted]
    table = [r for r in rows if r["key"] in {x.key for x in ROWS}]
    ranking = [r for r in rows if r["key"] in {"pbc25", *(x.key for x in RANKINGS)}]
    dts = [r for r in table if r["model"] == "dt" and r["data"] != "ph"]
    best = max(dts, key=lambda r: (r["success_rate"], r["return_mean"]), default=None)
    cond = conditioning(run, task, best, work / "runs", args.episodes, args.workers, args.targets) if best else []
    return {"task": task, "sizes": sizes, "rows": table, "ranking": ranking, "best_dt": best and best["key"],
            "conditioning": cond, "seconds": time.perf_counter() - t0}


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], capture_output=True, text=True).stdout.strip()
        return head + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("reproduce-out"), help="work folder (data, stores, runs)")
    parser.add_argument("--results", type=Path, default=Path("RESULTS.md"))
    parser.add_argument("--tasks", default="lift,can")
    parser.add_argument("--rows", default="", help="only these row keys, comma-separated (default: all)")
    parser.add_argument("--targets", default=",".join(TARGETS), help="target returns of the conditioning check")
    parser.add_argument("--steps", type=int, default=3000, help="gradient steps per run")
    parser.add_argument("--episodes", type=int, default=50, help="seeded evaluation episodes per row")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tiny", action="store_true", help="tiny data, 20 steps, 2 episodes: checks that it runs")
    parser.add_argument("--dtdata", default=os.environ.get("DT", ""), help="dtdata command (default: this Python's)")
    args = parser.parse_args()
    args.rows = {r for r in args.rows.split(",") if r}
    args.targets = [t for t in args.targets.split(",") if t]
    unknown = args.rows - {r.key for r in ROWS + RANKINGS}
    if unknown:
        parser.error(f"unknown rows {sorted(unknown)}; rows are {[r.key for r in ROWS + RANKINGS]}")
    if args.tiny:
        args.steps, args.episodes = min(args.steps, 20), min(args.episodes, 2)
    sizes = TINY if args.tiny else FULL
    tasks = [t for t in args.tasks.split(",") if t]
    if bad := [t for t in tasks if t not in sizes]:
        parser.error(f"unknown tasks {bad}; tasks are {sorted(sizes)}")
    args.out.mkdir(parents=True, exist_ok=True)
    dtdata = args.dtdata.split() or [sys.executable, "-m", "dtdata.cli"]
    run = Runner(dtdata, args.out / "commands.log")
    commit, t0 = _commit(), time.perf_counter()
    results = [reproduce_task(run, t, args, sizes[t]) for t in tasks]
    meta = {"commit": commit, "seconds": time.perf_counter() - t0, "steps": args.steps, "episodes": args.episodes,
            "workers": args.workers, "cores": os.cpu_count(), "tiny": args.tiny, "timings": run.timings,
            "conditioning_seed": CONDITIONING_SEED}
    (args.out / "results.json").write_text(json.dumps({"meta": meta, "tasks": results}, indent=1))
    write_results(results, meta, args.results)
    print(f"wrote {args.results} ({meta['seconds'] / 60:.1f} min)")


if __name__ == "__main__":
    main()
