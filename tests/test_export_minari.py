"""`dtdata export --format minari`: Minari 0.5's HDF5 layout, read back with h5py alone and compared with the store.

(Minari's own loader and d3rlpy run in a venv of their own: `make check-minari`.)
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.io.store import Store, column_to_numpy
from dtdata.pipelines import export_minari as mx
from dtdata.pipelines.convert import ConvertConfig
from dtdata.pipelines.convert import run as convert
from dtdata.pipelines.export import ExportConfig
from dtdata.pipelines.export import run as export
from dtdata.pipelines.quality import QualityConfig
from dtdata.pipelines.quality import run as quality
from tests.factories import OBS_WIDTHS, add_cameras, make_file
from tests.quality_helpers import add_rewards, make_store
from tests.test_bad_input import snapshot

runner = CliRunner()
KEYS = tuple(sorted(OBS_WIDTHS))
#: episode id -> 1-based first success step (see the store fixture); the others never succeed
SUCCESS_STEP = {0: 2, 2: 6, 3: 3}


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """ph: ids 0-1 (4 steps), mh: 2-4 (6 steps), mg: 5-6 (8 steps); relabelled, with quality columns. Episode 2
    first succeeds on its last step, 0 and 3 before it."""
    path = make_store(tmp_path_factory.mktemp("minari-store"), {"ph": [4, 4], "mh": [6, 6, 6], "mg": [8, 8]})
    add_rewards(path, {0: 1.0, 1: [1.0, 2.0, 3.0, 4.0], 3: 2.0, 5: 0.1}, SUCCESS_STEP)
    quality(QualityConfig(path))
    return path


@pytest.fixture(scope="module")
def exported(store, tmp_path_factory):
    root = tmp_path_factory.mktemp("minari-out")
    result = export(ExportConfig(store, out=root, format="minari", reward="semi-sparse"))
    return result


def _episodes(path: Path) -> dict[str, h5py.Group]:
    return h5py.File(path / mx.DATA_DIR / mx.DATA_FILE, "r")


def _metadata(path: Path) -> dict:
    return json.loads((path / mx.DATA_DIR / mx.METADATA_FILE).read_text())


def _store_episode(store: Path, episode: int, columns: list[str]) -> dict[str, np.ndarray]:
    steps = Store.open(store).read_steps("lift", columns, episodes=[episode]).sort_by("step")
    return {c: column_to_numpy(steps[c]) for c in columns}


def test_layout_and_metadata(exported, store):
    root = exported.path
    assert exported.dataset_id == "dtdata/lift/semi-sparse-v0" and root.parts[-3:] == ("dtdata", "lift", "semi-sparse-v0")
    files = sorted(str(p.relative_to(root)) for p in root.rglob("*") if p.is_file())
    assert files == ["data/main_data.hdf5", "data/metadata.json"]
    meta = _metadata(root)
    assert meta["dataset_id"] == exported.dataset_id and meta["minari_version"] == "0.5.4"
    assert (meta["total_episodes"], meta["total_steps"]) == (7, exported.steps)
    assert meta["data_format"] == "hdf5" and meta["jpeg_encoding"] is False and "env_spec" not in meta
    obs = json.loads(meta["observation_space"])
    assert obs["type"] == "Dict" and list(obs["subspaces"]) == list(KEYS)
    assert obs["subspaces"]["object"] == {"type": "Box", "dtype": "float64", "shape": [10],
                                          "low": [-np.inf] * 10, "high": [np.inf] * 10}
    assert json.loads(meta["action_space"]) == {"type": "Box", "dtype": "float64", "shape": [7],
                                                "low": [-1.0] * 7, "high": [1.0] * 7}
    assert meta["dtdata"]["env_args"]["env_name"] == "Lift" and meta["dtdata"]["reward"] == "semi-sparse"
    assert meta["dtdata"]["reward_parameters"] == {"horizon": 500, "base": "dense"}
    assert (meta["dtdata"]["terminated"], meta["dtdata"]["truncated"]) == (3, 4)
    assert exported.left_out == ("robot0_eef_quat_site",)  # the factory's files hold no next_obs of it
    with _episodes(root) as h5:
        assert list(h5) == [f"episode_{i}" for i in range(7)]


def test_every_episode_equals_the_store(exported, store):
    """Observations obs[0..L-1] + next_obs[L-1], actions, rewards, terminations/truncations and infos of each
    episode, L the steps up to and including the first success (all of them without one)."""
    want_eps = Store.open(store).episodes("lift").sort("episode")
    cols = [*(f"obs.{k}" for k in KEYS), *(f"next_obs.{k}" for k in KEYS), "action", "state", "success",
            "reward.semi_sparse"]
    total = 0
    with _episodes(exported.path) as h5:
        for i, row in enumerate(want_eps.iter_rows(named=True)):
            g = h5[f"episode_{i}"]
            want = _store_episode(store, row["episode"], cols)
            n = row["length"]
            hit = SUCCESS_STEP.get(row["episode"])
            steps = hit if hit is not None else n
            total += steps
            assert g.attrs["id"] == i and g.attrs["total_steps"] == steps and g.attrs["dtdata_episode"] == row["episode"]
            for k in KEYS:
                obs = g["observations"][k][()]
                assert obs.dtype == np.float64 and obs.shape == (steps + 1, OBS_WIDTHS[k])
                np.testing.assert_array_equal(obs[:-1], want[f"obs.{k}"][:steps])
                np.testing.assert_array_equal(obs[-1], want[f"next_obs.{k}"][steps - 1])
            np.testing.assert_array_equal(g["actions"][()], want["action"][:steps])
            np.testing.assert_array_equal(g["rewards"][()], want["reward.semi_sparse"][:steps])
            term, trunc = g["terminations"][()], g["truncations"][()]
            assert term.dtype == bool and trunc.dtype == bool
            assert term.tolist() == [False] * (steps - 1) + [hit is not None]
            assert trunc.tolist() == [False] * (steps - 1) + [hit is None]
            np.testing.assert_array_equal(g["infos/success"][()], np.r_[False, want["success"][:steps]])
            state = g["infos/state"][()]
            assert state.shape == (steps + 1, 32)
            np.testing.assert_array_equal(state[:steps], want["state"][:steps])
            if steps < n:  # ended at a success: the state after it is recorded
                np.testing.assert_array_equal(state[steps], want["state"][steps])
            else:
                assert np.isnan(state[steps]).all()
            r = want["reward.semi_sparse"][:steps]
            assert g.attrs["rewards_sum"] == pytest.approx(r.sum()) and g.attrs["rewards_max"] == r.max()
    assert total == exported.steps == _metadata(exported.path)["total_steps"]


def test_episode_metadata_is_the_episodes_table(exported, store):
    want = Store.open(store).episodes("lift").sort("episode")
    with _episodes(exported.path) as h5:
        got = [dict(h5[f"episode_{i}"].attrs) for i in range(7)]
    for col in ("source", "source_file", "demo", "success", "length", "return.semi_sparse", "return.dense",
                "percentile.semi_sparse", "percentile.dense"):
        assert [g[col] for g in got] == want[col].to_list(), col
    assert [g["success_step"] for g in got] == [s or mx.NEVER for s in want["success_step"].to_list()]
    assert [g["success_step"] for g in got] == [SUCCESS_STEP.get(e, 0) for e in range(7)]


def test_cameras_are_raw_frames_in_a_dict_space(tmp_path):
    tmp = tmp_path / "img"
    tmp.mkdir()
    src = make_file(tmp / "plain.hdf5", 3, lengths=[4, 5, 3])
    path = convert(ConvertConfig((add_cameras(src, tmp / "lift_ph.hdf5", size=32),), tmp / "store")).store
    add_rewards(path, {}, {0: 3})
    result = export(ExportConfig(path, out=tmp_path / "root", format="minari", reward="sparse", dataset_id="cams-v2"))
    assert result.path == tmp_path / "root" / "cams-v2"
    space = json.loads(_metadata(result.path)["observation_space"])["subspaces"]
    cam = space["agentview_image"]
    assert (cam["dtype"], cam["shape"], np.min(cam["low"]), np.max(cam["high"])) == ("uint8", [32, 32, 3], 0, 255)
    cols = ["obs.agentview_image", "next_obs.agentview_image", "obs.robot0_eye_in_hand_image"]
    with _episodes(result.path) as h5:
        for i, (ep, steps) in enumerate([(0, 3), (1, 5), (2, 3)]):
            want = _store_episode(path, ep, cols)
            frames = h5[f"episode_{i}/observations/agentview_image"][()]
            assert frames.dtype == np.uint8 and frames.shape == (steps + 1, 32, 32, 3)
            np.testing.assert_array_equal(frames[:-1], want["obs.agentview_image"].reshape(-1, 32, 32, 3)[:steps])
            np.testing.assert_array_equal(frames[-1], want["next_obs.agentview_image"].reshape(-1, 32, 32, 3)[steps - 1])
            np.testing.assert_array_equal(h5[f"episode_{i}/observations/robot0_eye_in_hand_image"][:-1],
                                          want["obs.robot0_eye_in_hand_image"].reshape(-1, 32, 32, 3)[:steps])
            np.testing.assert_array_equal(h5[f"episode_{i}/rewards"][()], [0, 0, 1.0][:steps] if i == 0 else
                                          np.zeros(steps))


def test_where_select_source_and_the_default_root(store, tmp_path, monkeypatch):
    monkeypatch.setenv("MINARI_DATASETS_PATH", str(tmp_path / "minari-root"))
    result = runner.invoke(app, ["export", str(store), "--format", "minari", "--reward", "dense", "--json",
                                 "--where", "source == 'mh' and percentile.dense >= 50"])
    assert result.exit_code == 0, result.output
    summary = json.loads(result.stdout)
    assert summary["path"] == str(tmp_path / "minari-root" / "dtdata" / "lift" / "dense-v0")
    want = Store.open(store).episodes("lift")
    want = want.filter((want["source"] == "mh") & (want["percentile.dense"] >= 50)).sort("episode")
    with _episodes(Path(summary["path"])) as h5:
        assert [h5[k].attrs["dtdata_episode"] for k in h5] == want["episode"].to_list()
        assert summary["episodes"] == len(h5) == want.height > 0
        ep = int(h5["episode_0"].attrs["dtdata_episode"])
        np.testing.assert_array_equal(h5["episode_0/rewards"][()],
                                      _store_episode(store, ep, ["reward.dense"])["reward.dense"][:len(h5["episode_0/rewards"])])
    result = runner.invoke(app, ["export", str(store), "--format", "minari", "--out", str(tmp_path / "r"),
                                 "--select", "valid", "--source", "mg", "--dataset-id", "ns/deep/valid-v1", "--json"])
    assert result.exit_code == 0, result.output
    with _episodes(tmp_path / "r" / "ns" / "deep" / "valid-v1") as h5:
        assert [h5[k].attrs["demo"] for k in h5] == ["demo_1"] and h5["episode_0"].attrs["source"] == "mg"


def test_force_replaces_a_previous_export(store, tmp_path):
    root = tmp_path / "root"
    export(ExportConfig(store, out=root, format="minari", where="source == 'ph'"))
    args = ["export", str(store), "--format", "minari", "--out", str(root)]
    result = runner.invoke(app, args)
    assert result.exit_code == 2 and "--force" in result.stderr
    target = root / "dtdata" / "lift" / "semi-sparse-v0"
    assert _metadata(target)["total_episodes"] == 2
    result = runner.invoke(app, [*args, "--force"])
    assert result.exit_code == 0, result.output
    assert _metadata(target)["total_episodes"] == 7 and [p.name for p in target.parent.iterdir()] == ["semi-sparse-v0"]


@pytest.mark.parametrize(("args", "code", "words"), [
    (["--reward", "nope"], 2, "no relabelled reward 'nope'"),
    (["--dataset-id", "no-version"], 2, "--dataset-id must be Minari's"),
    (["--dataset-id", "a//b-v0"], 2, "--dataset-id must be Minari's"),
    (["--where", " "], 2, "--where is empty"),
    (["--where", "source == 'xx'"], 2, "no episode"),
    (["--select", "nope"], 2, "no selection or filter key 'nope'"),
    (["--state-keys", "object"], 2, "--state-keys applies to --format lerobot only"),
    (["--task", "can"], 1, "no task 'can'"),
])
def test_bad_options_fail_cleanly(store, tmp_path, args, code, words):
    before = snapshot(store)
    root = tmp_path / "root"
    result = runner.invoke(app, ["export", str(store), "--format", "minari", "--out", str(root), *args])
    assert result.exit_code == code, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and words in lines[0], lines
    assert not root.exists()  # no dataset, no staging folder, no namespace folder
    assert snapshot(store) == before


def test_dataset_id_needs_the_minari_format(store, tmp_path):
    result = runner.invoke(app, ["export", str(store), "--format", "lerobot", "--out", str(tmp_path / "x"),
                                 "--dataset-id", "a-v0"])
    assert result.exit_code == 2 and "--dataset-id applies to --format minari only" in result.stderr
    assert not (tmp_path / "x").exists()


def test_a_store_without_what_minari_needs_fails_cleanly(tmp_path):
    plain = make_store(tmp_path / "a", {"ph": [4, 5]})
    root = tmp_path / "root"
    result = runner.invoke(app, ["export", str(plain), "--format", "minari", "--out", str(root)])
    assert result.exit_code == 2 and "no relabelled reward 'semi-sparse'" in result.stderr
    no_next = make_store(tmp_path / "b", {"ph": [4, 5]}, next_obs=False)
    add_rewards(no_next, {}, {})
    result = runner.invoke(app, ["export", str(no_next), "--format", "minari", "--out", str(root)])
    assert result.exit_code == 1 and len(result.stderr.splitlines()) == 1
    assert "lift: next_obs: has no observations with next_obs" in result.stderr and "--next-obs" in result.stderr
    assert not root.exists()


def test_a_failure_while_writing_leaves_no_output_and_keeps_the_old_one(store, tmp_path):
    """A steps part that lost an episode's rows is found only while writing: one error line, exit 1, nothing
    left behind, and a previous export in place as it was."""
    broken = tmp_path / "store"
    shutil.copytree(store, broken, symlinks=True)
    entry = Store.open(broken).files("lift")[-1]
    part = Store.open(broken).resolve(entry.part)
    table = pq.read_table(part)
    pq.write_table(table.filter(table["episode"].to_numpy() != 6), part)
    root = tmp_path / "root"
    args = ["export", str(broken), "--format", "minari", "--out", str(root)]
    result = runner.invoke(app, args)
    assert result.exit_code == 1 and result.stderr.startswith("error:") and len(result.stderr.splitlines()) == 1
    assert "6 of the 7 chosen episodes" in result.stderr
    assert not root.exists()
    target = export(ExportConfig(store, out=root, format="minari")).path
    before = snapshot(target)
    result = runner.invoke(app, [*args, "--force"])
    assert result.exit_code == 1
    assert snapshot(target) == before and [p.name for p in target.parent.iterdir()] == [target.name]
