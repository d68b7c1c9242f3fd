"""`dtdata obs` against robomimic's own dataset_states_to_obs.py on the same states-only file.

States-only inputs are what robomimic's conversion script (convert_robosuite.py) leaves: each demo's states,
actions and model_file, no obs (tests/raw_files.py makes them from generated files).
Low-dim and camera frames must equal robomimic's output bit for bit, except the last next_obs row, where
robomimic steps from a stale controller and dtdata from the restored one (as relabel and generate do).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pyarrow as pa
import pytest
from typer.testing import CliRunner

from dtdata import schemas as S
from dtdata.cli import app
from dtdata.io.shards import ShardSet
from dtdata.io.store import Store
from tests.raw_files import states_only
from tests.test_bad_input import snapshot

ROOT = Path(__file__).resolve().parents[1]
CAMERAS = ("agentview", "robot0_eye_in_hand")
runner = CliRunner()


def robomimic_extract(src: Path, out_name: str, *extra: str) -> Path:
    cmd = [sys.executable, "-m", "tests.robomimic_oracle", "dataset_states_to_obs", "--dataset", str(src),
           "--output_name", out_name, "--done_mode", "2", *extra]
    env = {**os.environ, "PYTHONPATH": str(ROOT), "OMP_NUM_THREADS": "1"}
    proc = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    return src.parent / out_name


def _cli(*args):
    result = runner.invoke(app, [*map(str, args)])
    assert result.exit_code == 0, result.output
    return result


def _store_of(src: Path, out: Path) -> Path:
    _cli("convert", src, "--out", out, "--source", "ph")
    return out


def obs_differences(ours: Path, theirs: Path) -> tuple[list[str], dict[str, int]]:
    """Every obs/next_obs dataset of `theirs` that `ours` lacks or holds differently (dtype, shape, bytes;
    the last next_obs row excepted), and per image key the largest pixel difference."""
    diffs, pixels = [], {}
    with h5py.File(ours, "r") as a, h5py.File(theirs, "r") as b:
        assert sorted(a["data"]) == sorted(b["data"])
        for demo in b["data"]:
            for key in ("states", "actions"):
                if a["data"][demo][key][()].tobytes() != b["data"][demo][key][()].tobytes():
                    diffs.append(f"{demo}/{key}")
            for group in ("obs", "next_obs"):
                if sorted(a["data"][demo].get(group, {})) != sorted(b["data"][demo][group]):
                    diffs.append(f"{demo}/{group}: keys {sorted(a['data'][demo].get(group, {}))}")
                    continue
                for key in b["data"][demo][group]:
                    x, y = a["data"][demo][group][key][()], b["data"][demo][group][key][()]
                    if group == "next_obs":
                        x, y = x[:-1], y[:-1]
                    if x.dtype != y.dtype or x.shape != y.shape:
                        diffs.append(f"{demo}/{group}/{key}: {x.dtype}{x.shape} vs {y.dtype}{y.shape}")
                    elif key.endswith("_image"):
                        pixels[key] = max(pixels.get(key, 0), int(np.abs(x.astype(int) - y.astype(int)).max()))
                    elif x.tobytes() != y.tobytes():
                        diffs.append(f"{demo}/{group}/{key}: max |d| {np.abs(x - y).max():.3g}")
    return diffs, pixels


@pytest.fixture(scope="module")
def raw_lift(generated, tmp_path_factory) -> Path:
    """The generated Lift PH demos as a states-only file."""
    return states_only(generated["ph"], tmp_path_factory.mktemp("obs_raw") / "raw.hdf5")


def test_low_dim_equals_robomimic_bit_for_bit(raw_lift, tmp_path):
    theirs = robomimic_extract(raw_lift, "rm_low_dim.hdf5")
    store = _store_of(raw_lift, tmp_path / "store")
    result = json.loads(_cli("obs", store, "--next-obs", "--json").stdout)
    assert result["tasks"][0]["episodes"] == 4 and result["tasks"][0]["blank_frames"] == []
    _cli("export", store, "--out", tmp_path / "back.hdf5")
    diffs, _ = obs_differences(tmp_path / "back.hdf5", theirs)
    assert diffs == []
    manifest = Store.open(store).task("lift")
    assert manifest["obs"]["columns"]["obs.object"]["mode"] == "robomimic"
    assert manifest["columns"]["obs.robot0_eef_quat_site"]["dtype"] == "<f4"  # robomimic's dtype, as recorded


def test_images_equal_robomimic(generated, tmp_path):
    """Two cameras, 84x84, on two demos cut to five states; the renderer here (EGL, Mesa llvmpipe) is
    deterministic: the largest pixel difference measured is 0."""
    raw = states_only(generated["ph"], tmp_path / "raw.hdf5", demos=2, steps=5)
    theirs = robomimic_extract(raw, "rm_image.hdf5", "--camera_names", *CAMERAS, "--camera_height", "84",
                               "--camera_width", "84")
    store = _store_of(raw, tmp_path / "store")
    _cli("obs", store, "--cameras", ",".join(CAMERAS), "--next-obs", "--workers", "2")
    _cli("export", store, "--out", tmp_path / "back.hdf5")
    diffs, pixels = obs_differences(tmp_path / "back.hdf5", theirs)
    assert diffs == []
    assert pixels == {f"{c}_image": 0 for c in CAMERAS}
    s = Store.open(store)
    entry = s.files("lift")[0]
    assert set(entry.frames_columns) == {f"{g}.{c}_image" for g in ("obs", "next_obs") for c in CAMERAS}
    assert s.task("lift")["obs"]["image_orientation"] == "top-down"
    assert s.task("lift")["obs"]["columns"]["obs.agentview_image"]["renderer"] in ("egl", "osmesa")


def test_fresh_mode_on_can_gives_two_pass_values(can_generated, tmp_path):
    """Can's object-to-eef sensors read the can pose before it is updated: robomimic's single pass lags (and
    --mode robomimic lags as it does, bit for bit), two passes of robosuite's own observables give the current
    state's values, and so does --mode fresh."""
    import robosuite  # noqa: F401  (robosuite's own observables are the oracle here)

    from dtdata.sim import env as E

    raw = states_only(can_generated["files"]["ph"], tmp_path / "raw.hdf5", steps=40)
    store = _store_of(raw, tmp_path / "store")
    _cli("obs", store, "--mode", "fresh", "--keys", "object")
    fresh = _column(store, "can", "obs.object")
    _cli("obs", store, "--keys", "object")
    single = _column(store, "can", "obs.object")
    want = []
    with h5py.File(raw, "r") as f:
        env = E.make_env(json.loads(f["data"].attrs["env_args"]))
        for demo in ("demo_0", "demo_1"):
            E.restore_model(env, f["data"][demo].attrs["model_file"])
            for state in f["data"][demo]["states"][()]:
                env.sim.set_state_from_flattened(state)
                env.sim.forward()
                env._get_observations(force_update=True)
                want.append(env._get_observations(force_update=True)["object-state"])
    assert np.array_equal(fresh, np.array(want))
    with h5py.File(robomimic_extract(raw, "rm_can.hdf5"), "r") as f:  # the second demo's model is patched in
        theirs = np.concatenate([f["data"][d]["obs/object"][()] for d in ("demo_0", "demo_1")])
    assert theirs.tobytes() == single.tobytes()
    assert np.abs(single - fresh).max() > 1e-3  # the modes do differ on Can
    assert S.ColumnSpec.from_dict(Store.open(store).task("can")["columns"]["obs.object"]).shape == (14,)
    assert Store.open(store).episodes("can")["fidelity.obs_mode"].to_list() == ["robomimic"] * 2


def _column(store: Path, task: str, column: str) -> np.ndarray:
    table = Store.open(store).read_steps(task, [column]).sort_by([("episode", "ascending"), ("step", "ascending")])
    return np.stack(table[column].to_numpy(zero_copy_only=False))


def test_other_frames_are_kept_row_for_row(generated, tmp_path):
    """Re-extracting one camera of an image store replaces that one and carries the other over unchanged."""
    from tests.image_store import add_cameras, recorded_frames

    src = add_cameras(states_only(generated["ph"], tmp_path / "raw.hdf5", demos=2, steps=4), tmp_path / "img.hdf5")
    store = _store_of(src, tmp_path / "store")
    _cli("obs", store, "--keys", "none", "--cameras", "agentview")
    _cli("export", store, "--out", tmp_path / "back.hdf5")
    for demo in ("demo_0", "demo_1"):
        kept = recorded_frames(tmp_path / "back.hdf5", demo, "robot0_eye_in_hand")
        assert np.array_equal(kept, recorded_frames(src, demo, "robot0_eye_in_hand"))
        rendered = recorded_frames(tmp_path / "back.hdf5", demo, "agentview")
        assert rendered.shape == (4, 84, 84, 3) and rendered.dtype == np.uint8
        assert not np.array_equal(rendered, recorded_frames(src, demo, "agentview"))


def test_blank_frames_are_found():
    from dtdata.sim.observe import blank_frames

    frames = np.random.default_rng(0).integers(0, 255, (4, 8, 8, 3), dtype=np.uint8)
    frames[1] = 0
    frames[3] = 17
    assert blank_frames(frames) == [1, 3]


def test_an_episode_missing_from_the_results_fails(raw_lift, tmp_path):
    """A finished shard that lacks an episode (a stale or damaged one) is caught before anything is written."""
    from dtdata import runner as replay_runner
    from dtdata.pipelines import obs as pipeline

    store = _store_of(raw_lift, tmp_path / "store")
    config = pipeline.ObsConfig(store, keys=("robot0_eef_pos",))
    s = Store.open(store)
    shards = ShardSet(s.path, "obs", pipeline._shard_key(s, "lift", config, config.request(False)))
    plan = replay_runner.plan_shards(s, s.meta("lift").files()[0], config.shard_episodes)
    assert len(plan) == 1 and len(plan[0].episodes) == 4
    first = s.read_steps("lift", [S.STATE]).filter(pa.compute.equal(pa.compute.field("episode"), 0))
    n = first.num_rows
    shards.write(plan[0].id, pa.table({
        S.EPISODE: pa.array(np.zeros(n, np.int64)), S.STEP: pa.array(np.arange(n, dtype=np.int32)),
        "obs.robot0_eef_pos": pa.FixedSizeListArray.from_arrays(pa.array(np.zeros(3 * n)), 3)}),
        {"specs": {"obs.robot0_eef_pos": S.ColumnSpec("obs.robot0_eef_pos", "obs/robot0_eef_pos", "<f8", (3,))
                   .to_dict()}, "blank": [], "shard": plan[0].id})
    before = snapshot(store)
    result = runner.invoke(app, ["obs", str(store), "--keys", "robot0_eef_pos"])
    assert result.exit_code == 1
    assert "error: raw.hdf5: obs: observations cover" in result.stderr and "episodes missing: [1, 2, 3]" in result.stderr
    assert snapshot(store) == before


@pytest.mark.parametrize("args,code,message", [
    (["--keys", "no_such_key"], 2, "--keys: no low-dim observation 'no_such_key'"),
    (["--cameras", "nowhere"], 2, "--cameras: no camera 'nowhere'"),
    (["--keys", "none"], 2, "nothing to extract"),
    (["--mode", "stale"], 2, "--mode must be one of robomimic, fresh"),
])
def test_bad_usage(raw_lift, tmp_path, args, code, message):
    store = _store_of(raw_lift, tmp_path / "store")
    before = snapshot(store)
    result = runner.invoke(app, ["obs", str(store), *args])
    assert result.exit_code == code, result.output
    assert message in result.stderr
    assert snapshot(store) == before


def test_store_without_states(generated, tmp_path):
    src = tmp_path / "nostates.hdf5"
    states_only(generated["ph"], src, demos=1)
    with h5py.File(src, "a") as f:
        del f["data/demo_0/states"]
    store = _store_of(src, tmp_path / "store")
    before = snapshot(store)
    result = runner.invoke(app, ["obs", str(store)])
    assert result.exit_code == 1
    assert result.stderr.strip() == ("error: nostates.hdf5: states: missing dataset: observations are computed "
                                     "from the recorded states")
    assert snapshot(store) == before


def test_interrupted_obs_resumes_from_finished_shards(raw_lift, tmp_path, monkeypatch):
    """A worker lost mid-run costs only its shard: the re-run observes only what is left, same result."""
    import dtdata.sim.observe as observe
    from dtdata.pipelines import obs as pipeline

    clean = _store_of(raw_lift, tmp_path / "clean")
    broken = _store_of(raw_lift, tmp_path / "broken")
    pipeline.run(pipeline.ObsConfig(clean, keys=("object",), shard_episodes=1))
    real = observe.observe_in_worker
    calls: list[int] = []

    def dies_on_episode_2(request, item):
        calls.append(item[1].episode)
        if item[1].episode == 2:
            raise RuntimeError("worker lost")
        return real(request, item)

    monkeypatch.setattr(observe, "observe_in_worker", dies_on_episode_2)
    before = snapshot(broken)
    with pytest.raises(RuntimeError, match="worker lost"):
        pipeline.run(pipeline.ObsConfig(broken, keys=("object",), shard_episodes=1))
    assert {k: v for k, v in snapshot(broken).items() if not k.startswith(".shards-")} == before
    assert len(list(broken.glob(".shards-obs-*/*.parquet"))) == 2  # episodes 0 and 1 finished

    calls.clear()
    monkeypatch.setattr(observe, "observe_in_worker", lambda *a: (calls.append(a[-1][1].episode), real(*a))[1])
    result = pipeline.run(pipeline.ObsConfig(broken, keys=("object",), shard_episodes=1))
    assert result.tasks[0].resumed_shards == 2 and calls == [2, 3]
    assert np.array_equal(_column(broken, "lift", "obs.object"), _column(clean, "lift", "obs.object"))
    assert not list(broken.glob(".shards-*"))
