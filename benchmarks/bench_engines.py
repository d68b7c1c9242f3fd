"""Relabel on Ray against the local process pool, on the same store and machine, and the per-episode replay cost
that docs/guide/scale-estimate.md extrapolates from.

- engines: the same generated Lift store (PH, MH, MG files) relabelled end to end by `dtdata relabel` with the
  local pool and with Ray, both 2 workers, alternating for `repeats` rounds (benchmarks.timing.alternate);
  each side's median and minimum. Ray is started before the clock (a cluster is up before a job is
  submitted); its start-up is reported apart. The per-episode overhead is (t_ray - t_local) / episodes, from
  the medians (`_best`: from the minimums).
- dispatch: the engines alone, mapping a function that only reads its item over episode-sized inputs (a Lift
  MG episode: 150 states, actions and fidelity obs), so the per-item cost of shipping work and results is
  measured without the replay's noise: (t(n items) - t(2 items)) / (n - 2), pool start-up cancelled out.
- cost model: each episode's replay timed inside one in-process relabel (1 worker) and fitted as
  seconds = fixed + per_state * length, per task (Lift, and Can when `can` > 0); the first episode is left
  out of the fit and reported apart. The env is built before the first episode (relabel's prewarm), timed
  apart too (`env_build_s`) and left out of `io_and_commit_s_per_episode`.

`python -m benchmarks.bench_engines [--workdir DIR]` prints the results as JSON.
"""

from __future__ import annotations

import argparse
import json
import shutil
import time
from pathlib import Path
from typing import Any

import numpy as np

WORKERS = 2


def _store(workdir: Path, task: str, ph: int, mh: int, mg: int) -> Path:
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate

    name = f"{task}-ph{ph}-mh{mh}-mg{mg}"  # named by its sizes: a store of other sizes is not reused
    store = workdir / f"{name}-store"
    if not (store / "dtdata.json").exists():
        files = generate(GenerateConfig(out_dir=workdir / f"{name}-gen", task=task, seed=0, ph=ph, mh=mh, mg=mg)).files
        convert(ConvertConfig(tuple(files[s] for s in ("ph", "mh", "mg") if s in files), store))
    return store


def _relabel(store: Path, dst: Path, **kw: Any) -> tuple[float, Any]:
    from dtdata.pipelines.relabel import RelabelConfig, run

    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(store, dst)
    t0 = time.perf_counter()
    result = run(RelabelConfig(dst, **kw))
    return time.perf_counter() - t0, result.tasks[0]


def _touch(item: Any) -> int:
    return int(item.episode)


def _fake_episodes(n: int, length: int = 150) -> list[Any]:
    from dtdata.sim.replay import EpisodeInput

    rng = np.random.default_rng(0)
    return [EpisodeInput(i, "<mujoco/>", rng.normal(size=(length, 32)), rng.normal(size=(length, 7)).astype(np.float32),
                         {"robot0_eef_pos": rng.normal(size=(length, 3)), "object": rng.normal(size=(length, 10))})
            for i in range(n)]


def dispatch_overhead(n: int = 400) -> dict[str, Any]:
    """Per-item seconds of each engine's map, pool start-up excluded, on episode-sized inputs."""
    from dtdata.engines import get_engine

    items = _fake_episodes(n)
    out: dict[str, Any] = {"items": n}
    for name in ("local", "ray"):
        engine = get_engine(name, workers=WORKERS)
        runs = {}
        for k in (2, n):
            t0 = time.perf_counter()
            assert list(engine.map(_touch, items[:k])) == list(range(k))
            runs[k] = time.perf_counter() - t0
        out[f"{name}_start_s"] = runs[2]
        out[f"{name}_s_per_item"] = (runs[n] - runs[2]) / (n - 2)
    out["ray_minus_local_s_per_item"] = out["ray_s_per_item"] - out["local_s_per_item"]
    return out


def episode_costs(store: Path, workdir: Path) -> dict[str, Any]:
    """Per-episode replay seconds in one in-process relabel, fitted as fixed + per_state * length."""
    import dtdata.sim.replay as replay
    from dtdata.sim import workers

    real, timed = replay.replay_in_worker, []
    real_prewarm, builds = replay.prewarm, []

    def timing(*args: Any) -> Any:
        t0 = time.perf_counter()
        out = real(*args)
        timed.append((len(args[-1][1].states), time.perf_counter() - t0))  # args[-1]: (env_args, episode)
        return out

    def prewarm(*args: Any) -> Any:  # relabel builds each env before its map (local engine): timed apart
        before, t0 = workers.count("replay"), time.perf_counter()
        replayer = real_prewarm(*args)
        if workers.count("replay") > before:
            builds.append(time.perf_counter() - t0)
        return replayer

    replay.replay_in_worker, replay.prewarm = timing, prewarm
    workers.release("replay")  # the env is built in this run, as in a fresh process
    try:
        total, summary = _relabel(store, workdir / "costs", workers=1)
    finally:
        replay.replay_in_worker, replay.prewarm = real, real_prewarm
    lengths, seconds = np.array(timed[1:], dtype=np.float64).T
    per_state, fixed = np.polyfit(lengths, seconds, 1)
    return {
        "episodes": summary.episodes, "states": summary.states, "relabel_s": total,
        "s_per_episode": total / summary.episodes, "replay_s_per_episode": float(seconds.mean()),
        "fit_fixed_s": float(fixed), "fit_per_state_s": float(per_state), "first_episode_s": timed[0][1],
        "env_build_s": sum(builds), "mean_length": float(lengths.mean()),
        "io_and_commit_s_per_episode": (total - sum(builds) - sum(s for _, s in timed)) / summary.episodes,
    }


def engines_compare(store: Path, workdir: Path, repeats: int = 3) -> dict[str, Any]:
    """Relabel of `store` with the local pool and with Ray, `repeats` alternating rounds; median and min of each."""
    import ray

    from benchmarks.timing import alternate, ratio
    from dtdata.io.store import Store

    t0 = time.perf_counter()
    ray.init(num_cpus=WORKERS, include_dashboard=False, log_to_driver=False)
    ray_start = time.perf_counter() - t0
    last: dict[str, Any] = {}

    def side(engine: str) -> Any:
        def timed() -> float:
            seconds, last[engine] = _relabel(store, workdir / f"engine-{engine}", engine=engine, workers=WORKERS)
            return seconds

        return timed

    try:
        dispatch = dispatch_overhead()
        t = alternate({"local": side("local"), "ray": side("ray")}, repeats)
    finally:
        ray.shutdown()
    summary = last["local"]
    assert (last["ray"].episodes, last["ray"].states) == (summary.episodes, summary.states)
    opened = Store.open(store)
    files = len(opened.files(opened.only_task()))
    local, on_ray, eps = t["local"], t["ray"], summary.episodes
    slower = ratio(on_ray, local)
    return {
        "episodes": eps, "states": summary.states, "files": files, "workers": WORKERS, "repeats": repeats,
        "ray_start_s": ray_start,
        "local_s": local["median"], "local_s_best": local["min"], "local_runs_s": local["runs"],
        "ray_s": on_ray["median"], "ray_s_best": on_ray["min"], "ray_runs_s": on_ray["runs"],
        "ray_over_local": slower["median"], "ray_over_local_of_best": slower["min"],
        "overhead_s_per_episode": (on_ray["median"] - local["median"]) / eps,
        "overhead_s_per_episode_best": (on_ray["min"] - local["min"]) / eps,
        "local_s_per_episode": local["median"] / eps, "local_s_per_episode_best": local["min"] / eps,
        "ray_s_per_episode": on_ray["median"] / eps, "ray_s_per_episode_best": on_ray["min"] / eps,
        "dispatch": dispatch,
    }


def bench_engines(workdir: Path, *, ph: int = 8, mh: int = 12, mg: int = 40, can: int = 6,
                  repeats: int = 3) -> dict[str, Any]:
    workdir = Path(workdir)
    workdir.mkdir(parents=True, exist_ok=True)
    lift = _store(workdir, "lift", ph, mh, mg)
    out: dict[str, Any] = {"engines": engines_compare(lift, workdir, repeats), "lift": episode_costs(lift, workdir)}
    if can:
        out["can"] = episode_costs(_store(workdir, "can", can // 2, 0, can - can // 2), workdir)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workdir", type=Path, default=Path("bench-out/engines"))
    parser.add_argument("--mg", type=int, default=40, help="Lift MG episodes (PH 8, MH 12 beside them)")
    parser.add_argument("--can", type=int, default=6, help="Can episodes (half PH, half MG) for the cost model (0: none)")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds of local pool and Ray")
    args = parser.parse_args()
    result = bench_engines(args.workdir, mg=args.mg, can=args.can, repeats=args.repeats)
    print(json.dumps(result, indent=1))


if __name__ == "__main__":
    main()
