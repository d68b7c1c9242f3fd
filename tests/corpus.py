"""A corpus of robomimic files as robomimic users have them, made by robosuite's and robomimic's own code.

For Lift and Can: scripted expert demos recorded through robosuite's `DataCollectionWrapper` and gathered by
robosuite's own `gather_demonstrations_as_hdf5` (imported from robosuite.scripts.collect_human_demonstrations;
in robosuite 1.5.2 that module loads no input device at import), then, with robomimic's scripts:

    raw          conversion/convert_robosuite.py on the gathered demo.hdf5 (states and actions only)
    ld_d0        dataset_states_to_obs.py --done_mode 0                       (low-dim, sparse rewards)
    ld_d2        dataset_states_to_obs.py --done_mode 2
    ld_d0_shaped dataset_states_to_obs.py --done_mode 0 --shaped              (dense rewards)
    ld_d2_shaped dataset_states_to_obs.py --done_mode 2 --shaped
    image        dataset_states_to_obs.py --done_mode 2 --camera_names agentview robot0_eye_in_hand, 84x84
                 on a collection of one demo cut to its first IMAGE_STEPS steps (rendering costs ~70 ms a frame
                 a camera on CPU: Can's whole demo took most of the corpus's build; robosuite's gatherer keeps
                 only successful demos, so the cut is made after it; `--n 1` would keep masks naming demos the
                 file lacks, which dtdata rejects as inconsistent)
    pre15        ld_d2 with the env_args of a robosuite 1.4 recording: robomimic v0.3's env_kwargs with a flat
                 OSC_POSE controller config, env_version 1.4.1 (robomimic itself cannot build this env under robosuite 1.5)

Everything runs in one subprocess (`python -m tests.corpus OUT`), with robomimic's unused imports stubbed
(tests.robomimic_oracle), so robosuite and robomimic are imported once. `corpus.json` in OUT maps
task -> kind -> file.
"""

from __future__ import annotations

import copy
import json
import os
import runpy
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

TASKS = {"lift": "Lift", "can": "PickPlaceCan"}
DEMOS = {"lift": 3, "can": 2}
MAX_STEPS = {"lift": 150, "can": 400}
LINGER = 3  # steps recorded after the first success
IMAGE_STEPS = 15  # the image file's one demo: the first steps of the first expert demo
LOW_DIM = {
    "ld_d0": ["--done_mode", "0"],
    "ld_d2": ["--done_mode", "2"],
    "ld_d0_shaped": ["--done_mode", "0", "--shaped"],
    "ld_d2_shaped": ["--done_mode", "2", "--shaped"],
}
IMAGE_ARGS = ["--done_mode", "2", "--camera_names", "agentview", "robot0_eye_in_hand",
              "--camera_height", "84", "--camera_width", "84"]
KINDS = ("raw", *LOW_DIM, "image", "pre15")

#: env_kwargs as robomimic's files for robosuite 1.2-1.4 record them (EnvRobosuite.serialize of robomimic v0.3)
PRE15_ENV_KWARGS = {
    "has_renderer": False, "has_offscreen_renderer": False, "ignore_done": True, "use_object_obs": True,
    "use_camera_obs": False, "control_freq": 20, "robots": ["Panda"], "camera_depths": False,
    "camera_heights": 84, "camera_widths": 84,
}

#: the controller config robomimic's robosuite 1.4 files carry (robomimic v0.3 env_args, OSC_POSE defaults)
FLAT_OSC_POSE = {
    "type": "OSC_POSE", "input_max": 1, "input_min": -1,
    "output_max": [0.05, 0.05, 0.05, 0.5, 0.5, 0.5], "output_min": [-0.05, -0.05, -0.05, -0.5, -0.5, -0.5],
    "kp": 150, "damping": 1, "impedance_mode": "fixed", "kp_limits": [0, 300], "damping_limits": [0, 10],
    "position_limits": None, "orientation_limits": None, "uncouple_pos_ori": True, "control_delta": True,
    "interpolation": None, "ramp_ratio": 0.2,
}


def build(out: Path, timeout: float = 600) -> dict[str, dict[str, Path]]:
    """Make the corpus in `out` (a fresh folder) and return task -> kind -> path."""
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path(__file__).resolve().parents[1])}
    proc = subprocess.run([sys.executable, "-m", "tests.corpus", str(out)], env=env, capture_output=True,
                          text=True, timeout=timeout)
    if proc.returncode != 0:
        raise RuntimeError(f"corpus build failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-6000:]}")
    return load(out)


def load(out: Path) -> dict[str, dict[str, Path]]:
    manifest = json.loads((out / "corpus.json").read_text())
    return {task: {kind: out / rel for kind, rel in kinds.items()} for task, kinds in manifest.items()}


# --- inside the subprocess ------------------------------------------------------------------------------


def collect(task: str, out_dir: Path, n: int, seed: int) -> tuple[Path, Path]:
    """n scripted expert demos of `task` collected as robosuite's collect_human_demonstrations does, gathered
    into out_dir/demo.hdf5, and the first of them alone, cut to IMAGE_STEPS steps, into out_dir/one/demo.hdf5."""
    import robosuite as suite
    from robosuite.controllers import load_composite_controller_config
    from robosuite.scripts.collect_human_demonstrations import gather_demonstrations_as_hdf5
    from robosuite.wrappers import DataCollectionWrapper

    from dtdata.sim import scripted

    config = {
        "env_name": TASKS[task],
        "robots": ["Panda"],
        "controller_configs": load_composite_controller_config(controller="BASIC", robot="Panda"),
    }
    env = suite.make(**config, has_renderer=False, has_offscreen_renderer=False, ignore_done=True,
                     use_camera_obs=False, reward_shaping=True, control_freq=20, seed=seed)
    tmp = Path(tempfile.mkdtemp(prefix=f"raw_{task}_", dir=out_dir))
    env = DataCollectionWrapper(env, str(tmp))
    rng = np.random.default_rng(seed)
    for _ in range(n):
        env.reset()
        policy = scripted.PickPolicy(scripted.EXPERT, rng, scripted.task_geometry(env.env, task))
        first = None
        for t in range(MAX_STEPS[task]):
            env.step(policy.act(*scripted.task_inputs(env.env, task)))
            if first is None and env.env._check_success():
                first = t
            if first is not None and t - first >= LINGER:
                break
    env.close()
    gather_demonstrations_as_hdf5(str(tmp), str(out_dir), json.dumps(config))
    one = out_dir / "one"
    (one / "episodes").mkdir(parents=True)
    first = sorted(tmp.iterdir())[0]
    shutil.move(str(first), one / "episodes" / first.name)
    gather_demonstrations_as_hdf5(str(one / "episodes"), str(one), json.dumps(config))
    cut(one / "demo.hdf5", IMAGE_STEPS)
    shutil.rmtree(tmp)
    shutil.rmtree(one / "episodes")
    return out_dir / "demo.hdf5", one / "demo.hdf5"


def cut(path: Path, steps: int) -> None:
    """Every demo in a gathered demo.hdf5 cut to its first `steps` states and actions."""
    import h5py

    with h5py.File(path, "a") as f:
        for demo in f["data"].values():
            for name in [k for k in demo if isinstance(demo[k], h5py.Dataset)]:
                data = demo[name][:steps]
                del demo[name]
                demo.create_dataset(name, data=data)


def robomimic_script(name: str, *args: str) -> None:
    from tests.robomimic_oracle import script_path

    path = script_path(name)
    argv = sys.argv
    sys.argv = [str(path), *args]
    try:
        runpy.run_path(str(path), run_name="__main__")
    finally:
        sys.argv = argv


def pre15_copy(src: Path, dst: Path) -> None:
    import h5py

    shutil.copyfile(src, dst)
    with h5py.File(dst, "a") as f:
        env_args = json.loads(f["data"].attrs["env_args"])
        env_args["env_version"] = "1.4.1"
        env_args["env_kwargs"] = {**PRE15_ENV_KWARGS, "controller_configs": copy.deepcopy(FLAT_OSC_POSE),
                                  "reward_shaping": env_args["env_kwargs"].get("reward_shaping", False)}
        f["data"].attrs["env_args"] = json.dumps(env_args, indent=4)


def main(out: Path) -> None:
    from tests.robomimic_oracle import install_stubs

    install_stubs()
    out.mkdir(parents=True, exist_ok=True)
    manifest: dict[str, dict[str, str]] = {}
    for seed, task in enumerate(TASKS):
        d = out / task
        d.mkdir(exist_ok=True)
        raw, one = collect(task, d, DEMOS[task], seed)
        robomimic_script("conversion/convert_robosuite", "--dataset", str(raw))
        robomimic_script("conversion/convert_robosuite", "--dataset", str(one))
        kinds = {"raw": raw}
        for kind, args in LOW_DIM.items():
            robomimic_script("dataset_states_to_obs", "--dataset", str(raw), "--output_name", f"{kind}.hdf5",
                             *args)
            kinds[kind] = d / f"{kind}.hdf5"
        robomimic_script("dataset_states_to_obs", "--dataset", str(one), "--output_name", "image.hdf5",
                         *IMAGE_ARGS)
        kinds["image"] = one.parent / "image.hdf5"
        pre15_copy(kinds["ld_d2"], d / "pre15.hdf5")
        kinds["pre15"] = d / "pre15.hdf5"
        manifest[task] = {k: str(p.relative_to(out)) for k, p in kinds.items()}
    (out / "corpus.json").write_text(json.dumps(manifest, indent=2))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
