"""RESULTS.md from the figures scripts/reproduce.py gathered (also: `python scripts/reproduce_report.py results.json`)."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any


def _pct(rate: float | None) -> str:
    return "—" if rate is None else f"{100 * rate:.0f}%"


def _ci(ci: Any) -> str:
    return "—" if not ci else f"[{100 * ci[0]:.0f}–{100 * ci[1]:.0f}]"


def _num(x: float | None, fmt: str = ".0f") -> str:
    return "—" if x is None else format(x, fmt)


def _seed(seed: Any) -> str:
    return "—" if not seed else f"{seed[0]}% / {seed[1]}"


def _rows_table(rows: list[dict[str, Any]]) -> list[str]:
    out = ["| row | trained on | episodes / steps | success | Wilson 95% | mean return | seed (success / return) |",
           "|---|---|---|---|---|---|---|"]
    for r in rows:
        out.append(f"| {r['label']} | {r['data']} | {r['episodes']} / {r['steps']} | {_pct(r.get('success_rate'))} "
                   f"| {_ci(r.get('success_ci95'))} | {_num(r.get('return_mean'))} | {_seed(r.get('seed'))} |")
    return out


def _by_key(rows: list[dict[str, Any]]) -> dict[str, dict[str, Any]]:
    return {r["key"]: r for r in rows}


def _compare(a: dict[str, Any] | None, b: dict[str, Any] | None) -> str:
    """'above', 'below' or 'level' (Wilson intervals overlap) for a's success against b's."""
    if not a or not b:
        return "not measured"
    (alo, ahi), (blo, bhi) = a["success_ci95"], b["success_ci95"]
    if alo > bhi:
        return "above"
    if ahi < blo:
        return "below"
    return "level (intervals overlap)"


def findings(task: dict[str, Any]) -> list[str]:
    k = _by_key(task["rows"])
    out = []

    def rate(key: str) -> str:
        return _pct(k[key]["success_rate"]) if key in k else "—"

    out.append(f"- DT-20 against naive BC: {_compare(k.get('dt20'), k.get('bc'))} ({rate('dt20')} vs {rate('bc')}; "
               "the seed: far above).")
    out.append(f"- GMM head against Gaussian (DT-20): {_compare(k.get('dt20'), k.get('dt20-gaussian'))} "
               f"({rate('dt20')} vs {rate('dt20-gaussian')}; the seed: above on Lift).")
    ctx = [key for key in ("dt1", "dt3", "dt10", "dt20") if key in k]
    if len(ctx) > 1:
        steps = " → ".join(f"{k[c]['context']}: {rate(c)}" for c in ctx)
        out.append(f"- Context length (K: success): {steps}; K=20 against K=1: "
                   f"{_compare(k.get(ctx[-1]), k.get(ctx[0]))} (the seed: longer context helps on Lift, "
                   "K=3 best on Can).")
    for p in ("pbc10", "pbc25", "pbc40"):
        if p in k:
            out.append(f"- {k[p]['label']}: against naive BC {_compare(k[p], k.get('bc'))}, against DT-20 "
                       f"{_compare(k[p], k.get('dt20'))} ({rate(p)}; the seed: between the two).")
    return out


def write_results(tasks: list[dict[str, Any]], meta: dict[str, Any], path: Path) -> None:
    lines = ["# Results: the seed's table on generated Lift-All and Can-All", "",
             "Written by `make reproduce` (scripts/reproduce.py); every figure below comes from that one run.", "",
             f"- commit {meta['commit']}; wall time {meta['seconds'] / 60:.1f} min on {meta['cores']} cores"
             + (" (**--tiny: a check that it runs, not results**)" if meta.get("tiny") else ""),
             f"- each row: `dtdata train STORE --steps {meta['steps']} --eval-episodes {meta['episodes']} "
             f"--workers {meta['workers']}` plus the row's options, evaluated on seeds 0–{meta['episodes'] - 1} "
             "(the same for every row); success with its Wilson 95% interval; returns are semi-sparse "
             "(r_t + d_t·max(H − t, 0)), as the seed's.",
             "- the seed's figures: its slides (Lift-All; Can-All with its Small transformer where it has one, "
             "the size trained here; its Large DT-3 reached 81% / 362 on Can).", ""]
    for task in tasks:
        sizes = ", ".join(f"{s.upper()} {n}" for s, n in task["sizes"].items())
        lines += [f"## {task['task'].capitalize()}-All", "",
                  f"Generated data: {sizes} demos (`dtdata generate --seed 0`), one store; "
                  f"{task['seconds'] / 60:.1f} min for this task.", "", *_rows_table(task["rows"]), ""]
        if task["conditioning"]:
            lines += [f"### Return conditioning ({task['best_dt']}, the best DT above; seeds from "
                      f"{meta['conditioning_seed']}, not those it was picked on)", "",
                      "| target | target return | success | Wilson 95% | achieved mean return |", "|---|---|---|---|---|"]
            lines += [f"| {c['target']} | {c['target_return']:.0f} | {_pct(c['success_rate'])} | "
                      f"{_ci(c['success_ci95'])} | {c['return_mean']:.0f} |" for c in task["conditioning"]]
            lines.append("")
        if len(task["ranking"]) > 1:
            lines += ["### Which return picks the best %BC data (%BC 25% by steps)", "", *_rows_table(task["ranking"]), ""]
        lines += ["### The seed's findings here", "", *findings(task), ""]
    lines += ["## Time per command", "", "| command | seconds |", "|---|---|"]
    lines += [f"| {what} | {s:.0f} |" for what, s in meta["timings"] if not what.split(": ", 1)[-1].startswith("read ")]
    path.write_text("\n".join(lines) + "\n")


if __name__ == "__main__":
    data = json.loads(Path(sys.argv[1]).read_text())
    write_results(data["tasks"], data["meta"], Path(sys.argv[2] if len(sys.argv) > 2 else "RESULTS.md"))
