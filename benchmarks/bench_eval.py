"""Evaluation against its floor: `dtdata evaluate`'s rollout loop beside a bare loop of env.step.

A small generated Lift store is trained for a few gradient steps (the policy's quality does not matter: every
episode runs to the horizon, so both sides step the same number of times). Then, in this process, on one core:

- dtdata: `sim.rollout.rollout_seeds(spec, seeds)`, the loop each evaluate worker runs: per episode the reset to
  its seed and the load of its recorded model (`_begin`), per step the policy's action (one call per
  episode), the env step (sim.stepper), a forward, success and the shaped reward, the observation read, the reward and
  return-to-go bookkeeping and the recorded state.
- floor: the same envs and seeds, each episode set up by the same `_begin`, then env.step of the actions the
  dtdata side chose, nothing else. `floor_steps_only` is that loop without the per-episode set-up.

The two alternate for `repeats` rounds (benchmarks/timing.py); steps/s of the medians. Then `dtdata evaluate`
itself, a fresh process each, with 1 and 2 workers (alternating), and a cProfile of one dtdata side.
"""

from __future__ import annotations

import cProfile
import json
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path
from typing import Any


def prepare(workdir: Path, mg: int = 4, ph: int = 2, seed: int = 0) -> dict[str, Path]:
    """A generated Lift store (converted only: `raw`), the same relabelled (`store`) and a run trained on it for
    a few steps (`run`); kept between calls when already there."""
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate

    workdir.mkdir(parents=True, exist_ok=True)
    stamp = workdir / "prepared.json"
    paths = {"raw": workdir / "store-raw", "store": workdir / "store", "run": workdir / "run"}
    want = {"mg": mg, "ph": ph, "seed": seed}
    if stamp.is_file() and json.loads(stamp.read_text()) == want and all(p.exists() for p in paths.values()):
        return paths
    for p in paths.values():
        shutil.rmtree(p, ignore_errors=True)
    files = generate(GenerateConfig(out_dir=workdir / "data", task="lift", ph=ph, mh=0, mg=mg, seed=seed)).files
    convert(ConvertConfig(tuple(files[k] for k in ("ph", "mg") if k in files), paths["raw"]))
    shutil.copytree(paths["raw"], paths["store"])
    subprocess.run([sys.executable, "-m", "dtdata.cli", "train", str(paths["store"]), "--model", "dt", "--steps", "20",
                    "--eval-episodes", "0", "--out", str(paths["run"])], check=True, capture_output=True)
    stamp.write_text(json.dumps(want))
    return paths


def _spec(run_dir: Path, horizon: int) -> Any:
    from dtdata.learn.trainer import load_policy
    from dtdata.pipelines import evaluate as ev
    from dtdata.sim.rollout import RolloutSpec

    info = ev.read_run(run_dir)
    checkpoint = run_dir / info.checkpoint
    _, meta = load_policy(checkpoint)
    return RolloutSpec(checkpoint=str(checkpoint.resolve()), env_args=info.env_args, obs_keys=info.obs_keys,
                       reward=info.reward, reward_params=ev.reward_params(info.reward_definition), horizon=horizon,
                       target_return=ev.resolve_target("p95", meta.target_return),
                       obs_mode=ev.training_obs_mode(info)[0])


def floor_loop(spec: Any, seeds: list[int], actions: list[list[Any]]) -> dict[str, float]:
    """The same envs and seeds set up by evaluate's own `_begin`, then only env.step of the given actions, the
    envs side by side as evaluate steps them: seconds in all, and without the set-up."""
    from dtdata.sim import rollout as RO

    envs = RO._envs(spec.env_args, len(seeds))
    t0 = time.perf_counter()
    for env, s in zip(envs, seeds, strict=True):
        RO._begin(env, RO.EpisodeRollout(seed=s, target_return=spec.target_return), spec.obs_mode)
    t1 = time.perf_counter()
    for t in range(max(len(a) for a in actions)):
        for env, acts in zip(envs, actions, strict=True):
            if t < len(acts):
                env.step(acts[t])
    t2 = time.perf_counter()
    return {"seconds": t2 - t0, "steps_only": t2 - t1, "setup": t1 - t0}


def _where(prof: cProfile.Profile) -> dict[str, float]:
    """Seconds (cumulative) of the parts of a rollout, from a profile of rollout_seeds."""
    from benchmarks.timing import cumulative_by_part

    parts = {
        "episode set-up (_begin: reset, model load)": ("sim/rollout.py", "_begin"),
        "env step (sim.stepper: controller, 25 substeps)": ("sim/stepper.py", "step"),
        "policy (act_each: windows to torch, forward)": ("sim/rollout.py", "act_each"),
        "observation reads (sim.env.observe)": ("sim/env.py", "observe"),
        "success and shaped reward (read_signals)": ("sim/env.py", "read_signals"),
        "forward after step (sim.forward)": ("binding_utils.py", "forward"),
        "state record (get_state)": ("sim/env.py", "get_state"),
        "reward so far (rewards registry compute)": ("dtdata/rewards.py", "compute"),
        "windows (RolloutContext.observe/record)": ("learn/windows.py", "observe"),
    }
    out = cumulative_by_part(prof, parts)
    out["windows (RolloutContext.observe/record)"] += cumulative_by_part(
        prof, {"record": ("learn/windows.py", "record")})["record"]
    return out


def _share(loop: dict[str, Any], part: str) -> str:
    where, total = loop["where"], loop["profile_total_s"]
    if part == "rest":
        extra = [k for k in where if not k.startswith(("episode set-up", "env", "policy"))]
        value = sum(where[k] for k in extra)
    else:
        value = next(v for k, v in where.items() if k.startswith(part))
    return f"{100 * value / total:.0f}"


def bench_rollout_loop(spec: Any, episodes: int, repeats: int) -> dict[str, Any]:
    from benchmarks.timing import alternate, own_total, profiled, top_functions
    from dtdata.sim import rollout as RO

    seeds = list(range(episodes))
    played = RO.rollout_seeds(spec, seeds)  # warm: policy loaded, envs built; the floor replays its actions
    actions = [ep.actions for ep in played]
    steps = sum(len(a) for a in actions)
    floors: list[dict[str, float]] = []

    def dtdata() -> float:
        t0 = time.perf_counter()
        again = RO.rollout_seeds(spec, seeds)
        seconds = time.perf_counter() - t0
        assert [len(e.actions) for e in again] == [len(a) for a in actions]
        return seconds

    def floor() -> float:
        floors.append(floor_loop(spec, seeds, actions))
        return floors[-1]["seconds"]

    t = alternate({"dtdata": dtdata, "floor": floor}, repeats)
    steps_only = statistics.median(f["steps_only"] for f in floors)
    setup = statistics.median(f["setup"] for f in floors)
    prof = profiled(lambda: RO.rollout_seeds(spec, seeds))
    where = _where(prof)
    total = own_total(prof)
    return {
        "episodes": episodes, "steps": steps, "horizon": spec.horizon, "repeats": repeats, **t,
        "dtdata_steps_per_s": steps / t["dtdata"]["median"], "floor_steps_per_s": steps / t["floor"]["median"],
        "floor_steps_only_per_s": steps / steps_only, "floor_setup_s": setup,
        "ratio_to_floor": t["floor"]["median"] / t["dtdata"]["median"],
        "ratio_to_floor_of_best": t["floor"]["min"] / t["dtdata"]["min"],
        "ratio_to_floor_steps_only": steps_only / t["dtdata"]["median"],
        "profile_total_s": total, "where": where, "profile": top_functions(prof, 14),
    }


def bench_workers(run_dir: Path, episodes: int, horizon: int, repeats: int) -> dict[str, Any]:
    """`dtdata evaluate --no-record` with 1 and 2 workers, each a fresh process from start to exit; and the
    play phase alone (the pipeline's own `seconds` minus nothing: evaluate's summary time)."""
    from benchmarks.timing import alternate, ratio

    seen: dict[int, list[float]] = {1: [], 2: []}

    def side(workers: int) -> float:
        t0 = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "dtdata.cli", "evaluate", str(run_dir), "--episodes",
                               str(episodes), "--horizon", str(horizon), "--workers", str(workers), "--no-record",
                               "--json"], check=True, capture_output=True, text=True)
        seconds = time.perf_counter() - t0
        seen[workers].append(float(json.loads(done.stdout)["seconds"]))
        return seconds

    t = alternate({"workers_1": lambda: side(1), "workers_2": lambda: side(2)}, repeats)
    r = ratio(t["workers_1"], t["workers_2"])
    inner = {w: statistics.median(v) for w, v in seen.items()}
    return {"episodes": episodes, "horizon": horizon, "repeats": repeats, **t, "scaling_2_vs_1": r["median"],
            "scaling_2_vs_1_of_best": r["min"], "pipeline_s_1": inner[1], "pipeline_s_2": inner[2],
            "pipeline_scaling_2_vs_1": inner[1] / inner[2]}


def bench_eval(workdir: Path, episodes: int = 8, horizon: int = 150, worker_episodes: int = 16,
               repeats: int = 3) -> dict[str, Any]:
    import os

    os.environ.setdefault("OMP_NUM_THREADS", "1")  # one core, as an evaluate worker runs
    paths = prepare(workdir)
    spec = _spec(paths["run"], horizon)
    return {"loop": bench_rollout_loop(spec, episodes, repeats),
            "workers": bench_workers(paths["run"], worker_episodes, horizon, repeats)}


def section(r: dict[str, Any]) -> str:
    loop, w = r["loop"], r["workers"]
    where = "\n".join(f"| {k} | {v:.2f} | {100 * v / loop['profile_total_s']:.0f}% |" for k, v in loop["where"].items())
    return "\n".join([
        "## Evaluation against its floor",
        "",
        f"A generated Lift run (a DT trained for 20 steps: every episode runs to the horizon, {loop['horizon']} "
        f"steps). In one process on one core, {loop['episodes']} episodes stepped side by side "
        f"({loop['steps']} steps): dtdata is evaluate's rollout loop (`sim.rollout.rollout_seeds`: per episode the "
        "seeded reset and the load of its recorded model, per step the policy, the env step (`sim.stepper`: "
        "robosuite's env.step bit for bit, without its controller layers), a forward, success and "
        "shaped reward, the observation read, reward and return-to-go bookkeeping); the floor is the same envs "
        "and seeds set up by the same code, then only env.step of the actions dtdata chose. "
        f"{loop['repeats']} alternating rounds, medians (benchmarks/bench_eval.py).",
        "",
        "| side | seconds, median | best | steps/s (median) |",
        "|---|---|---|---|",
        f"| floor: set-up + env.step | {loop['floor']['median']:.2f} | {loop['floor']['min']:.2f} | "
        f"{loop['floor_steps_per_s']:,.0f} |",
        f"| floor: env.step only | | | {loop['floor_steps_only_per_s']:,.0f} |",
        f"| dtdata rollout loop | {loop['dtdata']['median']:.2f} | {loop['dtdata']['min']:.2f} | "
        f"{loop['dtdata_steps_per_s']:,.0f} |",
        "",
        f"dtdata / floor: **{loop['ratio_to_floor']:.2f}x** ({loop['ratio_to_floor_of_best']:.2f}x of the best "
        f"rounds; target 0.85x); against env.step alone {loop['ratio_to_floor_steps_only']:.2f}x. The per-episode "
        f"set-up (a hard reset compiling the seed's model, its XML read back and compiled again so the rollout "
        f"replays exactly) is {loop['floor_setup_s']:.2f} s of the floor's time.",
        "",
        "Where dtdata's loop spends its time (cProfile of one more round, cumulative seconds; parts overlap where "
        "one calls another):",
        "",
        "| part | seconds | share |",
        "|---|---|---|",
        where,
        "",
        f"What stands between the loop and its floor is the policy: {_share(loop, 'policy')}% of the profiled "
        f"time against the env step's {_share(loop, 'env')}%, everything else dtdata adds (observation reads, "
        f"signals, the forward, bookkeeping) {_share(loop, 'rest')}%. It is one batch-1 forward per episode and "
        "step, on one thread: a batched call is not batch-invariant on CPU, and an episode's actions must not "
        "depend on the episodes beside it (sim/rollout.py). The loop calls the policy's forward and head "
        "directly (bit for bit Policy.act, tests/test_rollout_act.py), which spares act()'s eval()/train() walk "
        "over every module per call.",
        "",
        "```",
        "\n".join(loop["profile"].strip().splitlines()[:24]),
        "```",
        "",
        f"`dtdata evaluate --no-record`, {w['episodes']} episodes of {w['horizon']} steps, a fresh process "
        f"each, 1 and 2 workers alternating for {w['repeats']} rounds:",
        "",
        "| run | seconds, median | best | evaluate's own time, median |",
        "|---|---|---|---|",
        f"| 1 worker | {w['workers_1']['median']:.2f} | {w['workers_1']['min']:.2f} | {w['pipeline_s_1']:.2f} |",
        f"| 2 workers | {w['workers_2']['median']:.2f} | {w['workers_2']['min']:.2f} | {w['pipeline_s_2']:.2f} |",
        "",
        f"2 workers / 1: **{w['scaling_2_vs_1']:.2f}x** ({w['scaling_2_vs_1_of_best']:.2f}x of the best; target "
        f"1.8x) end to end, {w['pipeline_scaling_2_vs_1']:.2f}x in evaluate's own time (after imports).",
    ])


if __name__ == "__main__":
    res = bench_eval(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-out/eval"),
                     repeats=int(sys.argv[2]) if len(sys.argv) > 2 else 3)
    print(json.dumps({k: {kk: vv for kk, vv in v.items() if kk != "profile"} for k, v in res.items()}, indent=1))
    print(section(res))
