"""Issue 31's prompt experiment: one prompted DT (Prompt-DT) evaluated with prompts from PH and from MG
demonstrations, at a high and a low return target: does the prompt steer success and return as the target does?

    python scripts/experiment_prompts.py --store STORE --out RUN_DIR [--steps 2000] [--episodes 50] [--report F.md]

Trains `dtdata train STORE --model dt --context 10 --prompt 10 --prompt-from ph` (reused when RUN_DIR holds its
checkpoint), then `dtdata evaluate RUN_DIR --prompt-from {ph,mg} --target-return {p95,p10}` on the same seeds,
and writes a table of success (Wilson 95% interval) and return per condition.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

CONDITIONS = [("ph", "p95"), ("mg", "p95"), ("ph", "p10"), ("mg", "p10")]


def dtdata(*args: str) -> str:
    return subprocess.run([sys.executable, "-m", "dtdata.cli", *args], check=True, capture_output=True,
                          text=True).stdout


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--store", type=Path, required=True)
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--episodes", type=int, default=50)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", type=Path)
    args = ap.parse_args()
    if not (args.out / "checkpoint.pt").exists():
        dtdata("train", str(args.store), "--out", str(args.out), "--model", "dt", "--context", "10", "--prompt", "10",
               "--prompt-from", "ph", "--steps", str(args.steps), "--seed", str(args.seed), "--eval-episodes", "0",
               "--json")
    rows = []
    for src, target in CONDITIONS:
        result = json.loads(dtdata("evaluate", str(args.out), "--episodes", str(args.episodes), "--prompt-from", src,
                                   "--target-return", target, "--no-record", "--json"))
        rows.append({"prompt_from": src, "target": target, "target_return": result["target_return"],
                     "successes": result["successes"], "episodes": result["episodes"],
                     "success_ci95": result["success_ci95"], "return_mean": result["return_mean"],
                     "return_std": result["return_std"], "length_mean": result["length_mean"]})
        print(rows[-1], flush=True)
    (args.out / "prompts.json").write_text(json.dumps(rows, indent=1) + "\n")
    command = " ".join(["python", "scripts/experiment_prompts.py", *sys.argv[1:]])
    lines = [f"# A prompted DT with prompts from PH vs MG ({args.episodes} episodes each, seeds 0..{args.episodes - 1})",
             "", f"Made by `{command}`.", "",
             "| prompt from | target | target return | success | 95% CI | return | length |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        lo, hi = r["success_ci95"]
        lines.append(f"| {r['prompt_from']} | {r['target']} | {r['target_return']:.1f} | {r['successes']}/{r['episodes']} "
                     f"| {100 * lo:.0f}–{100 * hi:.0f}% | {r['return_mean']:.1f} ± {r['return_std']:.1f} "
                     f"| {r['length_mean']:.0f} |")
    report = "\n".join(lines) + "\n"
    for path in [args.out / "prompts.md", *([args.report] if args.report else [])]:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(report)
    print(report)


if __name__ == "__main__":
    main()
