"""`dtdata obs` against robomimic's own dataset_states_to_obs.py on the same states-only file, in the same run.

Two workloads on generated Lift files made states-only (tests/raw_files.py, as convert_robosuite.py leaves
them): low-dim (MG demos) and two 84x84 cameras (PH demos). robomimic's script writes obs and next_obs, so dtdata
runs with `--next-obs`. Every timed run is a fresh process from start to exit (imports, env and renderer builds
included) on a fresh copy of the converted store; robomimic's script, dtdata with 1 worker and with 2 alternate
for `repeats` rounds (benchmarks/timing.py), reported by median and minimum. robomimic's script runs in one
process; the renderer is whatever MuJoCo picks here (EGL: Mesa's llvmpipe on a machine without a GPU). One more
dtdata run per workload, 1 worker in this process under cProfile, shows where its time goes.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

CAMERAS = ("agentview", "robot0_eye_in_hand")


def _timed(cmd: list[str]) -> tuple[float, str]:
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=True, env=env)
    return time.perf_counter() - t0, done.stdout


def robomimic_script(raw: Path, cameras: tuple[str, ...], size: int) -> float:
    out = raw.parent / "rm_out.hdf5"
    out.unlink(missing_ok=True)
    extra = ["--camera_names", *cameras, "--camera_height", str(size), "--camera_width", str(size)] if cameras else []
    seconds, _ = _timed([sys.executable, "-m", "tests.robomimic_oracle", "dataset_states_to_obs", "--dataset",
                         str(raw), "--output_name", out.name, "--done_mode", "2", *extra])
    return seconds


def dtdata_obs(store: Path, workdir: Path, workers: int, cameras: tuple[str, ...], size: int) -> float:
    dst = workdir / f"store-w{workers}"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(store, dst, symlinks=True)
    extra = ["--cameras", ",".join(cameras), "--size", str(size)] if cameras else []
    seconds, stdout = _timed([sys.executable, "-m", "dtdata.cli", "obs", str(dst), "--next-obs", "--workers",
                              str(workers), "--json", *extra])
    task = json.loads(stdout)["tasks"][0]
    assert not task["blank_frames"], task["blank_frames"][:3]
    return seconds


#: parts of a `dtdata obs` run, by the cumulative time of the function that does each (file part, name); parts
#: nest as listed: the per-state reads hold the state set, the observables and the frames; the final steps hold
#: their own reads
FRAMES = "  frames (sim.env.render_frame)"
PARTS = {
    "per-state reads (Observer._read)": ("sim/observe.py", "_read"),
    "  set state + mj_forward (sim.env.set_state)": ("sim/env.py", "set_state"),
    "  robosuite's observables (sim.env.observe)": ("sim/env.py", "observe"),
    FRAMES: ("sim/env.py", "render_frame"),
    "final steps, one real step per demo (Observer._final)": ("sim/observe.py", "_final"),
    "  env step (sim.stepper: controller, 25 substeps)": ("sim/stepper.py", "step"),
    "env and renderer build (sim.env.make_env)": ("sim/env.py", "make_env"),
    "writing shards (io.shards.write)": ("io/shards.py", "write"),
}


def profile_obs(store: Path, workdir: Path, cameras: tuple[str, ...], size: int) -> dict[str, Any]:
    """One `dtdata obs --next-obs` run, 1 worker, in this process under cProfile: seconds per part (PARTS)
    and the top functions by own time."""
    from benchmarks.timing import cumulative_by_part, own_total, profiled, top_functions
    from dtdata.pipelines.obs import ObsConfig, run

    dst = workdir / "store-profile"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(store, dst, symlinks=True)
    prof = profiled(lambda: run(ObsConfig(dst, cameras=cameras, size=size, next_obs=True)))
    return {"total_s": own_total(prof), "where": cumulative_by_part(prof, PARTS), "top": top_functions(prof, 12)}


def _workload(workdir: Path, src: Path, cameras: tuple[str, ...], size: int, repeats: int,
              demos: int | None) -> dict[str, Any]:
    from benchmarks.timing import alternate, ratio
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from tests.raw_files import states_only

    workdir.mkdir(parents=True, exist_ok=True)
    raw = states_only(src, workdir / "raw.hdf5", demos=demos)
    store = workdir / "store"
    shutil.rmtree(store, ignore_errors=True)
    summary = convert(ConvertConfig((raw,), store, source="ph")).files[0]
    sides = {"robomimic": lambda: robomimic_script(raw, cameras, size),
             "dtdata_1": lambda: dtdata_obs(store, workdir, 1, cameras, size),
             "dtdata_2": lambda: dtdata_obs(store, workdir, 2, cameras, size)}
    t = alternate(sides, repeats)
    for side in t.values():
        side["states_per_s"] = summary.steps / side["median"]
        side["states_per_s_best"] = summary.steps / side["min"]
    own, scaling = ratio(t["robomimic"], t["dtdata_1"]), ratio(t["dtdata_1"], t["dtdata_2"])
    own2 = ratio(t["robomimic"], t["dtdata_2"])
    profile = profile_obs(store, workdir, cameras, size)
    return {"episodes": summary.episodes, "states": summary.steps, "cameras": list(cameras), "size": size,
            "repeats": repeats, **t,
            "speedup_vs_robomimic": own["median"], "speedup_vs_robomimic_of_best": own["min"],
            "speedup_2_vs_robomimic": own2["median"], "speedup_2_vs_robomimic_of_best": own2["min"],
            "scaling_2_vs_1": scaling["median"], "scaling_2_vs_1_of_best": scaling["min"], "profile": profile}


def bench_obs(workdir: Path, *, mg: int = 200, image_demos: int = 6, size: int = 84, repeats: int = 3,
              seed: int = 0) -> dict[str, Any]:
    """Low-dim on `mg` generated MG demos, two cameras at `size` on `image_demos` PH demos."""
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate
    from dtdata.sim.observe import render_backend

    files = generate(GenerateConfig(out_dir=workdir / "data", task="lift", ph=image_demos, mh=0, mg=mg, seed=seed,
                                    workers=2)).files
    low = _workload(workdir / "low_dim", files["mg"], (), size, repeats, None)
    image = _workload(workdir / "image", files["ph"], CAMERAS, size, repeats, None)
    return {"low_dim": low, "image": image, "renderer": render_backend(), "cpus": os.cpu_count()}


def section(r: dict[str, Any]) -> str:
    lines = [
        "## Observations from states (`dtdata obs`)",
        "",
        "robomimic's dataset_states_to_obs.py --done_mode 2 against `dtdata obs --next-obs` on the same states-only",
        "file (generated Lift, states, actions and model_file only). Each run a fresh process from start to exit",
        f"on a fresh store copy, {r['low_dim']['repeats']} alternating rounds; renderer: {r['renderer']} on "
        f"{r['cpus']} CPUs (no GPU). Ratios of medians (of minimums in brackets).",
        "",
        "| workload | run | seconds, median | best | states/s (median) | ratio |",
        "|---|---|---|---|---|---|",
    ]
    for name, w in (("low-dim", r["low_dim"]), (f"2 cameras {r['image']['size']}x{r['image']['size']}", r["image"])):
        what = f"{name}, {w['episodes']} demos, {w['states']} states"
        rm, one, two = w["robomimic"], w["dtdata_1"], w["dtdata_2"]
        lines += [
            f"| {what} | robomimic's script, 1 process | {rm['median']:.2f} | {rm['min']:.2f} | "
            f"{rm['states_per_s']:,.1f} | 1.0 |",
            f"| | dtdata, 1 worker | {one['median']:.2f} | {one['min']:.2f} | {one['states_per_s']:,.1f} | "
            f"{w['speedup_vs_robomimic']:.2f}x ({w['speedup_vs_robomimic_of_best']:.2f}x) robomimic's |",
            f"| | dtdata, 2 workers | {two['median']:.2f} | {two['min']:.2f} | {two['states_per_s']:,.1f} | "
            f"{w['speedup_2_vs_robomimic']:.2f}x robomimic's; {w['scaling_2_vs_1']:.2f}x "
            f"({w['scaling_2_vs_1_of_best']:.2f}x) 1 worker |",
        ]
    if any(w.get("profile") for w in (r["low_dim"], r["image"])):
        lines += ["", "Where dtdata's time goes: one more run per workload, 1 worker, in one process under cProfile "
                  "(cumulative seconds; indented parts are inside the part above them, and the final steps' reads "
                  "are counted in both the per-state reads and the final steps):", ""]
    else:
        lines += ["", "This run kept no profile of dtdata's side (its results predate the section's profile)."]
    for name, w in (("low-dim", r["low_dim"]), ("2 cameras", r["image"])):
        prof = w.get("profile")
        if not prof:
            continue
        total = prof["total_s"]
        lines += [f"| {name}: part of the run ({total:.2f} s profiled) | seconds | share |", "|---|---|---|"]
        lines += [f"| {label.replace('  ', '&nbsp;&nbsp;')} | {v:.2f} | {100 * v / total:.0f}% |"
                  for label, v in prof["where"].items() if v > 0]
        lines.append("")
    image_prof = r["image"].get("profile")
    if image_prof:
        frames = (r["image"]["states"] + r["image"]["episodes"]) * len(r["image"]["cameras"])
        per_frame = 1000 * image_prof["where"][FRAMES] / frames
        lines += [
            f"A frame costs {per_frame:.0f} ms under the profiler ({frames} frames): MuJoCo's offscreen render on "
            f"{r['renderer']}, the same call robomimic makes (the pixels are equal, so the per-frame cost is "
            "too). dtdata saves what surrounds it: robomimic rebuilds its simulator and renderer twice per demo "
            "(env.reset and reset_from_xml_string); dtdata patches later demos' models into the live one and keeps "
            "one renderer per worker. Hardware EGL (a GPU) was not measured.",
            "",
        ]
    low_prof = r["low_dim"].get("profile")
    if low_prof:
        lines += ["Top functions by own time, low-dim:", "", "```",
                  "\n".join(low_prof["top"].strip().splitlines()[:22]), "```"]
    return "\n".join(lines)


if __name__ == "__main__":
    res = bench_obs(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-out/obs"), mg=3, image_demos=2, repeats=1)
    print(json.dumps(res, indent=1))
    print(section(res))
