"""RESULTS.md (and one figure per task) from the figures scripts/reproduce.py gathered
(also: `python scripts/reproduce_report.py results.json [RESULTS.md]`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any

from dtdata.stats import Verdict, compare_groups


def _pct(rate: float | None) -> str:
    return "—" if rate is None else f"{100 * rate:.0f}%"


def _ci(ci: Any) -> str:
    return "—" if not ci else f"[{100 * ci[0]:.0f}–{100 * ci[1]:.0f}]"


def _num(x: float | None, fmt: str = ".0f") -> str:
    return "—" if x is None else format(x, fmt)


def _seed(seed: Any) -> str:
    return "—" if not seed else f"{seed[0]}% / {seed[1]}"


def _steps(r: dict[str, Any]) -> str:
    steps = sorted(set(r.get("train_steps", [])))
    return "/".join(map(str, steps)) or "—"


def _rows_table(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| row | trained on | episodes / steps | gradient steps | success per seed | mean | 95% CI | mean return "
           "| seed (success / return) |", "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        per_seed = " ".join(_pct(x) for x in r["success_rates"])
        out.append(f"| {r['label']} | {r['data']} | {r['episodes']} / {r['steps']} | {_steps(r)} | {per_seed} "
                   f"| {_pct(r['success_mean'])} | {_ci(r['success_ci95'])} | {_num(r.get('return_mean'))} "
                   f"| {_seed(r.get('seed'))} |")
    return out


def _said(v: Verdict) -> str:
    return v.verdict if v.p is None else f"{v.verdict} (p = {v.p:.2g})"


def _holds(v: Verdict, expected: str) -> str:
    """holds (the test finds the seed's direction), level (no difference found), fails (the other direction)."""
    if v.verdict in ("level", "no verdict"):
        return v.verdict
    return "holds" if v.verdict == expected else "fails"


#: the seed's findings: (text, row a, row b, the direction the seed reports for a against b)
FINDINGS = (
    ("DT-All far above BC-All (DT-20 against naive BC)", "dt20", "bc", "above"),
    ("DT-All far above BC-All (DT-3 against naive BC)", "dt3", "bc", "above"),
    ("GMM above Gaussian (DT-20)", "dt20", "dt20-gaussian", "above"),
    ("context helps (DT-20 against DT-1)", "dt20", "dt1", "above"),
    ("context helps (DT-3 against DT-1)", "dt3", "dt1", "above"),
    ("%BC 10% above naive BC", "pbc10", "bc", "above"),
    ("%BC 10% below DT-20", "pbc10", "dt20", "below"),
    ("%BC 25% above naive BC", "pbc25", "bc", "above"),
    ("%BC 25% below DT-20", "pbc25", "dt20", "below"),
    ("%BC 40% above naive BC", "pbc40", "bc", "above"),
    ("%BC 40% below DT-20", "pbc40", "dt20", "below"),
    ("the previous action hurts BC (naive BC against BC + previous action)", "bc", "bc-action", "above"),
    ("the previous action hurts DT (DT-3 against DT-3 with it)", "dt3", "dt3-prev", "above"),
)


def findings(task: dict[str, Any]) -> list[str]:
    k = {r["key"]: r for r in task["rows"]}
    out = []
    for text, a, b, expected in FINDINGS:
        if a in k and b in k:
            v = compare_groups(k[a]["success_rates"], k[b]["success_rates"])
            out.append(f"- {text}: **{_holds(v, expected)}**: {k[a]['label']} {_pct(k[a]['success_mean'])} "
                       f"against {k[b]['label']} {_pct(k[b]['success_mean'])}, {_said(v)}.")
    ctx = [key for key in ("dt1", "dt3", "dt10", "dt20") if key in k]
    if len(ctx) > 1:
        out.append("- context length (K: mean success): " + " → ".join(
            f"{k[c]['context']}: {_pct(k[c]['success_mean'])}" for c in ctx) + ".")
    return out


def figure(task: dict[str, Any], path: Path) -> Path | None:
    """Mean success with its interval per row, each seed's run as a dot, the seed's figure as a cross."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        print("matplotlib is missing (pip install -e '.[results]'): no figure", file=sys.stderr)
        return None
    rows = task["rows"][::-1]
    fig, ax = plt.subplots(figsize=(7.5, 0.42 * len(rows) + 1.2))
    for y, r in enumerate(rows):
        mean, (lo, hi) = 100 * r["success_mean"], r["success_ci95"]
        ax.barh(y, mean, color="#9ecae1", height=0.6)
        ax.errorbar(mean, y, xerr=[[mean - 100 * lo], [100 * hi - mean]], fmt="none", ecolor="#08519c", capsize=3)
        ax.plot([100 * x for x in r["success_rates"]], [y] * len(r["success_rates"]), "o", ms=3, color="#08306b")
        if r.get("seed"):
            ax.plot(r["seed"][0], y, "x", ms=8, mew=2, color="#d62728")
    ax.set_yticks(range(len(rows)), [r["label"] for r in rows], fontsize=8)
    ax.set_xlim(0, 100)
    ax.set_xlabel("success %\n(bar: mean of the seeds, line: 95% CI, dots: each seed, red x: the seed project's)",
                  fontsize=8)
    ax.set_title(f"{task['task'].capitalize()}-All, generated at robomimic's tier proportions", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110, bbox_inches="tight")  # the long labels stay inside the picture
    plt.close(fig)
    return path


#: notes under a task's table: what it was run with before (its records kept in results/), and what was measured
#: outside the table to explain a row
NOTES = {"can": (
    "Can's first runs were capped at 4000 gradient steps, 2.6 of their 10 epochs (Can-All has 99,498 steps): naive BC "
    "reached 4 / 6 / 4% over its 3 seeds, DT-3 0 / 4 / 68%, DT-3 with the previous action 0% (seed 0), on the same "
    "evaluation episodes. Their records are in results/can-4000-steps; the cap is now 16,000, so every Can row "
    "trains its 10 epochs.",
    "Can's PH-only row is far from robomimic's Can PH level (90% or more); the head holds it back, not the steps or "
    "the data size. All on env seeds 2000–2019, a range this table never uses, DT-1 at training seed 0: on this "
    "table's 20 PH demos, 6,000 steps got 1/20 against the row's 1,500 steps' 4/20. On a Can PH set of its own "
    "(`dtdata generate --task can --ph 100 --mh 0 --mg 0 --seed 7`, the table's budget rule) the GMM head got 1/20 "
    "on the first 20 demos and 2/20 on all 100; `--head deterministic` got 18/20 on the same 20 demos (15/20 on all "
    "100, and 6/20 there with training seed 1); the GMM policy's failures stop at reaching the can. On Can-All one seed of DT-3 got 15/20 on those env seeds with the GMM head and 10/20 with a "
    "deterministic one, so GMM stays the default; DT-20 deterministic is among the `--extras` rows, not run here.")}


def write_results(tasks: list[dict[str, Any]], meta: dict[str, Any], path: Path) -> None:
    seeds = ", ".join(map(str, meta["seeds"]))
    first, last = meta["eval_seed"], meta["eval_seed"] + meta["episodes"] - 1
    lines = ["# Results: the seed's table on generated Lift-All and Can-All", "",
             "Written by `make reproduce` (scripts/reproduce.py); every figure below comes from the runs it made, each "
             "one's records kept under results/ (or --records).", "",
             f"- report written at commit {meta['commit']} (each run's commit is in its reproduce.json where it "
             f"records one); {meta['seconds'] / 60:.1f} min of command time on {meta['cores']} cores "
             f"(summed over sittings when resumed; {meta.get('cpu_seconds', 0) / 3600:.1f} CPU-hours)"
             + (" (**--tiny: a check that it runs, not results**)" if meta.get("tiny") else "")
             + (" (**QUICK: one seed, a quarter of the budget: a first look, not the table**)" if meta.get("quick") else ""),
             "- each row: `dtdata train STORE BUDGET --seed S` plus the row's options (BUDGET per task, below: "
             "epochs of the row's own training steps, at batch 64, within a step range), for "
             f"training seeds S = {seeds}; each run evaluated on the same {meta['episodes']} episodes, env seeds "
             f"{first}–{last}"
             + (f" of {meta['horizon']} steps" if meta.get("horizon") else "") + ", used for nothing but this table.",
             "- success per seed, their mean, and a 95% interval over training seeds and episodes (hierarchical "
             "bootstrap: seeds resampled, then each drawn seed's episodes; dtdata.stats); returns are semi-sparse "
             "(r_t + d_t·max(H − t, 0)), as the seed's.",
             "- findings: Welch's t-test on the per-seed success rates, two-sided, α = 0.05 (`dtdata compare`): "
             "**holds** when it finds the seed's direction, **level** when it finds no difference, **fails** when "
             "it finds the other direction.",
             "- the seed's figures: its slides (Lift-All; Can-All with its Small transformer where it has one, the "
             "size trained here; its Large DT-3 reached 81% / 362 on Can); its DT took the previous action.", ""]
    missing = [t.capitalize() for t in ("lift", "can") if t not in {task["task"] for task in tasks}]
    if missing and not (meta.get("tiny") or meta.get("quick")):
        lines += [f"**Not run yet: {' and '.join(f'{t}-All' for t in missing)}** (`python scripts/reproduce.py "
                  f"--tasks {','.join(t.lower() for t in missing)}` adds {'it' if len(missing) == 1 else 'them'}; "
                  "the runs already here are kept).", ""]
    for task in tasks:
        sizes = ", ".join(f"{s.upper()} {n}" for s, n in task["sizes"].items())
        name = task["task"].capitalize()
        lines += [f"## {name}-All", "",
                  f"Generated data: {sizes} demos (`dtdata generate --seed 0`), one store; "
                  f"{task['seconds'] / 60:.1f} min of command time for this task. BUDGET: "
                  f"`{' '.join(task['budget'])}`.", ""]
        picture = figure(task, path.parent / f"RESULTS-{task['task']}.png")
        if picture:
            lines += [f"![{name}-All: success per row]({picture.name})", ""]
        lines += [*_rows_table(task["rows"]), ""]
        if task.get("unfinished"):
            lines += ["Not finished yet (rows without all their seeds): " + "; ".join(task["unfinished"]) + ".", ""]
        if task["task"] in NOTES and not (meta.get("tiny") or meta.get("quick")):
            lines += [line for note in NOTES[task["task"]] for line in (note, "")]
        if task["conditioning"]:
            lines += [f"### Return conditioning ({task['best_dt']}, the best DT above, its seed-{meta['seeds'][0]} run; "
                      f"episodes from seed {meta['conditioning_seed']}, not those it was picked on)", "",
                      "| target | target return | success | Wilson 95% | achieved mean return |", "|---|---|---|---|---|"]
            lines += [f"| {c['target']} | {c['target_return']:.0f} | {_pct(c['success_rate'])} | "
                      f"{_ci(c['success_ci95'])} | {c['return_mean']:.0f} |" for c in task["conditioning"]]
            lines.append("")
        if len(task["ranking"]) > 1:
            lines += ["### Which return picks the best %BC data (%BC 25% by steps)", "", *_rows_table(task["ranking"]), ""]
        found = findings(task) or ["- none yet: no finding has both of its rows run."]
        lines += ["### The seed's findings here", "", *found, ""]
    lines += ["## Time per command (summed over sittings)", "", "| command | seconds |", "|---|---|"]
    lines += [f"| {what} | {s:.0f} |" for what, s in meta["timings"]]
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    data = json.loads(Path(sys.argv[1]).read_text())
    write_results(data["tasks"], data["meta"], Path(sys.argv[2] if len(sys.argv) > 2 else "RESULTS.md"))
