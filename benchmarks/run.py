"""`make bench`: every benchmark in one run, written to BENCHMARKS.md as ratios against references.

Each benchmark times dtdata and its reference on the same data, in alternating rounds (benchmarks/timing.py),
and reports each side's median and minimum: the machines are shared and timings move ±30% from run to run,
so only the ratios are meant to be compared. dtdata runs with its compiled-model cache off (MODEL_CACHE_OFF)
except in the start-up section, which measures that cache.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:,.3g}" if abs(v) < 100 else f"{v:,.0f}"
    return str(v)


def _table(rows: dict[str, Any]) -> str:
    lines = ["| metric | value |", "|---|---|"]
    lines += [f"| {k} | {_fmt(v)} |" for k, v in rows.items() if not isinstance(v, dict | list)]
    return "\n".join(lines)


def _relabel_section(r: dict[str, Any]) -> str:
    ref, one, two = r["reference"], r["dtdata_1"], r["dtdata_2"]
    own = r.get("robomimic")
    return "\n".join([
        "## Relabel (replay of recorded states)",
        "",
        f"Generated Lift MG file ({r['episodes']} episodes, {r['states']} states). robomimic's script is its own",
        "dataset_states_to_obs.py --shaped --done_mode 2 on the raw file, as robomimic users run it to get rewards",
        "(observations, shaped rewards and dones written to a new HDF5 file). The robomimic-style reference does",
        "what that script does for rewards: per demo a full env.reset() and an XML reset_to, per state",
        "set-state + forward + full observation extraction + reward + success. dtdata is `dtdata relabel` as a",
        "user runs it (store reads, env build, model loads, replay with fidelity checks, Parquet writes, commit;",
        "all three rewards). Each is a fresh process timed from start to exit, imports and env builds included;",
        f"the four alternate for {r['repeats']} rounds. Ratios are of the medians (of the minimums in brackets).",
        "",
        "| run | seconds, median | best | states/s (median) | ratio |",
        "|---|---|---|---|---|",
        *([f"| robomimic's script, 1 process | {own['median']:.2f} | {own['min']:.2f} | "
           f"{own['states_per_s']:,.0f} | |"] if own else []),
        f"| reference, 1 process | {ref['median']:.2f} | {ref['min']:.2f} | {ref['states_per_s']:,.0f} | 1.0 |",
        f"| dtdata, 1 worker | {one['median']:.2f} | {one['min']:.2f} | {one['states_per_s']:,.0f} | "
        f"{r['speedup_vs_reference']:.1f}x ({r['speedup_vs_reference_of_best']:.1f}x) the reference"
        + (f", {r['speedup_vs_robomimic']:.1f}x ({r['speedup_vs_robomimic_of_best']:.1f}x) robomimic's script |"
           if own else " |"),
        f"| dtdata, 2 workers | {two['median']:.2f} | {two['min']:.2f} | {two['states_per_s']:,.0f} | "
        f"{r['scaling_2_vs_1']:.2f}x ({r['scaling_2_vs_1_of_best']:.2f}x) 1 worker |",
        "",
        *_replay_loop_lines(r.get("replay_loop")),
        *_replay_loop_lines(r.get("replay_loop_can"), "Can (generated MG)"),
        "Where dtdata's single-worker time goes (cProfile, top functions by own time):",
        "",
        "```",
        "\n".join(r["profile"].strip().splitlines()[:22]),
        "```",
        "",
        "Per state, a task with a fast path (Lift, Can: sim/fast_signals.py) reads success, the shaped reward and the",
        "fidelity observations from cached MuJoCo ids after MuJoCo's kinematics and collision detection only;",
        "tests hold them equal to robosuite's reward(), _check_success() and observables bit for bit. A task",
        "without one goes through robosuite. What is left: per episode, the one env.step that produces the",
        f"unstored final state ({_final_step_ms(r.get('replay_loop'))}, mostly robosuite's controller); per run,",
        "~2.5-3 s (a timeline of one run, 2026-12-15) that one process must pay",
        "before its first episode and that a second worker cannot share: Python and dtdata's imports (~0.4 s),",
        "importing robosuite (~0.5 s), building its env (~1.2-1.6 s, most of it MuJoCo's first compile of the",
        "meshes; robosuite's second, robot-only compile is skipped), and per worker the first recorded model",
        "(~0.3 s); after the replay, the merge and the rewrite of the steps part. The workers are forked after",
        "the env build and take tasks of at most 16 episodes, at least 8 per worker, so that they finish",
        "together. With start-up and writes S and replay R, the 2-worker gain is at most (S + R) / (S + R/2):",
        "it grows with the file: at 1500 demos (below) the replay is most of the run.",
        "`--no-fidelity` skips the observation comparison.",
    ])


def _relabel_small_section(r: dict[str, Any]) -> list[str]:
    own, one, two = r["robomimic"], r["dtdata_1"], r["dtdata_2"]
    return [
        f"The same runs on a smaller generated Lift MG file ({r['episodes']} episodes, {r['states']} states), "
        f"where start-up weighs more; {r['repeats']} alternating rounds:",
        "",
        "| run | seconds, median | best | states/s (median) | ratio |",
        "|---|---|---|---|---|",
        f"| robomimic's script, 1 process | {own['median']:.2f} | {own['min']:.2f} | {own['states_per_s']:,.0f} | |",
        f"| dtdata, 1 worker | {one['median']:.2f} | {one['min']:.2f} | {one['states_per_s']:,.0f} | "
        f"{r['speedup_vs_robomimic']:.1f}x ({r['speedup_vs_robomimic_of_best']:.1f}x) robomimic's script |",
        f"| dtdata, 2 workers | {two['median']:.2f} | {two['min']:.2f} | {two['states_per_s']:,.0f} | "
        f"{r['scaling_2_vs_1']:.2f}x ({r['scaling_2_vs_1_of_best']:.2f}x) 1 worker |",
        "",
    ]


def _relabel_large_section(r: dict[str, Any]) -> list[str]:
    one, two = r["dtdata_1"], r["dtdata_2"]
    return [
        f"The 2-worker ratio on the same file with every demo {r['scale']} times ({r['episodes']} episodes, "
        f"{r['states']} states: the size of robomimic's own Lift MG file), where replay is most of the run; "
        f"{r['repeats']} alternating rounds:",
        "",
        "| run | seconds, median | best | states/s (median) | ratio |",
        "|---|---|---|---|---|",
        f"| dtdata, 1 worker | {one['median']:.2f} | {one['min']:.2f} | {one['states_per_s']:,.0f} | |",
        f"| dtdata, 2 workers | {two['median']:.2f} | {two['min']:.2f} | {two['states_per_s']:,.0f} | "
        f"{r['scaling_2_vs_1']:.2f}x ({r['scaling_2_vs_1_of_best']:.2f}x) 1 worker |",
        "",
    ]


def _final_step_ms(loop: dict[str, Any] | None) -> str:
    """The per-episode cost of the one real step, from the replay loop's two floors (with and without it)."""
    if not loop:
        return "one step"
    ms = 1000 * (loop["floor_final"]["median"] - loop["floor"]["median"]) / loop["episodes"]
    return f"{ms:.0f} ms on Lift here"


def _replay_loop_lines(loop: dict[str, Any] | None, task: str = "Lift") -> list[str]:
    if not loop:
        return []
    fast, slow = loop["fast"], loop["robosuite"]
    return [f"{task}: the replay loop alone (one warm Replayer in one process, one core, every episode: model loads, "
            f"per-state signals and fidelity, final step; {loop['states']} states): "
            f"{fast['states_per_s']:,.0f} states/s ({fast['states_per_s_best']:,.0f} best) with the fast path, "
            f"{slow['states_per_s']:,.0f} through robosuite's reward and success: "
            f"{loop['fast_vs_robosuite']:.2f}x ({loop['fast_vs_robosuite_of_best']:.2f}x)."
            + (f" MuJoCo's floor on the same states (same model loads, then per state only set-state, mj_kinematics "
               f"and mj_collision): {loop['floor']['states_per_s']:,.0f} states/s; with each episode's one real "
               f"step (robosuite's controller over its substeps) {loop['floor_final']['states_per_s']:,.0f}: "
               f"the loop runs at {loop['fast_vs_floor']:.2f}x the first and {loop['fast_vs_floor_final']:.2f}x the "
               "second." if "floor" in loop else ""), ""]


def _targets(results: dict[str, Any]) -> str:
    """Each measured ratio beside the target it was built for, met or not."""
    relabel, sampler, train = results["relabel"], results["sampler"], results["train"]
    rows = [
        ("relabel, 1 worker vs robomimic's dataset_states_to_obs.py", relabel.get("speedup_vs_robomimic"),
         relabel.get("speedup_vs_robomimic_of_best"), 10.0),
        ("relabel, 1 worker vs robomimic-style reference", relabel["speedup_vs_reference"],
         relabel["speedup_vs_reference_of_best"], 10.0),
        ("relabel, 2 workers vs 1", relabel["scaling_2_vs_1"], relabel["scaling_2_vs_1_of_best"], 1.7),
        ("window sampler vs per-item reference", sampler["speedup"], sampler["speedup_of_best"], 30.0),
        ("training step, interleaved vs Hugging Face DT", train.get("ours-interleaved_vs_hf_speed"),
         train.get("ours-interleaved_vs_hf_speed_of_best"), 1.0),
    ]
    small = results.get("relabel_small")
    if small:  # the same two relabel targets on the smaller file
        k = f" ({small['episodes']} demos)"
        big = f" ({relabel['episodes']} demos)"
        rows[:3] = [(name + big, *rest) for name, *rest in rows[:3]]
        rows[3:3] = [(rows[0][0].replace(big, k), small["speedup_vs_robomimic"],
                      small["speedup_vs_robomimic_of_best"], 10.0),
                     (rows[2][0].replace(big, k), small["scaling_2_vs_1"], small["scaling_2_vs_1_of_best"], 1.7)]
    large = results.get("relabel_large")
    if large:
        rows.insert(5 if small else 3, (f"relabel, 2 workers vs 1 ({large['episodes']} demos, robomimic's Lift MG size)",
                                        large["scaling_2_vs_1"], large["scaling_2_vs_1_of_best"], 1.7))
    lines = ["Ratios of medians, and of minimums, over alternating rounds of both sides.", "",
             "| measure | ratio (median) | ratio (best) | target | |", "|---|---|---|---|---|"]
    for name, ratio, best, target in rows:
        if ratio is None:
            lines.append(f"| {name} | skipped | | {target:g}x | |")
        else:
            lines.append(f"| {name} | {ratio:.2f}x | {best:.2f}x | {target:g}x | "
                         f"{'met' if ratio >= target else 'missed'} |")
    for task, loop in (("Lift", relabel.get("replay_loop")), ("Can", relabel.get("replay_loop_can"))):
        if loop:
            rate = loop["fast"]["states_per_s"]
            lines.append(f"| relabel replay loop, {task}, states/s on one core | {rate:,.0f} | "
                         f"{loop['fast']['states_per_s_best']:,.0f} | 20,000 | {'met' if rate >= 20000 else 'missed'} |")
    if "scale" in results:
        total = results["scale"]["total_2"]
        lines.append(f"| relabel at robomimic's scale (Lift + Can, {results['scale']['episodes']:,} episodes), 2 workers, "
                     f"seconds | {total:,.0f} s | | 60 s | {'met' if total <= 60 else 'missed'} |")
    if "obs" in results:
        low, image = results["obs"]["low_dim"], results["obs"]["image"]
        for name, w, key, target in (
                ("obs low-dim, 1 worker vs robomimic's dataset_states_to_obs.py", low, "speedup_vs_robomimic", 10.0),
                ("obs two 84x84 cameras, 1 worker vs robomimic's (per core)", image, "speedup_vs_robomimic", 2.0),
                ("obs two 84x84 cameras, 2 workers vs 1", image, "scaling_2_vs_1", 1.7)):
            lines.append(f"| {name} | {w[key]:.2f}x | {w[key + '_of_best']:.2f}x | {target:g}x | "
                         f"{'met' if w[key] >= target else 'missed'} |")
    if "eval" in results:
        loop, w = results["eval"]["loop"], results["eval"]["workers"]
        for name, ratio_, best, target in (
                ("evaluate's rollout loop vs its floor (env.step, same envs and seeds), 1 core",
                 loop["ratio_to_floor"], loop["ratio_to_floor_of_best"], 0.85),
                ("evaluate, 2 workers vs 1", w["scaling_2_vs_1"], w["scaling_2_vs_1_of_best"], 1.8)):
            lines.append(f"| {name} | {ratio_:.2f}x | {best:.2f}x | {target:g}x | "
                         f"{'met' if ratio_ >= target else 'missed'} |")
    pct = sampler["sampler_pct_of_train_step"]
    lines.append(f"| sampler share of a training step | {pct:.2f}% | | < 5% | {'met' if pct < 5 else 'missed'} |")
    if "inspect" in results:
        ins = results["inspect"]
        s100 = ins["dtdata_s_per_100_episodes"]
        lines.append(f"| inspect (CLI, end to end), s per 100 episodes of 200 steps | {s100:.2f} s | "
                     f"{ins['dtdata_s_per_100_episodes_best']:.2f} s | < 2 s | {'met' if s100 < 2 else 'missed'} |")
    return "\n".join(lines)


SECTIONS = ("relabel", "relabel_small", "relabel_large", "convert", "images", "obs", "sampler", "train", "inspect",
            "inspect_images", "engines", "step", "eval", "startup", "scale")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, default=Path("BENCHMARKS.md"))
    parser.add_argument("--workdir", type=Path, default=Path("bench-out"))
    parser.add_argument("--mg", type=int, default=300, help="MG episodes for the relabel benchmark")
    parser.add_argument("--mg-small", type=int, default=120,
                        help="MG episodes of the second, smaller relabel comparison (0: skip it)")
    parser.add_argument("--mg-scale", type=int, default=5,
                        help="2-worker scaling on the --mg file with every demo this many times (0: skip it)")
    parser.add_argument("--image-demos", type=int, default=120, help="MG episodes of the image-store benchmark (0: skip it)")
    parser.add_argument("--image-scale", type=int, default=4, help="the larger image store, as a multiple")
    parser.add_argument("--obs-mg", type=int, default=200, help="MG demos of the low-dim obs benchmark (0: skip obs)")
    parser.add_argument("--obs-image-demos", type=int, default=6, help="PH demos of the two-camera obs benchmark")
    parser.add_argument("--repeats", type=int, default=3, help="alternating rounds of each timed comparison")
    parser.add_argument("--tiny", action="store_true", help="tiny sizes: check that the benchmarks run")
    parser.add_argument("--only", default="",
                        help=f"measure only these sections (comma-separated, of {', '.join(SECTIONS)}) and keep the "
                             "others from the workdir's results.json; each section is reported with the run it "
                             "came from")
    parser.add_argument("--from-results", type=Path, help="rewrite the report from a results.json, measuring nothing")
    args = parser.parse_args()
    if args.from_results:
        write_report(json.loads(args.from_results.read_text()), args.out, seconds=None)
        return
    only = [x for x in args.only.split(",") if x]
    if bad := sorted(set(only) - set(SECTIONS)):
        parser.error(f"unknown sections {bad}; sections are {', '.join(SECTIONS)}")
    saved = args.workdir / "results.json"
    results: dict[str, Any] = json.loads(saved.read_text()) if only and saved.is_file() else {}
    if only and not results:
        parser.error(f"--only keeps the other sections from {saved}, which does not exist: run `make bench` first")
    t0 = time.time()
    run_id = time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(t0))
    # a results.json from before runs were named: its full run is named by the file's time
    results.setdefault("run", run_id if not only else
                       time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime(saved.stat().st_mtime)))
    os.environ.update(MODEL_CACHE_OFF)
    load_at_start = os.getloadavg()[0]
    # every finished section is saved as the run goes, so a failure late in a long run loses only its own section
    partial = args.workdir / "results.partial.json"
    args.workdir.mkdir(parents=True, exist_ok=True)
    todo = {name: measure for name, measure in _sections(args).items() if not only or name in only}
    for i, (name, measure) in enumerate(todo.items()):
        started = time.time()
        try:
            value = measure()
        except BaseException:
            print(f"benchmark section {name!r} failed; the sections measured before it are in {partial}: copy it "
                  f"to {saved} and run `python -m benchmarks.run --only {','.join(list(todo)[i:])}` to measure the rest",
                  file=sys.stderr)
            raise
        if value is not None:
            value["measured_in"] = run_id
            value["measured_s"] = time.time() - started
            results[name] = value
        _write_json(partial, results)
    if not only:
        results["seconds"] = time.time() - t0
        # how busy the machine was: other work on its cores moves every absolute figure (ratios less)
        results["load_1min"] = {"start": load_at_start, "end": os.getloadavg()[0], "cores": os.cpu_count()}
    _write_json(saved, results)
    partial.unlink(missing_ok=True)
    write_report(results, args.out, seconds=results.get("seconds"))
    print(args.out.read_text())


def _sections(args: argparse.Namespace) -> dict[str, Any]:
    """Each section's measurement, in the order `make bench` runs them (None: skipped by its option)."""
    n, tiny, work = args.repeats, args.tiny, args.workdir
    mg_file = work / "relabel" / "data" / "lift_mg.hdf5"

    def relabel() -> dict[str, Any]:
        from benchmarks.bench_relabel import bench_relabel

        return bench_relabel(work / "relabel", mg=3 if tiny else args.mg, repeats=n, can_mg=2 if tiny else 30)

    def relabel_small() -> dict[str, Any] | None:
        from benchmarks.bench_relabel import bench_relabel

        # the targets hold at both sizes: the smaller run has start-up weigh more
        return bench_relabel(work / "relabel-small", mg=2 if tiny else args.mg_small, repeats=n, full=False) \
            if args.mg_small > 0 else None

    def relabel_large() -> dict[str, Any] | None:
        from benchmarks.bench_relabel import bench_relabel_scaling

        # the 2-worker ratio at the size of robomimic's own Lift MG file
        return bench_relabel_scaling(work / "relabel-large", mg_file, scale=2 if tiny else args.mg_scale,
                                     repeats=n) if args.mg_scale > 1 else None

    def convert() -> dict[str, Any]:
        from benchmarks.bench_convert import bench_convert

        return bench_convert([mg_file], work, repeats=n)

    def images() -> dict[str, Any] | None:
        from benchmarks.bench_images import bench_images

        return bench_images(work / "images", 2 if tiny else args.image_demos, 2 if tiny else args.image_scale) \
            if args.image_demos > 0 else None

    def obs() -> dict[str, Any] | None:
        from benchmarks.bench_obs import bench_obs

        return bench_obs(work / "obs", mg=3 if tiny else args.obs_mg,
                         image_demos=1 if tiny else args.obs_image_demos, repeats=n) if args.obs_mg > 0 else None

    def sampler() -> dict[str, Any]:
        from benchmarks.bench_learn import bench_sampler

        size = dict(n_episodes=10, length=30, batch_size=16) if tiny else {}
        return bench_sampler(repeats=max(n, 5) if not tiny else n, **size)

    def train() -> dict[str, Any]:
        from benchmarks.bench_learn import bench_train

        return bench_train(repeats=max(n, 5) if not tiny else n,
                           **(dict(batch_size=4, context=4, number=1) if tiny else {}))

    def inspect() -> dict[str, Any] | None:
        try:
            from benchmarks.bench_inspect import bench_inspect
        except ImportError:
            return None
        size = dict(episodes=6, length=30) if tiny else {}
        return bench_inspect(work / "inspect", repeats=n, **size)

    def engines() -> dict[str, Any] | None:
        try:
            import ray  # noqa: F401  (an optional dependency: without it, the section is skipped)
        except ImportError:
            return None
        from benchmarks.bench_engines import bench_engines

        size = dict(ph=1, mh=0, mg=2, can=0) if tiny else {}  # generate's MH is a multiple of 6 operators
        return bench_engines(work / "engines", repeats=n, **size)

    def inspect_images() -> dict[str, Any] | None:
        try:
            import rerun  # noqa: F401
        except ImportError:
            return None
        from benchmarks.bench_inspect_images import bench_inspect_images

        size = dict(episodes=4, length=20, frames="synthetic", reference_episodes=2) if tiny else {}
        return bench_inspect_images(work / "inspect_images", repeats=n, **size)

    def step() -> dict[str, Any]:
        from benchmarks.bench_step import bench_step

        return bench_step(**(dict(steps=20, repeats=n) if tiny else dict(repeats=max(n, 5))))

    def eval_() -> dict[str, Any]:
        from benchmarks.bench_eval import bench_eval

        size = dict(episodes=2, horizon=10, worker_episodes=2) if tiny else {}
        return bench_eval(work / "eval", repeats=n, **size)

    def startup() -> dict[str, Any]:
        from benchmarks.bench_startup import bench_startup

        return bench_startup(work / "startup", repeats=n)

    def scale() -> dict[str, Any]:
        from benchmarks.bench_scale import bench_scale

        tiny_base = {"lift": {"ph": 1, "mh": 0, "mg": 2}, "can": {"ph": 1, "mh": 0, "mg": 1}}
        return bench_scale(work / "scale", repeats=1, **(dict(scale=2, base=tiny_base) if tiny else {}))

    return {"relabel": relabel, "relabel_small": relabel_small, "relabel_large": relabel_large, "convert": convert,
            "images": images, "obs": obs, "sampler": sampler, "train": train, "inspect": inspect,
            "inspect_images": inspect_images, "engines": engines, "step": step, "eval": eval_, "startup": startup, "scale": scale}


#: every section but `startup` runs dtdata with the compiled-model cache off, so that each of its fresh processes
#: pays the compiles a user's first run pays (the references compile every model); `startup` measures the cache
MODEL_CACHE_OFF = {"DTDATA_MODEL_CACHE": "0"}


def _engines_section(r: dict[str, Any]) -> str:
    e, d = r["engines"], r["engines"]["dispatch"]
    lines = [
        "## Relabel engines (local pool and Ray)",
        "",
        f"The same generated Lift store ({e['episodes']} episodes, {e['states']} states, {e['files']} files) "
        f"relabelled by the relabel pipeline in this process, with the local process pool and with Ray, "
        f"{e['workers']} workers each, each run on a fresh copy of the store (the copy is not timed). Ray is "
        f"started before the clock, as a cluster is up before a job is submitted; its start-up "
        f"(`ray_start_s`) is reported apart. The two alternate for {e['repeats']} rounds; medians (`_best`: "
        "minimums), the ratio ray/local of the medians (`_of_best`: of the minimums). The per-episode overhead "
        "is (t_ray - t_local) / episodes, of the medians (`_best`: of the minimums).",
        "",
        _table(e),
        "",
        f"The engines alone (`dispatch`, once, not alternated): a function that only reads its item mapped over "
        f"{d['items']} episode-sized inputs (a Lift MG episode: 150 states, actions and fidelity obs), so the "
        "per-item cost of shipping work and results is measured without the replay: (t(n items) - t(2 items)) "
        "/ (n - 2), the pool start-up cancelled out.",
        "",
        _table(d),
        "",
        "The per-episode cost model docs/guide/scale-estimate.md extrapolates from (once per task): each episode's replay timed "
        "inside one in-process relabel (1 worker) and fitted as seconds = fixed + per_state * length; the first "
        "episode is left out of the fit and reported apart (`first_episode_s`), and so is the env build before it "
        "(`env_build_s`); `io_and_commit_s_per_episode` is the rest of the run: store reads, rewards, writes, "
        "commit.",
    ]
    for task in ("lift", "can"):
        if task in r:
            lines += ["", f"{task.capitalize()}:", "", _table(r[task])]
    return "\n".join(lines)


def _inspect_images_section(r: dict[str, Any]) -> str:
    kind = ("real robosuite renders of one generated Lift PH demo, cycled and made distinct"
            if r["frames_kind"] == "rendered" else "synthetic flat two-colour frames, much smaller as JPEG")
    return "\n".join([
        "## Inspect with recorded cameras (image store to .rrd)",
        "",
        f"`dtdata inspect --save` (the pipeline, in this process) of a hand-built Lift store of {r['episodes']} "
        f"episodes × {r['length']} steps with {r['cameras']} recorded 84x84 cameras ({r['frames']} frames: {kind}), "
        "timed end to end: store reads, signals, frames read a batch at a time and JPEG-encoded, the .rrd written. "
        "`inspect_s_without_cameras` is the same inspect with `--cameras none` (the pipeline's own timer). The "
        f"reference logs the same frames raw (rr.Image, as `--render` does) for {r['raw_reference_episodes']} "
        "episodes, scaled to all the frames (`_scaled`). The store is built before the clock; the three "
        f"alternate for {r['repeats']} rounds, each writing its own .rrd over the last; medians (`_best`: "
        "minimums), the ratio of the medians (`_of_best`: of the minimums) (benchmarks/bench_inspect_images.py).",
        "",
        _table(r),
    ])


def _provenance(results: dict[str, Any]) -> list[str]:
    """A line naming the sections measured in a later `--only` run than the rest, with that run."""
    full = results.get("run")
    later: dict[str, list[str]] = {}
    for name in SECTIONS:
        section = results.get(name)
        at = section.get("measured_in") if isinstance(section, dict) else None
        if at is not None and at != full:
            later.setdefault(at, []).append(name)
    if not later:
        return []
    runs = "; ".join(f"{', '.join(names)} at {at}" for at, names in sorted(later.items()))
    return [f"Measured again alone, on the code of that time (`python -m benchmarks.run --only ...`, each section's "
            f"sides still side by side): {runs}. Every other section is from the full run"
            + (f" of {full}." if full else "."), ""]


def _write_json(path: Path, results: dict[str, Any]) -> None:
    from dtdata.io.atomic import atomic_path

    with atomic_path(path) as tmp:
        tmp.write_text(json.dumps(results, indent=1, default=str))


def _load(results: dict[str, Any]) -> str:
    load = results.get("load_1min")
    if not load:
        return ""
    return (f" The 1-minute load average was {load['start']:.2f} as the run began and {load['end']:.2f} as it "
            f"ended, on {load['cores']} cores.")


def write_report(results: dict[str, Any], out: Path, seconds: float | None) -> None:
    seconds = seconds if seconds is not None else results.get("seconds", 0.0)
    sections = [
        "# Benchmarks",
        "",
        f"`make bench` on {platform.machine()}, {platform.python_version()}, "
        f"{results.get('run', time.strftime('%Y-%m-%d'))}; {seconds:.0f} s in all. Ratios are measured side by side "
        "in this one run." + _load(results),
        "",
        *_provenance(results),
        "## Against the targets",
        "",
        _targets(results),
        "",
        _relabel_section(results["relabel"]),
        "",
        *(_relabel_small_section(results["relabel_small"]) if "relabel_small" in results else []),
        *(_relabel_large_section(results["relabel_large"]) if "relabel_large" in results else []),
        "## Convert",
        "",
        "`dtdata convert` of the same MG file (store writes, manifest and commit included) beside a plain h5py",
        f"read of every dataset of every demo, {results['convert'].get('repeats', 3)} alternating rounds; medians",
        "(`_best`: minimums).",
        "",
        _table(results["convert"]),
        "",
        "## Window sampler",
        "",
        "dtdata's vectorised sampler against a per-item sampler built as robomimic's SequenceDataset builds",
        "windows (index -> episode and offset, slice each obs key, pad, one dict per item, np.stack collate);",
        "both produce identical windows (checked before timing). Both build windows at the same uniformly drawn",
        "steps of all episodes (global step indices), alternating with a training step for",
        f"{results['sampler'].get('repeats', 5)} rounds; medians (`_best`: minimums).",
        "",
        _table(results["sampler"]),
        "",
        "## Training step",
        "",
        "Forward + backward + AdamW step; `interleaved` has 3 tokens per step like Hugging Face's",
        "DecisionTransformerModel (GPT-2), `stacked` 1. The models alternate for",
        f"{results['train'].get('repeats', 5)} rounds; medians (`_best`: minimums).",
        "",
        _table(results["train"]),
    ]
    if "images" in results:
        from benchmarks.bench_images import report

        sections += ["", "## Image-scale stores (peak RSS and wall time per command)", "",
                     "Each command a fresh process under `/usr/bin/time -v`, on the generated Lift MG file with two",
                     "84x84x3 cameras in every step's obs, and on one that holds every demo several times;",
                     "`relabel_no_images` is relabel on the same store converted without the cameras,",
                     "`h5py_read` a plain h5py read of every dataset of the image file, `file_copy` a plain `cp` of",
                     "it: what writing that many bytes costs on this machine's disk. `h5py_read` and `convert`",
                     f"alternate for {results['images'].get('repeats', 3)} rounds, then `file_copy` has as many of "
                     "its own (medians, peak RSS the largest); the other commands run once, on the last convert's "
                     "store (benchmarks/bench_images.py). Nothing drops the page cache first: on a machine that",
                     "gives freed memory back to its host, that hands it all to the host, and later writes fault it",
                     "back in (the memory line below measures what that costs).",
                     "", report(results["images"])]
    if "obs" in results:
        from benchmarks.bench_obs import section

        sections += ["", section(results["obs"])]
    if "inspect" in results:
        from benchmarks.bench_inspect import inspect_section

        sections += ["", inspect_section(results["inspect"])]
    if "inspect_images" in results:
        sections += ["", _inspect_images_section(results["inspect_images"])]
    if "engines" in results:
        sections += ["", _engines_section(results["engines"])]
    if "step" in results:
        from benchmarks.bench_step import section as step_section

        sections += ["", *step_section(results["step"])]
    if "eval" in results:
        from benchmarks.bench_eval import section as eval_section

        sections += ["", eval_section(results["eval"])]
    if "startup" in results:
        from benchmarks.bench_startup import section as startup_section

        sections += ["", *startup_section(results["startup"])]
    if "scale" in results:
        from benchmarks.bench_scale import section as scale_section

        sections += ["", *scale_section(results["scale"])]
    out.write_text("\n".join(sections) + "\n")


if __name__ == "__main__":
    main()
