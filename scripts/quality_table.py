"""Quality scores judged on generated data: per task, a store of generated PH + MH + MG ("All"), every score's
Spearman ρ and AUROC against the MH operator tiers (better > okay > worse), and the success of %BC-25%
(BC on the top 25% of All's episodes by that score) in seeded evaluation episodes with 95% Wilson intervals.

    python scripts/quality_table.py OUT_DIR [--tasks lift,can] [--ph 20 --mh 30 --mg 40] [--steps 2000]
        [--eval-episodes 50] [--no-train] [--bc-scores length,jerk,return]

Writes OUT_DIR/quality_table.md and .json; prints the table as each task finishes.
"""

from __future__ import annotations

import argparse
import json
import logging
import time
from pathlib import Path
from typing import Any

ORDER = ("better", "okay", "worse")


def build_store(out: Path, task: str, sizes: dict[str, int], workers: int) -> Path:
    from dtdata.pipelines import convert, generate, relabel

    store = out / task / "store"
    if store.exists():
        return store
    files = generate.run(generate.GenerateConfig(out / task / "files", task=task, seed=0, workers=workers,
                                                 **sizes)).files
    convert.run(convert.ConvertConfig((files["ph"], files["mh"], files["mg"]), store))
    relabel.run(relabel.RelabelConfig(store, workers=workers))
    return store


def judge(store: Path, task: str) -> tuple[list[Any], list[str]]:
    from dtdata.pipelines import quality

    result = quality.run(quality.QualityConfig(store, scores=("all",), against=ORDER, task=task))
    return result.against[0].scores, result.scores[task]


def percent_bc(store: Path, runs: Path, task: str, score: str | None, args: argparse.Namespace) -> dict[str, Any]:
    from dtdata.pipelines import train

    name = score or "return.semi_sparse"
    done = runs / name / "eval.json"
    if done.exists():  # a finished run of an earlier invocation
        ev = json.loads(done.read_text())
        info = json.loads((runs / name / "run.json").read_text())
        return {"episodes": info["data"]["episodes"], "successes": ev["successes"], "of": ev["episodes"],
                "success": ev["success_rate"], "ci95": list(ev["success_ci95"])}
    config = train.TrainPipelineConfig(
        inputs=(store,), out=runs / name, model="bc", top=0.25, score=score, task=task, steps=args.steps,
        eval_episodes=args.eval_episodes, workers=args.workers, seed=0, device="cpu")
    result = train.run(config)
    ev = result.evaluation
    assert ev is not None
    return {"episodes": result.data["episodes"], "successes": ev.successes, "of": ev.episodes,
            "success": ev.success_rate, "ci95": list(ev.success_ci95)}


def _f(x: float | None) -> str:
    return "-" if x is None else f"{x:.2f}"


def table(task: str, judged: list[Any], bc: dict[str, dict[str, Any]]) -> str:
    lines = [f"### {task}: scores vs the MH operator tiers, and %BC-25% on All",
             "", "| score | ρ | AUROC | beats length | %BC-25% episodes | success | 95% CI |", "|---|---|---|---|---|---|---|"]
    for j in judged:
        r = bc.get(j.score)
        beat = "baseline" if j.score == "length" else {True: "yes", False: "no", None: "-"}[j.beats_baseline]
        cells = ["-", "-", "-"] if r is None else [
            str(r["episodes"]), f"{100 * r['success']:.0f}% ({r['successes']}/{r['of']})",
            f"{100 * r['ci95'][0]:.0f}–{100 * r['ci95'][1]:.0f}%"]
        lines.append(f"| {j.score} | {_f(j.rho)} | {_f(j.auroc)} | {beat} | " + " | ".join(cells) + " |")
    ref = bc.get("return.semi_sparse")
    if ref is not None:
        lines.append(f"| (return.semi_sparse) | | | | {ref['episodes']} | {100 * ref['success']:.0f}% "
                     f"({ref['successes']}/{ref['of']}) | {100 * ref['ci95'][0]:.0f}–{100 * ref['ci95'][1]:.0f}% |")
    return "\n".join(lines)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("out", type=Path)
    p.add_argument("--tasks", default="lift,can")
    p.add_argument("--ph", type=int, default=20)
    p.add_argument("--mh", type=int, default=30)
    p.add_argument("--mg", type=int, default=40)
    p.add_argument("--steps", type=int, default=2000)
    p.add_argument("--eval-episodes", type=int, default=50)
    p.add_argument("--workers", type=int, default=1)
    p.add_argument("--no-train", action="store_true", help="ρ and AUROC only")
    p.add_argument("--bc-scores", default=None,
                   help="comma-separated scores to run %%BC for (default: every score, then the return)")
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    report: dict[str, Any] = {"args": {k: str(v) for k, v in vars(args).items()}, "tasks": {}}
    sections = []
    for task in args.tasks.split(","):
        t0 = time.perf_counter()
        store = build_store(args.out, task, {"ph": args.ph, "mh": args.mh, "mg": args.mg}, args.workers)
        judged, names = judge(store, task)
        bc: dict[str, dict[str, Any]] = {}
        entry = {"judged": [j.__dict__ for j in judged], "bc": bc}
        report["tasks"][task] = entry
        wanted = [*names, None] if args.bc_scores is None else [
            None if s == "return" else s for s in args.bc_scores.split(",")]
        for score in ([] if args.no_train else wanted):
            bc[score or "return.semi_sparse"] = percent_bc(store, args.out / task / "runs", task, score, args)
            (args.out / "quality_table.json").write_text(json.dumps(report, indent=1))
        entry["seconds"] = round(time.perf_counter() - t0, 1)
        sections.append(table(task, judged, bc))
        print(sections[-1], flush=True)
        (args.out / "quality_table.md").write_text("\n\n".join(sections) + "\n")
        (args.out / "quality_table.json").write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
