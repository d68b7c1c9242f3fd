"""The seed project's result table on generated Lift-All and Can-All (PH + MH + MG), written to RESULTS.md.

Data at robomimic's tier proportions: Lift 20 / 30 / 150 PH / MH / MG demos (robomimic's 200 / 300 / 1500 at a
tenth), Can 20 / 30 / 390 (its 200 / 300 / 3900). Every row is trained with 3 seeds (`--seed 0, 1, 2`) and each
run is evaluated on the same 50 episodes, env seeds 100000-100049: a range used for nothing but this table (the
sizes, budgets and learning rate were chosen on seeds 0-49 and 1000-1049 in earlier tables). Training length
follows the data: BUDGET epochs of the row's training steps, within MIN_STEPS and the task's MAX_STEPS (a bound
on cost that no row of the full table reaches: Lift-All's 10 epochs are 3,501 steps, Can-All's 15,547).

Every stage is a plain dtdata command a user could type (generate, convert, relabel, quality, train, evaluate),
run one after another on both cores; one store per task is shared by all its rows. A run whose folder holds the
outcome of the same command is kept and not run again, so an interrupted reproduction resumes; each command's
wall time is kept beside its run (`reproduce.json`), so the time of a table finished over several sittings is
the sum of its commands' (their CPU seconds are kept too: on a busy machine wall time overstates the cost).
Each finished run's records (its stamp, run.json, eval.json, metrics.parquet) are also copied to RECORDS
(`results/` for the whole table, committed beside RESULTS.md), and so are the stamps of the store's stages: a
later sitting on another machine takes a run from there instead of training it again, prepares a task's store only
when a command needs it, and every figure in RESULTS.md can be traced to its run's eval.json.
The records keep no checkpoint: when the return-conditioning check needs the best DT's first-seed model and only
its records are here, that run is trained again with its recorded command, and the check stops unless the new
run's evaluation equals the record episode for episode.
Rows are run in order of what the findings need first (RUN_ORDER); `--report` writes RESULTS.md from the runs
finished so far without running anything.

    python scripts/reproduce.py                        # the whole table (make reproduce)
    python scripts/reproduce.py --report               # RESULTS.md from the runs finished so far
    python scripts/reproduce.py --quick                # 1 seed, 20 episodes, a quarter of the budget (QUICK=1)
    python scripts/reproduce.py --tiny --tasks lift --rows bc,dt3   # a few-minute check that it all runs
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shutil
import subprocess
import sys
import time
from collections.abc import Callable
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


# The seed's figures (Lift-All and Can-All, success % and mean semi-sparse return); its DT took the previous
# action ([s_t, a_{t-1}, R̂_t]); Can's DT rows are its Small transformer's (the size trained here), its Large DT-3
# reached 81% / 362.
ROWS: tuple[Row, ...] = (
    Row("bc", "Naive BC (state only)", ("--model", "bc"), {"lift": (35, 189), "can": (14, 72)}),
    Row("bc-action", "BC + previous action", ("--model", "bc-action"), {"lift": (20, 113), "can": (15, 74)}),
    Row("pbc10", "%BC 10% (by steps)", ("--model", "bc", "--top", "10%", "--by", "steps")),
    Row("pbc25", "%BC 25% (by steps)", ("--model", "bc", "--top", "25%", "--by", "steps")),
    Row("pbc40", "%BC 40% (by steps)", ("--model", "bc", "--top", "40%", "--by", "steps")),
    Row("dt1", "DT-1 (GMM)", _dt(1), {"lift": (85, 397)}),
    Row("dt3", "DT-3 (GMM)", _dt(3), {"lift": (92, 428), "can": (65, 292)}),
    Row("dt20", "DT-20 (GMM)", _dt(20), {"lift": (94, 421), "can": (61, 278)}),
    Row("dt20-gaussian", "DT-20 Gaussian", _dt(20, "--head", "gaussian"), {"lift": (81, 386)}),
    Row("dt3-prev", "DT-3 with the previous action (the seed's layout)", _dt(3, "--prev-action"),
        {"lift": (92, 428), "can": (65, 292)}),
    Row("dt1-ph", "DT-1 on PH only", _dt(1, "--sources", "ph"), {"lift": (100, 463)}),
)
#: rows no finding of the seed's rests on (DT-10 and a deterministic head): only with --extras, to keep the table
#: within its time
EXTRAS: tuple[Row, ...] = (
    Row("dt10", "DT-10 (GMM)", _dt(10), {"lift": (92, 433), "can": (57, 262)}),
    Row("dt20-det", "DT-20 deterministic", _dt(20, "--head", "deterministic")),
)
#: %BC-25% ranked by each reward's return (the semi-sparse one is row pbc25); only with --rankings
RANKINGS: tuple[Row, ...] = (
    Row("pbc25-dense", "%BC 25% by dense return", ("--model", "bc", "--top", "25%", "--by", "steps", "--reward", "dense")),
    Row("pbc25-sparse", "%BC 25% by sparse return", ("--model", "bc", "--top", "25%", "--by", "steps", "--reward", "sparse")),
)
#: the order rows are trained in, so that an unfinished table holds what the findings need first
RUN_ORDER = ("bc", "dt3", "dt3-prev", "pbc10", "dt20", "dt1", "bc-action", "dt20-gaussian", "dt1-ph", "pbc25",
             "pbc40", "dt10", "dt20-det", "pbc25-dense", "pbc25-sparse")
#: what a finished run keeps in RECORDS (not its checkpoint or rollouts)
RECORD_FILES = ("reproduce.json", "run.json", "eval.json", "metrics.parquet")
TARGETS = ("p10", "p50", "p95", "max")
SEEDS = (0, 1, 2)
EVAL_SEED = 100_000  # the table's evaluation episodes: env seeds EVAL_SEED .. EVAL_SEED + episodes - 1
#: return conditioning is checked on other seeds than the ones the best DT was picked on
CONDITIONING_SEED = 200_000
#: the training length rule: BUDGET epochs of the row's training steps, within [MIN_STEPS, MAX_STEPS[task]].
#: Can's bound was 4000 at first, 2.6 of its 10 epochs: DT-3 reached 0/4/68% there (results/can-4000-steps)
BUDGET, MIN_STEPS = 10.0, 1500
MAX_STEPS = {"lift": 4000, "can": 16000}
CHECKPOINT = "checkpoint.pt"

FULL = {"lift": {"ph": 20, "mh": 30, "mg": 150}, "can": {"ph": 20, "mh": 30, "mg": 390}}
#: --tiny: the fewest demos with every tier in "All" (MH needs one per operator, six)
TINY = {"lift": {"ph": 1, "mh": 6, "mg": 1}, "can": {"ph": 1, "mh": 6, "mg": 1}}


class Runner:
    """Runs dtdata commands, logging each with its wall and CPU time; stops at the first failure.

    Commands are stamped with the work folder written as `$OUT`, so a run recorded under one --out is found again
    under another; with `dry` (--report) nothing is run and unfinished steps are skipped."""

    def __init__(self, dtdata: list[str], out: Path, records: Path | None, dry: bool = False) -> None:
        self.dtdata, self.out, self.records, self.dry = dtdata, out, records, dry
        self.log = out / "commands.log"
        self.timings: list[tuple[str, float]] = []
        self.cpu = 0.0
        self.commit = _commit()  # stamped beside each run it trains

    def __call__(self, *args: str, what: str) -> tuple[float, float]:
        cmd = [*self.dtdata, *args]
        print(f"== {what}: dtdata {' '.join(args)}", flush=True)
        t0, c0 = time.perf_counter(), _children_cpu()
        done = subprocess.run(cmd, capture_output=True, text=True)
        seconds, cpu = time.perf_counter() - t0, _children_cpu() - c0
        with self.log.open("a") as f:
            f.write(f"$ dtdata {' '.join(args)}\n{done.stdout}{done.stderr}[{seconds:.1f} s, {cpu:.1f} s CPU, "
                    f"exit {done.returncode}]\n")
        if done.returncode != 0:
            sys.exit(f"error: `dtdata {' '.join(args)}` failed (exit {done.returncode}): "
                     f"{(done.stderr.strip().splitlines() or ['no output'])[-1]}  (log: {self.log})")
        print(f"   {seconds:.1f} s ({cpu:.1f} s CPU)", flush=True)
        return seconds, cpu

    def portable(self, command: list[str]) -> list[str]:
        return [c.replace(str(self.out), "$OUT") for c in command]

    def local(self, command: list[str]) -> list[str]:
        """A stamped (portable) command for this work folder."""
        return [c.replace("$OUT", str(self.out)) for c in command]

    def record_of(self, folder: Path) -> Path | None:
        if self.records is None:
            return None
        try:
            return self.records / folder.relative_to(self.out)
        except ValueError:
            return None


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _matches(stamp: Path, command: list[str]) -> dict[str, Any] | None:
    if stamp.is_file():
        saved = json.loads(stamp.read_text())
        if saved.get("command") == command:
            return saved
    return None


def _here(run: Runner, folder: Path, command: list[str], product: str) -> dict[str, Any] | None:
    """The finished command's stamp if this work folder holds its `product`."""
    return _matches(folder / "reproduce.json", run.portable(command)) if (folder / product).exists() else None


def _recorded(run: Runner, folder: Path, command: list[str], product: str = "reproduce.json") -> dict[str, Any] | None:
    """The finished command's stamp if RECORDS hold its `product` (by default only the stamp, all that RECORDS keep
    of a data stage)."""
    record = run.record_of(folder)
    if record is None or not (record / product).exists():
        return None
    return _matches(record / "reproduce.json", run.portable(command))


def _done(run: Runner, folder: Path, command: list[str], product: str) -> dict[str, Any] | None:
    """The finished command's stamp if `folder` holds its `product`, restoring the folder from RECORDS when only
    they hold it; else None (and a clean folder)."""
    if saved := _here(run, folder, command, product):
        return saved
    if (record := run.record_of(folder)) is not None and (saved := _recorded(run, folder, command, product)):
        shutil.rmtree(folder, ignore_errors=True)
        shutil.copytree(record, folder)
        return saved
    if not run.dry:
        shutil.rmtree(folder, ignore_errors=True)
    return None


def _stamp(run: Runner, folder: Path, command: list[str], seconds: float, cpu: float, keep: bool,
           extra: dict[str, Any] | None = None) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    (folder / "reproduce.json").write_text(json.dumps({"command": run.portable(command), "seconds": seconds,
                                                       "cpu_seconds": cpu, "commit": run.commit, **(extra or {})}))
    record = run.record_of(folder) if keep else None
    if record is not None:  # staged beside and renamed into place, as the runs themselves are
        staging = record.with_name(record.name + ".staging")
        shutil.rmtree(staging, ignore_errors=True)
        staging.mkdir(parents=True)
        for name in RECORD_FILES:
            if (folder / name).is_file():
                shutil.copy2(folder / name, staging / name)
        shutil.rmtree(record, ignore_errors=True)
        staging.rename(record)


def step(run: Runner, folder: Path, command: list[str], product: str, what: str, keep: bool = False,
         before: Callable[[], dict[str, Any] | None] | None = None) -> bool:
    """Run `command` (after `before()`, when given) unless `folder` (or RECORDS, for a kept step) already holds
    its finished product; whether it is finished (with --report, unfinished steps are skipped). What `before`
    returns goes into the stamp; its "retrained" entry, a command run only so that this one could, is counted
    with it in every sitting (restore_checkpoint)."""
    saved = _done(run, folder, command, product)
    if saved is None:
        if run.dry:
            return False
        extra = (before() if before is not None else None) or {}
        seconds, cpu = run(*command, what=what)
        _stamp(run, folder, command, seconds, cpu, keep, extra)
        saved = {"seconds": seconds, "cpu_seconds": cpu, **extra}
    if retrained := saved.get("retrained"):
        run.timings.append((retrained["what"], float(retrained["seconds"])))
        run.cpu += float(retrained["cpu_seconds"])
    run.timings.append((what, float(saved.get("seconds", 0.0))))
    run.cpu += float(saved.get("cpu_seconds", 0.0))
    return True


class Store:
    """A task's store, prepared (generate, convert, relabel, quality) only when a command needs it: a sitting
    whose every run is finished, here or in RECORDS, generates nothing. Each stage's stamp is kept in RECORDS too
    (not its data), so the table's time counts the stages once, whichever sitting or machine ran them."""

    def __init__(self, run: Runner, task: str, sizes: dict[str, int], work: Path, workers: int) -> None:
        self.run, self.task, self.path, self.ready = run, task, work / "store", False
        data, self.prep = work / "data", work / "prepared"
        gen = ["generate", str(data), "--task", task, "--seed", "0", "--workers", str(workers),
               *(x for s in ("ph", "mh", "mg") for x in (f"--{s}", str(sizes[s])))]
        files = [str(data / f"{task}_{s}.hdf5") for s in ("ph", "mh", "mg")]
        self.stages = [(data, gen, f"{task}_mg.hdf5", "generate"),
                       *((self.prep / verb, command, "reproduce.json", verb) for verb, command in (
                           ("convert", ["convert", *files, "--out", str(self.path)]),
                           ("relabel", ["relabel", str(self.path), "--workers", str(workers)]),
                           ("quality", ["quality", str(self.path)])))]

    def ensure(self) -> None:
        """Run the stages from the first whose outcome this work folder lacks (RECORDS hold no data), and every
        one after it; from new data or a new conversion, on a fresh store."""
        if self.ready or self.run.dry:
            return
        first = next((i for i, (folder, command, product, _) in enumerate(self.stages)
                      if (i > 0 and not self.path.is_dir()) or _here(self.run, folder, command, product) is None),
                     len(self.stages))
        if first <= 1:  # generate or convert runs again: the store and the stages after it are stale
            shutil.rmtree(self.path, ignore_errors=True)
            shutil.rmtree(self.prep, ignore_errors=True)
        for folder, command, _, verb in self.stages[first:]:
            shutil.rmtree(folder, ignore_errors=True)
            seconds, cpu = self.run(*command, what=f"{self.task}: {verb}")
            _stamp(self.run, folder, command, seconds, cpu, keep=True)
        self.ready = True

    def timings(self) -> list[tuple[str, float, float]]:
        """Each stage's wall and CPU seconds, from its stamp here or in RECORDS (none for a stage never run)."""
        out = []
        for folder, command, product, verb in self.stages:
            saved = _here(self.run, folder, command, product) or _recorded(self.run, folder, command)
            if saved is not None:
                out.append((f"{self.task}: {verb}", float(saved.get("seconds", 0.0)), float(saved.get("cpu_seconds", 0.0))))
        return out


def train_row(run: Runner, task: str, row: Row, store: Store, runs: Path, common: list[str],
              seeds: tuple[int, ...]) -> dict[str, Any] | None:
    """The row trained and evaluated once per seed; its per-seed runs and their group summary (None when no
    seed's run is finished, with --report)."""
    from dtdata.pipelines import compare

    folders = []
    for seed in seeds:
        run_dir = runs / row.key / f"seed{seed}"
        command = ["train", str(store.path), "--out", str(run_dir), *row.args, "--seed", str(seed), *common]
        if step(run, run_dir, command, "eval.json", f"{task}: {row.label} (seed {seed})", keep=True,
                before=store.ensure):
            folders.append(run_dir)
    if not folders:
        return None
    result = compare.run(compare.CompareConfig(tuple(folders)))
    (group,) = result.groups
    first = result.rows[0]
    return {"key": row.key, "label": row.label, "seed": row.seed.get(task), "data": first.data,
            "episodes": first.episodes, "steps": first.steps, "train_steps": [r.train_steps for r in result.rows],
            "model": first.model, "context": first.context, "paths": [str(p) for p in folders],
            "seeds": list(group.summary.seeds), "success_rates": list(group.summary.success_rates),
            "success_mean": group.summary.success_mean, "success_ci95": list(group.summary.success_ci95),
            "return_mean": group.summary.return_mean, "eval_episodes": group.summary.episodes}


def _episodes(evaluation: dict[str, Any]) -> list[tuple[Any, ...]]:
    return [(r["seed"], r["success"], r["success_step"], r["length"], r["return"]) for r in evaluation["rows"]]


def restore_checkpoint(run: Runner, store: Store, source: Path, what: str) -> dict[str, Any]:
    """A run taken from RECORDS has no checkpoint (they keep none): train it again with its recorded command,
    which must give its recorded evaluation episode for episode (training and evaluation are deterministic on
    one machine), or stop. Its time, as the step `what`, for the stamp of the evaluation that needed it."""
    saved = json.loads((source / "reproduce.json").read_text())
    recorded = json.loads((source / "eval.json").read_text())
    command = run.local(saved["command"])
    restored = source.with_name(source.name + ".retrain")
    shutil.rmtree(restored, ignore_errors=True)
    command[command.index("--out") + 1] = str(restored)
    store.ensure()
    seconds, cpu = run(*command, what=what)
    again = json.loads((restored / "eval.json").read_text())
    if _episodes(again) != _episodes(recorded):
        differ = sum(a != b for a, b in zip(_episodes(again), _episodes(recorded), strict=True))
        sys.exit(f"error: {source}: trained again, its evaluation differs from its record in {differ} of "
                 f"{len(recorded['rows'])} episodes (success {again['success_rate']:.0%} against "
                 f"{recorded['success_rate']:.0%}): the conditioning check needs the recorded model")
    shutil.copy2(restored / CHECKPOINT, source / CHECKPOINT)
    shutil.rmtree(restored)
    return {"what": what, "seconds": seconds, "cpu_seconds": cpu}


def conditioning(run: Runner, task: str, store: Store, best: dict[str, Any], runs: Path, episodes: int, workers: int,
                 targets: list[str], horizon: int | None = None) -> list[dict[str, Any]]:
    """The best DT's success and achieved return at several target returns (its first seed's run), on
    episodes it was not picked on. When that run came from RECORDS, which keep no checkpoint, it is trained
    again first (restore_checkpoint)."""
    out = []
    source = Path(best["paths"][0])
    for target in targets:
        copy = runs / f"{best['key']}@{target}"
        command = ["evaluate", str(copy), "--target-return", target, "--episodes", str(episodes),
                   "--seed", str(CONDITIONING_SEED), "--workers", str(workers), "--no-record",
                   *(["--eval-horizon", str(horizon)] if horizon else [])]

        def prepare(copy: Path = copy) -> dict[str, Any]:
            extra = {}
            if not (source / CHECKPOINT).is_file():
                extra["retrained"] = restore_checkpoint(run, store, source, f"{task}: {best['key']} seed "
                                                                     f"{best['seeds'][0]} trained again for its checkpoint")
            shutil.copytree(source, copy, ignore=shutil.ignore_patterns("rollouts", "eval.json", "reproduce.json"))
            return extra

        if not step(run, copy, command, "eval.json", f"{task}: {best['key']} at target {target}", keep=True,
                    before=prepare):
            continue  # --report: not evaluated yet
        ev = json.loads((copy / "eval.json").read_text())
        out.append({"target": target, "target_return": ev["target_return"], "success_rate": ev["success_rate"],
                    "success_ci95": ev["success_ci95"], "return_mean": ev["return_mean"], "episodes": ev["episodes"]})
    return out


def budget_args(args: argparse.Namespace, task: str) -> list[str]:
    if args.steps is not None:
        return ["--steps", str(args.steps)]
    cap = args.max_steps if args.max_steps is not None else MAX_STEPS[task]
    if args.quick:
        cap //= 4
    return ["--epochs", f"{args.epochs:g}", "--min-steps", str(args.min_steps), "--max-steps", str(cap)]


def reproduce_task(run: Runner, task: str, args: argparse.Namespace, sizes: dict[str, int]) -> dict[str, Any]:
    work = args.out / task
    start = len(run.timings)
    store = Store(run, task, sizes, work, args.workers)
    budget = budget_args(args, task)
    common = [*budget, "--eval-episodes", str(args.episodes), "--eval-seed", str(args.eval_seed),
              "--workers", str(args.workers), *(["--eval-horizon", str(args.horizon)] if args.horizon else [])]
    optional = (EXTRAS if args.extras else ()) + (RANKINGS if args.rankings else ())
    wanted = [r for r in ROWS + EXTRAS + RANKINGS if r in ROWS + optional or r.key in args.rows]
    wanted = [r for r in wanted if not args.rows or r.key in args.rows]
    trained = {r.key: train_row(run, task, r, store, work / "runs", common, args.seeds)
               for r in sorted(wanted, key=lambda r: RUN_ORDER.index(r.key))}
    rows = [trained[r.key] for r in wanted if trained[r.key] is not None]  # in the table's order
    table = [r for r in rows if r["key"] in {x.key for x in ROWS + EXTRAS}]
    ranking = [r for r in rows if r["key"] in {"pbc25", *(x.key for x in RANKINGS)}]
    dts = [r for r in table if r["model"] == "dt" and r["data"] != "ph"]
    best = max(dts, key=lambda r: (r["success_mean"], r["return_mean"]), default=None)
    cond = conditioning(run, task, store, best, work / "runs", args.episodes, args.workers, args.targets,
                        args.horizon) if best else []
    stages = store.timings()  # first in the time table, as they ran first
    run.timings[start:start] = [(what, seconds) for what, seconds, _ in stages]
    run.cpu += sum(cpu for *_, cpu in stages)
    seconds = sum(s for _, s in run.timings[start:])
    missing = [r.label for r in wanted if trained[r.key] is None or len(trained[r.key]["seeds"]) < len(args.seeds)]
    return {"task": task, "sizes": sizes, "budget": budget, "rows": table, "ranking": ranking, "best_dt": best and best["key"],
            "conditioning": cond, "seconds": seconds, "unfinished": missing}


def _commit() -> str:
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, check=True).stdout.strip()
        # the table's own outputs (RESULTS*, results/) do not count: the report rewrites them
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", ".", ":!RESULTS*",
                                ":!results"], capture_output=True, text=True).stdout.strip()
        return head + (" (with uncommitted changes)" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path(os.environ.get("REPRODUCE_OUT", "reproduce-out")),
                        help="work folder (data, stores, runs); default $REPRODUCE_OUT or reproduce-out")
    parser.add_argument("--results", type=Path, default=None,
                        help="the report (default RESULTS.md; with --quick or --tiny OUT/RESULTS.md)")
    parser.add_argument("--tasks", default="lift,can")
    parser.add_argument("--rows", default="", help="only these row keys, comma-separated (default: all)")
    parser.add_argument("--rankings", action="store_true", help="also %%BC-25%% ranked by dense and sparse return")
    parser.add_argument("--extras", action="store_true", help="also DT-10 and DT-20 with a deterministic head")
    parser.add_argument("--seeds", default=",".join(map(str, SEEDS)), help="training seeds of every row")
    parser.add_argument("--targets", default=",".join(TARGETS), help="target returns of the conditioning check")
    parser.add_argument("--epochs", type=float, default=BUDGET, help="training length: epochs of the row's data")
    parser.add_argument("--min-steps", type=int, default=MIN_STEPS)
    parser.add_argument("--max-steps", type=int, default=None,
                        help=f"the most training steps of any row (default per task: {MAX_STEPS})")
    parser.add_argument("--steps", type=int, default=None, help="a fixed number of gradient steps instead")
    parser.add_argument("--episodes", type=int, default=50, help="seeded evaluation episodes per run")
    parser.add_argument("--eval-seed", type=int, default=EVAL_SEED)
    parser.add_argument("--horizon", type=int, default=None,
                        help="steps per evaluation episode (default: the sources', as dtdata evaluate)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--quick", action="store_true",
                        help="1 seed, 20 episodes, a quarter of the training budget: a first look (65 min on 2 cores)")
    parser.add_argument("--tiny", action="store_true", help="tiny data, 20 steps, 2 episodes of 60 steps: checks that it runs")
    parser.add_argument("--records", type=Path, default=None,
                        help="where each finished run's records are kept and taken from (default results/ for the "
                             "whole table; none with --quick or --tiny)")
    parser.add_argument("--report", action="store_true",
                        help="run nothing: RESULTS.md from the runs finished so far (in OUT or RECORDS)")
    parser.add_argument("--dtdata", default=os.environ.get("DT", ""), help="dtdata command (default: this Python's)")
    args = parser.parse_args()
    args.rows = {r for r in args.rows.split(",") if r}
    args.targets = [t for t in args.targets.split(",") if t]
    args.seeds = tuple(int(s) for s in args.seeds.split(",") if s)
    unknown = args.rows - {r.key for r in ROWS + EXTRAS + RANKINGS}
    if unknown:
        parser.error(f"unknown rows {sorted(unknown)}; rows are {[r.key for r in ROWS + EXTRAS + RANKINGS]}")
    if args.quick:
        args.seeds, args.episodes = args.seeds[:1], min(args.episodes, 20)
        args.epochs, args.min_steps = args.epochs / 4, args.min_steps // 4  # and the step cap: budget_args
    if args.tiny:
        args.steps, args.episodes, args.seeds = min(args.steps or 20, 20), min(args.episodes, 2), args.seeds[:2]
        args.horizon = min(args.horizon or 60, 60)  # an untrained policy fails: every episode runs to the horizon
    args.results = args.results or (args.out / "RESULTS.md" if args.quick or args.tiny else Path("RESULTS.md"))
    sizes = TINY if args.tiny else FULL
    tasks = [t for t in args.tasks.split(",") if t]
    if bad := [t for t in tasks if t not in sizes]:
        parser.error(f"unknown tasks {bad}; tasks are {sorted(sizes)}")
    if args.records is None and not (args.quick or args.tiny):
        args.records = Path("results")
    args.out.mkdir(parents=True, exist_ok=True)
    dtdata = args.dtdata.split() or [sys.executable, "-m", "dtdata.cli"]
    run = Runner(dtdata, args.out, args.records, dry=args.report)
    commit, t0 = run.commit, time.perf_counter()
    results = [reproduce_task(run, t, args, sizes[t]) for t in tasks]
    meta = {"commit": commit, "sitting_seconds": time.perf_counter() - t0,
            "seconds": sum(s for _, s in run.timings), "cpu_seconds": run.cpu, "budget": {r["task"]: r["budget"] for r in results}, "episodes": args.episodes, "horizon": args.horizon,
            "eval_seed": args.eval_seed, "seeds": list(args.seeds), "workers": args.workers, "cores": os.cpu_count(),
            "tiny": args.tiny, "quick": args.quick, "timings": run.timings, "conditioning_seed": CONDITIONING_SEED}
    (args.out / "results.json").write_text(json.dumps({"meta": meta, "tasks": results}, indent=1))
    write_results(results, meta, args.results)
    print(f"wrote {args.results} ({meta['seconds'] / 60:.1f} min of commands)")


if __name__ == "__main__":
    main()
