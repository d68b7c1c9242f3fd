"""Where the replay loop's time goes on one raw file: `python -m benchmarks.profile_replay FILE.hdf5 TASK`.

The loop of `make bench`'s replay-loop measure (benchmarks.bench_relabel.replay_loop): every episode of the file
through one warm Replayer with the fast path (model loads, per-state signals and fidelity, the final step),
once unprofiled for its states/s, then once under cProfile, printed by own time and by cumulative time.
`make bench` writes the file it measures Can on to bench-out/relabel/can-data/can_mg.hdf5.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from benchmarks.bench_relabel import raw_episodes
from benchmarks.timing import profiled, top_functions
from dtdata.sim.replay import Replayer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("file", type=Path)
    parser.add_argument("task", choices=("lift", "can"))
    parser.add_argument("--top", type=int, default=18, help="functions listed per ordering")
    args = parser.parse_args()
    env_args, eps = raw_episodes(args.file)
    rep = Replayer(env_args, args.task, frozenset({"success", "dense"}), fast=True)
    rep.replay(eps[0])  # warm: the first full model load
    states = sum(len(ep.states) for ep in eps)
    t0 = time.perf_counter()
    for ep in eps:
        rep.replay(ep)
    print(f"{len(eps)} episodes, {states} states: {states / (time.perf_counter() - t0):,.0f} states/s unprofiled")
    prof = profiled(lambda: [rep.replay(ep) for ep in eps])
    for order in ("tottime", "cumulative"):
        print(top_functions(prof, args.top, order))


if __name__ == "__main__":
    main()
