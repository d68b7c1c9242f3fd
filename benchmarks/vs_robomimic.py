"""Generated files against robomimic's dataset_states_to_obs.py run on their own states: max |Δ| per dataset.

Generates small files, runs robomimic's script on each as robomimic's own pipeline does (done mode 2 for PH
and MH, 0 for MG, `--shaped` for the dense MG file) through tests/robomimic_oracle.py, and prints one table
row per file kind: every step but the last, and the last step apart (there robomimic steps the last action
from a restored state with a stale controller; the generated file holds the state the rollout reached).
Not a timing.

    python -m benchmarks.vs_robomimic --task can --ph 2 --mh 6 --mg 3 --out /tmp/vs_robomimic
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
from pathlib import Path

import numpy as np

DONE_MODE = {"ph": 2, "mh": 2, "mg": 0, "mg_dense": 0}
DATASETS = ("obs", "next_obs", "rewards", "dones", "states", "actions")
FINAL_KEYS = ("object", "robot0_eef_pos", "robot0_joint_acc")  # next_obs keys shown apart on the last step


def robomimic_extract(src: Path, kind: str) -> Path:
    root = Path(__file__).resolve().parents[1]
    cmd = [sys.executable, "-m", "tests.robomimic_oracle", "dataset_states_to_obs", "--dataset", str(src),
           "--output_name", f"rm_{kind}.hdf5", "--done_mode", str(DONE_MODE[kind])]
    cmd += ["--shaped"] if kind == "mg_dense" else []
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": "1"}
    subprocess.run(cmd, cwd=root, env=env, check=True, capture_output=True)
    return src.parent / f"rm_{kind}.hdf5"


def differences(ours: Path, theirs: Path) -> dict[str, float]:
    """max |Δ| per dataset over all steps but the last (`name`) and on the last (`name@last`)."""
    import h5py

    out: dict[str, float] = {}

    def put(key: str, value: float) -> None:
        out[key] = max(out.get(key, 0.0), float(value))

    with h5py.File(ours) as fa, h5py.File(theirs) as fb:
        out["steps"] = 0
        for demo in fa["data"]:
            ga, gb = fa["data"][demo], fb["data"][demo]
            out["steps"] += ga["actions"].shape[0]
            for name in DATASETS:
                keys = [f"{name}/{k}" for k in ga[name]] if name in ("obs", "next_obs") else [name]
                for key in keys:
                    a, b = ga[key][()].astype(np.float64), gb[key][()].astype(np.float64)
                    d = np.abs(a - b).reshape(len(a), -1).max(axis=1)
                    put(name, d[:-1].max(initial=0.0))
                    put(f"{name}@last", d[-1])
                    if name == "next_obs" and key.split("/", 1)[1] in FINAL_KEYS:
                        put(f"{key}@last", d[-1])
    return out


def main() -> None:
    from dtdata.pipelines.generate import GenerateConfig, run

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--task", default="lift")
    parser.add_argument("--ph", type=int, default=2)
    parser.add_argument("--mh", type=int, default=6)
    parser.add_argument("--mg", type=int, default=3)
    parser.add_argument("--out", type=Path, required=True)
    args = parser.parse_args()
    files = run(GenerateConfig(out_dir=args.out, task=args.task, ph=args.ph, mh=args.mh, mg=args.mg)).files

    def g(v: float) -> str:
        return "0" if v == 0 else f"{v:.2g}"

    print("| file | steps | obs | next_obs: all but last / last (object, eef_pos, joint_acc) | rewards: all but last"
          " / last | dones: all but last / last | states | actions |")
    print("|---|---|---|---|---|---|---|---|")
    for kind, path in files.items():
        d = differences(path, robomimic_extract(path, kind))
        last = ", ".join(g(d[f"next_obs/{k}@last"]) for k in FINAL_KEYS)
        print(f"| {args.task} {kind} | {int(d['steps'])} | {g(max(d['obs'], d['obs@last']))} | {g(d['next_obs'])} / "
              f"({last}) | {g(d['rewards'])} / {g(d['rewards@last'])} | {g(d['dones'])} / {g(d['dones@last'])} | "
              f"{g(max(d['states'], d['states@last']))} | {g(max(d['actions'], d['actions@last']))} |")


if __name__ == "__main__":
    main()
