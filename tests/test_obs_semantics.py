"""Observation semantics against robomimic's own dataset_states_to_obs.py (tests/robomimic_oracle.py).

Generated files must equal what robomimic's script writes from their own states; relabel's fidelity check must
tell robomimic's single-pass files from fresh (two-pass) ones without a false alarm, and still catch a
perturbed state.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest

from dtdata.io.store import Store
from dtdata.pipelines.convert import ConvertConfig
from dtdata.pipelines.convert import run as convert
from dtdata.pipelines.relabel import RelabelConfig
from dtdata.pipelines.relabel import run as relabel

ROOT = Path(__file__).resolve().parents[1]
DONE_MODE = {"ph": 2, "mh": 2, "mg": 0, "mg_dense": 0}  # robomimic's choice per tier


def robomimic_extract_all(jobs: list[tuple[Path, str, int, bool]], work: Path) -> list[Path]:
    """robomimic's dataset_states_to_obs.py on each (src, out_name, done_mode, shaped), in one process (robosuite
    and robomimic imported once); each output lands beside its src."""
    argvs = [["dataset_states_to_obs", "--dataset", str(src), "--output_name", out_name, "--done_mode", str(mode)]
             + (["--shaped"] if shaped else []) for src, out_name, mode, shaped in jobs]
    (work / "jobs.json").write_text(json.dumps(argvs))
    cmd = [sys.executable, "-m", "tests.robomimic_oracle", "--batch", str(work / "jobs.json")]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return [src.parent / out_name for src, out_name, _, _ in jobs]


@pytest.fixture(scope="module")
def oracle_pairs(generated, can_generated, tmp_path_factory) -> dict[tuple[str, str], tuple[Path, Path]]:
    """(task, kind) -> (generated file, robomimic's extraction of its states), in a folder of their own."""
    keys, jobs = [], []
    for task, files in (("lift", generated), ("can", can_generated["files"])):
        out = tmp_path_factory.mktemp(f"oracle_{task}")
        for kind, path in files.items():
            ours = Path(shutil.copy(path, out / path.name))
            keys.append((task, kind, ours))
            jobs.append((ours, f"rm_{kind}.hdf5", DONE_MODE[kind], kind == "mg_dense"))
    theirs = robomimic_extract_all(jobs, tmp_path_factory.mktemp("oracle_jobs"))
    return {(task, kind): (ours, rm) for (task, kind, ours), rm in zip(keys, theirs, strict=True)}


def _attrs(obj: h5py.HLObject) -> dict:
    return {k: (v.tobytes() if isinstance(v, np.ndarray) else v) for k, v in obj.attrs.items()}


def _datasets(group: h5py.Group) -> list[str]:
    names: list[str] = []
    group.visititems(lambda k, v: names.append(k) if isinstance(v, h5py.Dataset) else None)
    return names


def final_step_differences(ours: Path, theirs: Path) -> list[str]:
    """Every difference between the two files, except on each demo's final step (next_obs, rewards, dones
    of the last row), where robomimic steps from a stale controller and dtdata keeps the true s_N."""
    diffs = []
    with h5py.File(ours) as a, h5py.File(theirs) as b:
        if sorted(a) != sorted(b):
            diffs.append(f"groups {sorted(a)} vs {sorted(b)}")
        if _attrs(a) != _attrs(b):
            diffs.append("root attrs")
        da, db = _attrs(a["data"]), _attrs(b["data"])
        env_a, env_b = json.loads(da.pop("env_args")), json.loads(db.pop("env_args"))
        if env_a != env_b:
            diffs.append(f"env_args {env_a} vs {env_b}")
        if da != db:
            diffs.append(f"data attrs {da} vs {db}")
        for name in a.get("mask", {}):
            if a["mask"][name][()].tobytes() != b["mask"][name][()].tobytes():
                diffs.append(f"mask/{name}")
        for demo in sorted(set(a["data"]) | set(b["data"])):
            if demo not in a["data"] or demo not in b["data"]:
                diffs.append(f"{demo}: only in one file")
                continue
            ga, gb = a["data"][demo], b["data"][demo]
            if _attrs(ga) != _attrs(gb):
                diffs.append(f"{demo} attrs {sorted(_attrs(ga))} vs {sorted(_attrs(gb))}")
            keys_a, keys_b = _datasets(ga), _datasets(gb)
            if sorted(keys_a) != sorted(keys_b):
                diffs.append(f"{demo}: datasets {sorted(set(keys_a) ^ set(keys_b))} in one file only")
            for key in sorted(set(keys_a) & set(keys_b)):
                x, y = ga[key][()], gb[key][()]
                if x.dtype != y.dtype or x.shape != y.shape:
                    diffs.append(f"{demo}/{key}: {x.dtype}{x.shape} vs {y.dtype}{y.shape}")
                    continue
                stale_last = key.startswith("next_obs/") or key in ("rewards", "dones")
                if stale_last:
                    x, y = x[:-1], y[:-1]
                if x.tobytes() != y.tobytes():
                    rows = np.flatnonzero((x != y).reshape(len(x), -1).any(1))
                    diffs.append(f"{demo}/{key}: rows {rows[:5].tolist()} differ")
    return diffs


@pytest.mark.parametrize(("task", "kind"), [("lift", k) for k in DONE_MODE] + [("can", "ph"), ("can", "mg"),
                                                                                ("can", "mg_dense")])
def test_generated_files_equal_robomimic_extraction(oracle_pairs, task, kind):
    ours, theirs = oracle_pairs[task, kind]
    assert final_step_differences(ours, theirs) == []


def test_final_step_is_the_true_one(oracle_pairs, tmp_path):
    """On the final step generate keeps the true s_N: its reward is relabel's exact replay, which steps from
    restored controllers; robomimic's own final step is the one that may differ."""
    ours, _ = oracle_pairs["lift", "mg_dense"]
    store = tmp_path / "store"
    convert(ConvertConfig((ours,), store))
    relabel(RelabelConfig(store, rewards=("dense",)))
    st = Store.open(store)
    steps = st.read_steps("lift", ["episode", "step", "reward", "reward.dense"]).sort_by(
        [("episode", "ascending"), ("step", "ascending")])
    np.testing.assert_allclose(steps["reward"].to_numpy(), steps["reward.dense"].to_numpy(), rtol=0, atol=1e-9)


def _convert_relabel(path: Path, store: Path, strict: float | None = None) -> Path:
    convert(ConvertConfig((path,), store, source="ph"))
    relabel(RelabelConfig(store, strict=strict))
    return store


def _fresh_copy(src: Path, path: Path) -> Path:
    """`src` with every `object` observation read fresh (two passes) from its states."""
    from dtdata.sim import env as E

    shutil.copy(src, path)
    with h5py.File(path, "a") as f:
        env = E.make_env(json.loads(f["data"].attrs["env_args"]))
        for demo in f["data"]:
            g = f["data"][demo]
            E.restore_model(env, g.attrs["model_file"], cache=False)
            fresh = []
            for state in g["states"][()]:
                E.set_state(env, state)
                fresh.append(E.observe(env, "fresh")["object"])
            g["obs/object"][...] = np.stack(fresh)
    return path


@pytest.fixture(scope="module")
def can_stores(oracle_pairs, tmp_path_factory) -> dict[str, Path]:
    """Relabelled stores of robomimic's Can PH extraction ("robomimic") and of its fresh copy ("fresh"),
    both with --strict 1e-6: no false alarm on either."""
    root = tmp_path_factory.mktemp("can_stores")
    _, theirs = oracle_pairs["can", "ph"]
    return {"robomimic": _convert_relabel(theirs, root / "robomimic", strict=1e-6),
            "fresh": _convert_relabel(_fresh_copy(theirs, root / "fresh.hdf5"), root / "fresh", strict=1e-6)}


def test_robomimic_can_files_are_recognised_not_flagged(oracle_pairs, can_stores, tmp_path):
    """robomimic's Can files lag on the object-to-eef values: fidelity says so, and --strict 1e-6 passes."""
    stores = {"ph": can_stores["robomimic"],
              "mg_dense": _convert_relabel(oracle_pairs["can", "mg_dense"][1], tmp_path / "mg", strict=1e-6)}
    for store in stores.values():
        eps = Store.open(store).episodes("can")
        assert eps["fidelity.obs_mode"].to_list() == ["robomimic"] * eps.height
        assert eps["fidelity.obs_err.object"].max() == 0.0
        assert eps["fidelity.obs_lag"].min() > 1e-2  # the lag robomimic's single pass leaves
        assert not eps["fidelity.diverged"].any()
        assert eps["fidelity.reward_mismatch"].sum() == 0 and eps["fidelity.done_mismatch"].sum() == 0


def test_fresh_files_are_recognised(can_stores):
    """The same Can states with every observation read in two passes (fresh): obs_mode fresh, no alarm."""
    eps = Store.open(can_stores["fresh"]).episodes("can")
    assert eps["fidelity.obs_mode"].to_list() == ["fresh"] * eps.height
    assert eps["fidelity.obs_err.object"].max() < 1e-6
    assert eps["fidelity.obs_lag"].max() == 0.0


def test_perturbed_state_is_caught(oracle_pairs, tmp_path):
    """A can moved by 1 cm in one recorded state matches neither semantics: diverged, and --strict fails."""
    from dtdata.errors import SimulationError

    _, theirs = oracle_pairs["can", "ph"]
    path = tmp_path / "moved.hdf5"
    shutil.copy(theirs, path)
    with h5py.File(path, "a") as f:
        g = f["data/demo_0"]
        states, can_pos = g["states"][()], g["obs/object"][:, 7:10]
        # the can's free-joint position in the flattened state: the qpos entries equal to its recorded pose
        col = next(j for j in range(states.shape[1] - 2) if np.array_equal(states[:, j : j + 3], can_pos))
        states[5, col] += 0.01
        g["states"][...] = states
    store = tmp_path / "store"
    convert(ConvertConfig((path,), store, source="ph"))
    with pytest.raises(SimulationError, match="replay deviates"):
        relabel(RelabelConfig(store, strict=1e-3))
    relabel(RelabelConfig(store))
    eps = Store.open(store).episodes("can").sort("demo")  # demo_0 holds the moved can, demo_1 is untouched
    assert eps["demo"].to_list() == ["demo_0", "demo_1"]
    assert eps["fidelity.obs_mode"].to_list() == ["diverged", "robomimic"]
    assert eps["fidelity.diverged"].to_list() == [True, False]
    assert eps["fidelity.obs_err.object"][0] > 5e-3


@pytest.mark.parametrize("mode", ["robomimic", "fresh"])
def test_rollout_observations_follow_the_mode(mode):
    """What evaluation feeds a policy equals what the mode's extraction reads from the rollout's own states
    (robomimic: dataset_states_to_obs.py's single pass), not what env.step() returned."""
    from dtdata.sim import env as E
    from dtdata.sim import rollout as RO

    args = E.default_env_args("can", reward_shaping=True)
    env = E.make_env(args, seed=0)
    ep = RO.EpisodeRollout(seed=4, target_return=0.0)
    obs = RO._begin(env, ep, mode)
    rng = np.random.default_rng(0)
    seen = []
    for _ in range(12):
        seen.append(obs)
        obs = RO._step(env, ep, rng.uniform(-1, 1, 7), mode)
    replay = E.make_env(args)
    E.restore_model(replay, ep.model_xml, cache=False)
    if mode == "robomimic":
        E.prime_observations(replay)
    for state, got in zip(ep.states, seen, strict=True):
        E.set_state(replay, state)
        want = E.observe(replay, mode)
        for key in ("object", "robot0_eef_pos", "robot0_joint_pos"):
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)


def test_evaluation_uses_the_training_data_semantics(can_stores, tmp_path):
    """evaluate reads the training sources' fidelity.obs_mode and records it in eval.json."""
    from dtdata.pipelines import evaluate as EV
    from dtdata.pipelines import train as T

    for mode, store in can_stores.items():
        copy = tmp_path / f"store_{mode}"
        shutil.copytree(store, copy)
        out = tmp_path / f"run_{mode}"
        T.run(T.TrainPipelineConfig(inputs=(copy,), out=out, model="bc", steps=2, batch_size=8, warmup_steps=1,
                                    device="cpu",
                                    eval_episodes=0))
        assert EV.training_obs_mode(EV.read_run(out)) == (mode, "fidelity")
        EV.run(EV.EvaluateConfig(out, episodes=1, horizon=3, record=False))
        written = json.loads((out / EV.EVAL_FILE).read_text())
        assert (written["obs_mode"], written["obs_mode_from"]) == (mode, "fidelity")


def test_training_obs_mode_without_a_record_is_robomimic(tmp_path):
    """No store (or no fidelity columns) to read: robomimic's semantics, said to be a default."""
    from dtdata.io.runs import RunRecord
    from dtdata.pipelines.evaluate import training_obs_mode

    info = {"resolved": {"store": str(tmp_path / "gone"), "task": "can"}, "data": {"by_source": {"ph": {}}}}
    assert training_obs_mode(RunRecord.of(info)) == ("robomimic", "default")
