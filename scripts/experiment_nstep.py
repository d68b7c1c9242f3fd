"""Issue 31's n-step experiment: discounted and n-step returns of generated data per source, and how well they
order episodes by tier (PH > MH > MG) and by MH operator (better > okay > worse), beside the undiscounted return.

    python scripts/experiment_nstep.py --task lift --out /tmp/nstep-lift [--gamma 0.99 --n 10] [--report FILE.md]

Runs `dtdata generate`, `convert`, `relabel`, `quality` and `returns` into OUT (each reused if done) and writes
OUT/nstep.md and OUT/nstep.json. Per episode: the undiscounted return Σ r_t, the discounted return from the
start G_0, and the mean n-step return over the episode's steps; Spearman ρ with the tier and the operator skill.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
from scipy import stats

from dtdata import schemas as S
from dtdata.api import open_store

TIERS = {"ph": 3, "mh": 2, "mg": 1}
SKILL = {"better": 3, "okay": 2, "worse": 1}


def dtdata(*args: str) -> None:
    subprocess.run([sys.executable, "-m", "dtdata.cli", *args], check=True)


def prepare(task: str, out: Path, gamma: float, n: int, seed: int) -> Path:
    data, store = out / "data", out / "store"
    if not (data / f"{task}_mg.hdf5").exists():
        dtdata("generate", str(data), "--task", task, "--seed", str(seed))
    if not (store / S.MANIFEST).exists():
        dtdata("convert", *(str(data / f"{task}_{s}.hdf5") for s in ("ph", "mh", "mg")), "--out", str(store))
    dtdata("relabel", str(store), "--reward", "all")
    dtdata("quality", str(store), "--json")
    dtdata("returns", str(store), "--gamma", str(gamma), "--n", str(n), "--json")
    return store


def per_episode(store: Path, reward: str) -> dict[str, np.ndarray]:
    sel = open_store(store).select()
    cols = [S.discounted_column(reward), S.nstep_column(reward), S.reward_column(reward)]
    steps = sel.steps(cols)
    starts = sel.offsets[:-1]
    mean_nstep = np.add.reduceat(steps[cols[1]], starts) / sel.lengths
    eps = sel.episodes
    skill = [next((SKILL[k] for k in keys if k in SKILL), 0) for keys in eps["filter_keys"].to_list()]
    return {"source": eps["source"].to_numpy(), "skill": np.asarray(skill),
            "return": np.add.reduceat(steps[cols[2]], starts), "g0": steps[cols[0]][starts], "nstep": mean_nstep}


def rho(x: np.ndarray, y: np.ndarray) -> float:
    return float(stats.spearmanr(x, y).statistic)


def summarise(e: dict[str, np.ndarray]) -> dict[str, object]:
    tier = np.array([TIERS.get(s, 0) for s in e["source"]])
    mh = e["skill"] > 0
    out: dict[str, object] = {"by_source": {}, "rho_tier": {}, "rho_operator": {}}
    for src in ("ph", "mh", "mg"):
        m = e["source"] == src
        out["by_source"][src] = {k: [float(np.percentile(e[k][m], q)) for q in (10, 50, 90)]
                                 for k in ("return", "g0", "nstep")} | {"episodes": int(m.sum())}
    for k in ("return", "g0", "nstep"):
        out["rho_tier"][k] = rho(e[k], tier)
        out["rho_operator"][k] = rho(e[k][mh], e["skill"][mh]) if mh.sum() > 2 else None
    return out


def markdown(task: str, gamma: float, n: int, results: dict[str, dict[str, object]], command: str) -> str:
    lines = [f"# n-step returns on generated {task} (γ = {gamma}, n = {n})", "", f"Made by `{command}`.", "",
             "Per episode: Σr (undiscounted return), G_0 (discounted return from the start), mean R^(n) (the "
             "mean n-step return over its steps). p10 / p50 / p90 per source; Spearman ρ with the tier "
             "(PH 3 > MH 2 > MG 1) and with the MH operators' skill (better 3 > okay 2 > worse 1).", ""]
    for reward, r in results.items():
        lines += [f"## {reward}", "", "| source | episodes | Σr p10/p50/p90 | G_0 p10/p50/p90 | mean R^(n) p10/p50/p90 |",
                  "|---|---|---|---|---|"]
        for src, row in r["by_source"].items():
            cells = [" / ".join(f"{v:.2f}" for v in row[k]) for k in ("return", "g0", "nstep")]
            lines.append(f"| {src} | {row['episodes']} | " + " | ".join(cells) + " |")
        lines += ["", "| statistic | ρ tier | ρ MH operator |", "|---|---|---|"]
        for k, name in (("return", "Σr"), ("g0", "G_0"), ("nstep", "mean R^(n)")):
            op = r["rho_operator"][k]
            lines.append(f"| {name} | {r['rho_tier'][k]:.3f} | {'-' if op is None else f'{op:.3f}'} |")
        lines.append("")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--task", default="lift")
    ap.add_argument("--out", type=Path, required=True)
    ap.add_argument("--gamma", type=float, default=0.99)
    ap.add_argument("--n", type=int, default=10)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--report", type=Path, help="also write the markdown report here")
    args = ap.parse_args()
    store = prepare(args.task, args.out, args.gamma, args.n, args.seed)
    results = {r: summarise(per_episode(store, r)) for r in ("semi-sparse", "dense", "sparse")}
    (args.out / "nstep.json").write_text(json.dumps(results, indent=1) + "\n")
    command = " ".join(["python", "scripts/experiment_nstep.py", *sys.argv[1:]])
    report = markdown(args.task, args.gamma, args.n, results, command)
    for path in [args.out / "nstep.md", *([args.report] if args.report else [])]:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(report)
    print(report)


if __name__ == "__main__":
    main()
