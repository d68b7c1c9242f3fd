"""Can end to end through the CLI, on a few generated demos: generate -> convert -> relabel -> quality ->
select -> export (bit-exact after relabel and select) -> train -> evaluate -> inspect; the cut-demo oracle
of the final transition and the model patcher on Can models."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dtdata import rewards as R
from dtdata import schemas as S
from dtdata.cli import app
from dtdata.io.store import Store
from tests.conftest import CAN_SIZES
from tests.h5compare import differences
from tests.oracles import check_final_steps_against_cut_oracle

runner = CliRunner()
TASK = "can"


def _cli(*args: str) -> dict:
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def can_files(can_generated) -> dict[str, Path]:
    """`dtdata generate --task can` by the CLI (tests/conftest.py, shared with the other Can tests)."""
    return can_generated["files"]


@pytest.fixture(scope="module")
def can_store(can_files, tmp_path_factory) -> Path:
    """The PH and MG files through convert, relabel (all rewards), quality and a selection, by the CLI."""
    store = tmp_path_factory.mktemp("can_store") / "store"
    _cli("convert", str(can_files["ph"]), str(can_files["mg"]), "--out", str(store))
    _cli("relabel", str(store))
    _cli("quality", str(store))
    _cli("select", str(store), "--top", "50%", "--name", "top")
    return store


def test_generate_writes_can_files(can_generated, can_files):
    import h5py

    rows = can_generated["doc"]["rows"]
    assert {row["source"] for row in rows} == {"ph", "mg", "mg_dense"} == set(can_files)
    assert all(p.is_file() for p in can_files.values())

    with h5py.File(can_files["ph"], "r") as h5:
        assert json.loads(h5["data"].attrs["env_args"])["env_name"] == "PickPlaceCan"
        assert len(h5["data"]) == CAN_SIZES["ph"]
        demo = h5["data/demo_0"]
        assert demo["states"].shape[1] == 71 and demo["obs/object"].shape[1] == 14


def test_store_is_relabelled_ranked_and_selected(can_store):
    store = Store.open(can_store)
    assert list(store.manifest["tasks"]) == [TASK]
    tm = store.task(TASK)
    assert set(tm["rewards"]) == set(R.REWARDS) and "top" in tm["selections"]
    eps = store.episodes(TASK)
    assert eps.height == CAN_SIZES["ph"] + CAN_SIZES["mg"]
    assert eps.filter(eps["source"] == "ph")["success"].all()  # the scripted expert lifts and places the can
    assert not eps["fidelity.diverged"].any()
    names = store.steps_schema(TASK).names
    for col in (S.reward_column("dense"), S.reward_column("semi-sparse"), S.SUCCESS):
        assert col in names, col


@pytest.mark.parametrize("source", ["ph", "mg"])
def test_export_is_bit_exact_after_relabel_and_select(can_store, can_files, tmp_path, source):
    out = tmp_path / f"{source}.hdf5"
    doc = _cli("export", str(can_store), "--source", source, "--out", str(out))
    assert doc["episodes"] == CAN_SIZES[source]
    assert differences(can_files[source], out) == []


@pytest.mark.parametrize("source", ["ph", "mg"])
def test_final_step_equals_recorded_next_state(can_files, tmp_path, source):
    errors = check_final_steps_against_cut_oracle(can_files[source], tmp_path)
    assert len(errors) == CAN_SIZES[source]


def test_model_patcher_on_can_models(can_files):
    """Can's objects weigh only through their meshes, so the patcher takes the shared model as it is and
    declines any other (a bin's leg thicker), leaving the live model untouched; a Replayer then compiles in full and
    replays a demo on the changed model exactly as a fresh Replayer does."""
    import h5py
    import mujoco

    from dtdata.sim import env as E
    from dtdata.sim.models import ModelPatcher
    from dtdata.sim.replay import EpisodeInput, Replayer

    with h5py.File(can_files["ph"], "r") as h5:
        env_args = json.loads(h5["data"].attrs["env_args"])
        raw = h5["data/demo_0"].attrs["model_file"]
        states, actions = h5["data/demo_0/states"][:40], h5["data/demo_0/actions"][:40]
    env = E.make_env(E.default_env_args(TASK, reward_shaping=True))
    base = E.edit_model_xml(env, raw)
    env.close()
    moved = base.replace('name="bin2_leg1_visual" size="0.01 0.4"', 'name="bin2_leg1_visual" size="0.012 0.4"')
    assert moved != base
    live = mujoco.MjModel.from_xml_string(base)
    patcher = ModelPatcher(base, live)
    assert patcher.patch(base)
    before = {f: getattr(live, f).copy() for f in ("body_pos", "geom_size", "body_mass", "geom_friction")}
    assert not patcher.patch(moved)
    for name, value in before.items():
        assert np.array_equal(getattr(live, name), value), name

    signals = frozenset({"success", "dense"})
    shared = Replayer(env_args, TASK, signals, fidelity=False)
    fresh: dict[float, tuple] = {}  # a Replayer that loaded only this model, and its signals
    for xml, leg in ((raw, 0.01), (moved, 0.012), (raw, 0.01)):
        ep = EpisodeInput(0, xml, states, actions)
        got = shared.replay(ep).signals
        if leg not in fresh:
            replayer = Replayer(env_args, TASK, signals, fidelity=False)
            fresh[leg] = (replayer, replayer.replay(ep).signals)
        replayer, want = fresh[leg]
        for key in signals:
            np.testing.assert_array_equal(got[key], want[key], err_msg=key)
        assert shared.env.sim.model.geom("bin2_leg1_visual").size[0] == pytest.approx(leg)
        for name in ("body_pos", "body_mass", "geom_size", "geom_friction"):
            assert np.array_equal(getattr(shared.env.sim.model, name), getattr(replayer.env.sim.model, name)), name


@pytest.fixture(scope="module")
def can_run(can_store, tmp_path_factory) -> Path:
    run_dir = tmp_path_factory.mktemp("can_run") / "run"
    _cli("train", str(can_store), "--out", str(run_dir), "--model", "dt", "--context", "3", "--steps", "5",
         "--batch-size", "8", "--device", "cpu", "--eval-episodes", "0", "--select", "top")
    return run_dir


def test_train_and_evaluate_can(can_run, can_store, tmp_path):
    info = json.loads((can_run / "run.json").read_text())
    assert info["env_args"]["env_name"] == "PickPlaceCan"
    assert info["data"]["obs_widths"]["object"] == 14 and info["data"]["state_dim"] == 23
    assert info["data"]["episodes"] == 2  # the top 50%
    doc = _cli("evaluate", str(can_run), "--episodes", "1", "--horizon", "12", "--seed", "5")
    assert doc["episodes"] == 1 and doc["rows"][0]["length"] == 12
    rollouts = Store.open(can_run / "rollouts")
    steps = rollouts.read_steps(TASK, ["state", "obs.object"])
    assert np.stack(steps["state"].to_numpy(zero_copy_only=False)).shape == (12, 71)
    # relabelling the recorded rollout gives the rewards evaluation computed online
    copy = tmp_path / "rollouts"
    shutil.copytree(can_run / "rollouts", copy)
    cols = [S.reward_column(name) for name in R.REWARDS] + [S.SUCCESS]
    online = Store.open(copy).read_steps(TASK, cols)
    manifest = json.loads((copy / "dtdata.json").read_text())
    manifest["tasks"][TASK]["rewards"] = {}
    (copy / "dtdata.json").write_text(json.dumps(manifest))
    _cli("relabel", str(copy))
    replayed = Store.open(copy).read_steps(TASK, cols)
    for col in cols:
        got, want = replayed[col].to_pylist(), online[col].to_pylist()
        # every recorded next state gives exactly the online value; the unstored final one is stepped again
        # from states[N-1] without the live solver warm start: ~1e-9 on Can
        assert got[:-1] == want[:-1], col
        assert got[-1] == pytest.approx(want[-1], abs=1e-8), col


def test_inspect_can_store_and_run(can_store, can_run, tmp_path):
    import rerun as rr

    eps = Store.open(can_store).episodes(TASK)
    rrd = tmp_path / "can.rrd"
    doc = _cli("inspect", str(can_store), "--save", str(rrd))
    assert doc["sink"] == "save" and rrd.is_file()
    assert sorted(doc["episodes"]) == sorted(eps["episode"].to_list())
    assert doc["steps"] == int(eps["length"].sum())
    entities = {c.entity_path for c in rr.dataframe.load_recording(str(rrd)).schema().component_columns()}
    for ep in eps["episode"]:
        assert f"/series/reward/semi_sparse/ep{ep}" in entities and f"/world/ep{ep}/object" in entities
    run_rrd = tmp_path / "run.rrd"
    doc = _cli("inspect", str(can_run), "--save", str(run_rrd))
    assert doc["kind"] == "run" and run_rrd.is_file()
