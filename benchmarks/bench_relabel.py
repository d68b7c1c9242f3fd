"""Relabel throughput against robomimic's own dataset_states_to_obs.py and a robomimic-style reference, on the
same generated file, in the same run.

robomimic's script (--shaped --done_mode 2, the run robomimic users make to get rewards) is run as its users run
it, through tests.robomimic_oracle, on a copy of the raw HDF5 file.

The reference does what robomimic's dataset_states_to_obs.py does per demo: a full env.reset(), a reset_to
with the model XML (reset_from_xml_string + sim.reset) and the first state, then per state set-state +
forward, full observation extraction, reward and success. dtdata is `dtdata relabel` as a user runs it (store
reads, model loads, replay, Parquet writes, manifest commit), 1 and 2 workers. Every timed run is a fresh
process, timed from start to exit: imports and env construction count for both sides alike. The four are
timed in alternating rounds (benchmarks/timing.py) and reported by median and minimum.
"""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np


def reference_relabel(store_path: Path, task: str = "lift", limit: int | None = None) -> dict[str, Any]:
    """robomimic-style: per demo reset + reset_to; per state set + forward + full obs + reward + success."""
    from dtdata.io.store import Store
    from dtdata.sim import env as E

    store = Store.open(store_path)
    tm = store.task(task)
    eps = store.episodes(task).sort("episode")
    if limit:
        eps = eps.head(limit)
    ids = eps["episode"].to_list()
    steps = store.read_steps(task, ["state", "action"], episodes=ids)
    env_args = json.loads(json.dumps(next(iter(tm["sources"].values()))["env_args"]))
    env_args["env_kwargs"]["reward_shaping"] = True
    t0 = time.perf_counter()  # from env construction on, as dtdata's end-to-end time is
    env = E.make_env(env_args)
    ep_col = steps["episode"].to_numpy()
    states_all = np.stack(steps["state"].to_numpy(zero_copy_only=False))
    n_states = 0
    for row in eps.iter_rows(named=True):
        states = states_all[ep_col == row["episode"]]
        env.reset()
        env.reset_from_xml_string(env.edit_model_xml(store.model_xml(task, row["model_sha256"])))
        env.sim.reset()
        env.sim.set_state_from_flattened(states[0])
        env.sim.forward()
        for s in states[1:]:
            env.sim.set_state_from_flattened(s)
            env.sim.forward()
            env._get_observations(force_update=True)
            env.reward(None)
            env._check_success()
            n_states += 1
    seconds = time.perf_counter() - t0
    return {"episodes": len(ids), "states": int(len(states_all)), "seconds": seconds,
            "states_per_s": len(states_all) / seconds}


def _timed(cmd: list[str]) -> tuple[float, str]:
    """Wall seconds of a fresh process (imports and env construction included), and its stdout."""
    t0 = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, done.stdout


def robomimic_script(hdf5: Path, workdir: Path) -> float:
    """robomimic's own dataset_states_to_obs.py --shaped --done_mode 2 on a copy of the raw file, as its users
    run it to get rewards (through tests.robomimic_oracle, a fresh process): wall seconds."""
    src = workdir / "robomimic-script" / hdf5.name
    src.parent.mkdir(parents=True, exist_ok=True)
    if not src.exists():
        shutil.copyfile(hdf5, src)
    (src.parent / "out.hdf5").unlink(missing_ok=True)
    seconds, _ = _timed([sys.executable, "-m", "tests.robomimic_oracle", "dataset_states_to_obs", "--dataset",
                         str(src), "--output_name", "out.hdf5", "--done_mode", "2", "--shaped"])
    return seconds


def dtdata_relabel(store_path: Path, workdir: Path, workers: int) -> dict[str, Any]:
    """`dtdata relabel --workers N` on a fresh copy of the store, as a user runs it."""
    dst = workdir / f"store-w{workers}"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(store_path, dst)
    seconds, stdout = _timed([sys.executable, "-m", "dtdata.cli", "relabel", str(dst), "--workers", str(workers),
                              "--json"])
    t = json.loads(stdout)["tasks"][0]
    return {"episodes": t["episodes"], "states": t["states"], "seconds": seconds, "states_per_s": t["states"] / seconds}


def profile_relabel(store_path: Path, workdir: Path) -> str:
    """Where one worker's time goes: cProfile of the pipeline in this process, top functions by own time."""
    from benchmarks.timing import profiled, top_functions
    from dtdata.pipelines.relabel import RelabelConfig, run

    dst = workdir / "store-profile"
    shutil.rmtree(dst, ignore_errors=True)
    shutil.copytree(store_path, dst)
    return top_functions(profiled(lambda: run(RelabelConfig(dst))), 12)


def raw_episodes(hdf5: Path, limit: int | None = None) -> tuple[dict[str, Any], list[Any]]:
    """A raw file's env_args and its first `limit` demos (every demo when None) as replay inputs, in demo order."""
    import h5py

    from dtdata.sim.replay import FIDELITY_KEYS, EpisodeInput

    with h5py.File(hdf5, "r") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        eps = [EpisodeInput(i, g.attrs["model_file"], g["states"][()], g["actions"][()],
                            {k: g["obs"][k][()] for k in FIDELITY_KEYS if "obs" in g and k in g["obs"]},
                            g["rewards"][()] if "rewards" in g else None)
               for i, g in enumerate(f["data"][n] for n in sorted(f["data"], key=lambda n: int(n.split("_")[1]))[:limit])]
    return env_args, eps


def replay_loop(hdf5: Path, repeats: int = 3, task: str = "lift", limit: int | None = None) -> dict[str, Any]:
    """The replay loop alone, in this process, on one core: every episode of the raw file through one warm
    Replayer (model loads, per-state signals and fidelity, the final step), with the fast path and through
    robosuite's own reward and success, alternating. States per second of each, and their ratio."""
    from benchmarks.timing import alternate, ratio
    from dtdata.sim.replay import Replayer

    env_args, eps = raw_episodes(hdf5, limit)
    signals = frozenset({"success", "dense"})
    reps = {fast: Replayer(env_args, task, signals, fast=fast) for fast in (True, False)}
    for rep in reps.values():
        rep.replay(eps[0])  # warm: the first full model load

    def side(rep: Replayer) -> float:
        t0 = time.perf_counter()
        for ep in eps:
            rep.replay(ep)
        return time.perf_counter() - t0

    def floor(final: bool) -> float:
        """MuJoCo's own work on the same states: per episode the same model load, per state only set-state,
        mj_kinematics and mj_collision (what the fast signals read), and with `final` the episode's one real
        step (robosuite's controller over its substeps) that replay takes for the unstored final state."""
        from dtdata.sim import env as E
        from dtdata.sim import fast_signals as FS

        rep = reps[True]
        t0 = time.perf_counter()
        for ep in eps:
            rep.load_model(ep.model_xml)
            for state in ep.states:
                FS.light_forward(rep.env, state)
            if final:
                E.step_to_next_state(rep.env, ep.states[-1], ep.actions[-1], initial_state=ep.states[0],
                                     previous_actions=ep.actions[:-1])
        return time.perf_counter() - t0

    t = alternate({"fast": lambda: side(reps[True]), "robosuite": lambda: side(reps[False]),
                   "floor": lambda: floor(False), "floor_final": lambda: floor(True)}, repeats)
    states = sum(len(ep.states) for ep in eps)
    for v in t.values():
        v["states_per_s"], v["states_per_s_best"] = states / v["median"], states / v["min"]
    r = ratio(t["robosuite"], t["fast"])
    return {"states": states, "episodes": len(eps), **t, "fast_vs_robosuite": r["median"],
            "fast_vs_robosuite_of_best": r["min"], "fast_vs_floor": t["floor"]["median"] / t["fast"]["median"],
            "fast_vs_floor_final": t["floor_final"]["median"] / t["fast"]["median"]}


def can_replay_loop(workdir: Path, mg: int, seed: int = 0, repeats: int = 3) -> dict[str, Any]:
    """`replay_loop` on a generated Can MG file of `mg` demos (kept in workdir between runs)."""
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate

    data = workdir / "can-data"
    path = data / "can_mg.hdf5"
    if _demos(path, seed) != mg:
        generate(GenerateConfig(out_dir=data, task="can", ph=0, mh=0, mg=mg, seed=seed, workers=2))
        (data / "bench.json").write_text(json.dumps({"seed": seed, "mg": mg}))
    return replay_loop(path, repeats, task="can")


def bench_relabel(workdir: Path, mg: int = 120, seed: int = 0, repeats: int = 3, full: bool = True,
                  can_mg: int = 30) -> dict[str, Any]:
    """Generate an MG file, convert it, then time the reference and robomimic's script and dtdata (1 and 2
    workers) on it, `repeats` rounds alternating the four; each side's min and median. Without `full`, only
    robomimic's script and dtdata's two runs (no reference, replay loop or profile)."""
    from benchmarks.timing import alternate, ratio
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert
    from dtdata.pipelines.generate import GenerateConfig
    from dtdata.pipelines.generate import run as generate

    workdir.mkdir(parents=True, exist_ok=True)
    data = workdir / "data"
    files = {"mg": data / "lift_mg.hdf5"}
    if _demos(files["mg"], seed) != mg:  # generation is deterministic: an earlier run's file is the same file
        files = generate(GenerateConfig(out_dir=data, task="lift", ph=0, mh=0, mg=mg, seed=seed, workers=2)).files
        (data / "bench.json").write_text(json.dumps({"seed": seed, "mg": mg}))
    store = workdir / "store"
    shutil.rmtree(store, ignore_errors=True)
    convert(ConvertConfig((files["mg"],), store))
    counts: dict[str, Any] = {}

    def reference() -> float:
        seconds, stdout = _timed([sys.executable, "-m", "benchmarks.bench_relabel", "--reference", str(store)])
        counts["reference"] = json.loads(stdout)
        return seconds

    def dtdata(workers: int) -> float:
        done = dtdata_relabel(store, workdir, workers=workers)
        counts["dtdata"] = done
        return done["seconds"]

    sides = {"reference": reference, "robomimic": lambda: robomimic_script(files["mg"], workdir),
             "dtdata_1": lambda: dtdata(1), "dtdata_2": lambda: dtdata(2)}
    if not full:
        del sides["reference"]
    t = alternate(sides, repeats)
    states = counts["dtdata"]["states"]
    assert not full or counts["reference"]["states"] == states
    for side in t.values():
        side["states_per_s"] = states / side["median"]
        side["states_per_s_best"] = states / side["min"]
    scaling, own = ratio(t["dtdata_1"], t["dtdata_2"]), ratio(t["robomimic"], t["dtdata_1"])
    if not full:
        return {"file": files["mg"].name, "episodes": counts["dtdata"]["episodes"], "states": states,
                "repeats": repeats, **t, "speedup_vs_robomimic": own["median"],
                "speedup_vs_robomimic_of_best": own["min"], "scaling_2_vs_1": scaling["median"],
                "scaling_2_vs_1_of_best": scaling["min"]}
    speedup = ratio(t["reference"], t["dtdata_1"])
    return {
        "file": files["mg"].name,
        "episodes": counts["dtdata"]["episodes"],
        "states": states,
        "repeats": repeats,
        **t,
        "speedup_vs_reference": speedup["median"],
        "speedup_vs_reference_of_best": speedup["min"],
        "speedup_vs_robomimic": own["median"],
        "speedup_vs_robomimic_of_best": own["min"],
        "scaling_2_vs_1": scaling["median"],
        "scaling_2_vs_1_of_best": scaling["min"],
        "replay_loop": replay_loop(files["mg"], repeats),
        "replay_loop_can": can_replay_loop(workdir, can_mg, seed, repeats) if can_mg > 0 else None,
        "profile": profile_relabel(store, workdir),
    }


def _demos(path: Path, seed: int) -> int | None:
    """Demos in a generated file this benchmark made with `seed` (None if there is none)."""
    stamp = path.parent / "bench.json"
    if not (path.is_file() and stamp.is_file()) or json.loads(stamp.read_text()).get("seed") != seed:
        return None
    import h5py

    with h5py.File(path, "r") as f:
        return len(f["data"])


def bench_relabel_scaling(workdir: Path, src: Path, scale: int = 5, repeats: int = 3) -> dict[str, Any]:
    """dtdata relabel with 1 and 2 workers, alternating, on `src` with every demo `scale` times (300 generated
    demos x 5 = 1500, the size of robomimic's own Lift MG file): the 2-worker ratio where replay, not the
    start-up one process pays, is most of the run."""
    from benchmarks.bench_images import write_image_file
    from benchmarks.timing import alternate, ratio
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert

    workdir.mkdir(parents=True, exist_ok=True)
    tiled = write_image_file(src, workdir / "data" / src.name, None, scale)
    store = workdir / "store"
    shutil.rmtree(store, ignore_errors=True)
    convert(ConvertConfig((tiled,), store))
    counts: dict[str, Any] = {}

    def dtdata(workers: int) -> float:
        counts["dtdata"] = done = dtdata_relabel(store, workdir, workers=workers)
        return done["seconds"]

    t = alternate({"dtdata_1": lambda: dtdata(1), "dtdata_2": lambda: dtdata(2)}, repeats)
    states = counts["dtdata"]["states"]
    for side in t.values():
        side["states_per_s"], side["states_per_s_best"] = states / side["median"], states / side["min"]
    scaling = ratio(t["dtdata_1"], t["dtdata_2"])
    return {"file": src.name, "scale": scale, "episodes": counts["dtdata"]["episodes"], "states": states,
            "repeats": repeats, **t, "scaling_2_vs_1": scaling["median"], "scaling_2_vs_1_of_best": scaling["min"]}


if __name__ == "__main__":
    if sys.argv[1:2] == ["--reference"]:  # one fresh process per timed run: see bench_relabel
        print(json.dumps(reference_relabel(Path(sys.argv[2]))))
        sys.exit(0)
    res = bench_relabel(Path(sys.argv[1] if len(sys.argv) > 1 else "bench-out/relabel"),
                        mg=int(sys.argv[2]) if len(sys.argv) > 2 else 120,
                        repeats=int(sys.argv[3]) if len(sys.argv) > 3 else 3)
    print(json.dumps({k: v for k, v in res.items() if k != "profile"}, indent=1))
    print(res["profile"])
