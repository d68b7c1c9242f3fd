"""`dtdata export --format lerobot`: LeRobot v3.0's layout, read back with pyarrow alone and compared with the store.

(LeRobot's own loader needs numpy>=2: `make check-lerobot` runs it in a venv of its own.)
"""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
from PIL import Image
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.io import lerobot as lr
from dtdata.io.store import Store, column_to_numpy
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
KEYS = tuple(OBS_WIDTHS)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    """ph: ids 0-1 (4 steps), mh: 2-4 (6 steps), mg: 5-6 (8 steps); relabelled, with quality columns."""
    path = make_store(tmp_path_factory.mktemp("lerobot-store"), {"ph": [4, 4], "mh": [6, 6, 6], "mg": [8, 8]})
    add_rewards(path, {0: 1.0, 1: [1.0, 2.0, 3.0, 4.0], 3: 2.0, 5: 0.1}, {0: 2, 2: 6, 3: 3})
    quality(QualityConfig(path))
    return path


@pytest.fixture(scope="module")
def image_store(tmp_path_factory):
    """Two 32x32 cameras (heavy columns: they live in the frames part), three episodes."""
    tmp = tmp_path_factory.mktemp("lerobot-images")
    src = make_file(tmp / "plain.hdf5", 3, lengths=[4, 5, 3])
    path = convert(ConvertConfig((add_cameras(src, tmp / "lift_ph.hdf5", size=32),), tmp / "store")).store
    add_rewards(path, {}, {0: 3})
    return path


@pytest.fixture(scope="module")
def exported(store, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot-out") / "ds"
    export(ExportConfig(store, out=out, format="lerobot", reward="semi-sparse", fps=10, task_text="lift the cube"))
    return out


def _data(root: Path):
    return pq.ParquetDataset(sorted(str(p) for p in (root / "data").glob("chunk-*/file-*.parquet"))).read()


def _rows(arr) -> np.ndarray:
    return np.asarray(arr.to_pylist())


def test_layout_info_tasks_and_episodes(exported, store):
    files = sorted(str(p.relative_to(exported)) for p in exported.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet"]
    info = json.loads((exported / lr.INFO_PATH).read_text())
    assert info["codebase_version"] == "v3.0" and info["fps"] == 10 and info["robot_type"] == "Panda"
    assert (info["total_episodes"], info["total_frames"], info["total_tasks"]) == (7, 42, 1)
    assert info["data_path"] == "data/chunk-{chunk_index:03d}/file-{file_index:03d}.parquet"
    assert info["video_path"] is None and info["splits"] == {"train": "0:7"}
    feats = info["features"]
    assert not [k for k in feats if "/" in k]
    assert feats["observation.state"]["shape"] == [sum(OBS_WIDTHS.values())]
    assert feats["observation.state"]["names"][:2] == ["object_0", "object_1"]
    assert feats["observation.environment_state"]["shape"] == [32] and feats["action"]["shape"] == [7]
    assert {k: feats[k]["dtype"] for k in ("next.reward", "next.done", "next.success", "index")} == \
        {"next.reward": "float32", "next.done": "bool", "next.success": "bool", "index": "int64"}
    schema = pq.read_schema(exported / "data/chunk-000/file-000.parquet")
    assert schema.names == list(feats)
    hf = json.loads(schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["action"] == {"feature": {"dtype": "float32", "_type": "Value"}, "length": 7, "_type": "List"}
    assert hf["index"] == {"dtype": "int64", "_type": "Value"} and list(hf) == list(feats)
    tasks = pq.read_table(exported / lr.TASKS_PATH)
    assert tasks.to_pydict() == {"task_index": [0], "task": ["lift the cube"]}
    assert json.loads(tasks.schema.metadata[b"pandas"])["index_columns"] == ["task"]
    eps = pq.read_table(exported / lr.EPISODES_PATH).to_pydict()
    assert eps["episode_index"] == list(range(7)) and eps["tasks"] == [["lift the cube"]] * 7
    assert eps["length"] == [4, 4, 6, 6, 6, 8, 8]
    assert eps["dataset_from_index"] == [0, 4, 8, 14, 20, 26, 34]
    assert eps["dataset_to_index"] == [4, 8, 14, 20, 26, 34, 42]
    assert eps["data/chunk_index"] == [0] * 7 and eps["data/file_index"] == [0] * 7
    want = Store.open(store).episodes("lift").sort("episode")
    assert eps["dtdata_episode"] == want["episode"].to_list()
    for col in ("source", "demo", "success", "return.semi_sparse", "percentile.semi_sparse", "percentile.dense"):
        assert eps[col] == want[col].to_list(), col


def test_frames_match_the_store(exported, store):
    data = _data(exported)
    assert data.num_rows == 42
    steps = Store.open(store).read_steps("lift", [*(f"obs.{k}" for k in KEYS), "action", "state",
                                                  "reward.semi_sparse", "success"])
    steps = steps.sort_by([("episode", "ascending"), ("step", "ascending")])
    state = np.concatenate([column_to_numpy(steps[f"obs.{k}"]).reshape(42, -1) for k in KEYS], axis=1)
    np.testing.assert_array_equal(_rows(data["observation.state"]), state.astype(np.float32))
    np.testing.assert_array_equal(_rows(data["observation.environment_state"]),
                                  column_to_numpy(steps["state"]).astype(np.float32))
    np.testing.assert_array_equal(_rows(data["action"]), column_to_numpy(steps["action"]).astype(np.float32))
    np.testing.assert_array_equal(_rows(data["next.reward"]),
                                  column_to_numpy(steps["reward.semi_sparse"]).astype(np.float32))
    assert data["next.success"].to_pylist() == steps["success"].to_pylist()
    assert data["index"].to_pylist() == list(range(42))
    ep_ids = steps["episode"].to_numpy()
    order = {e: i for i, e in enumerate(dict.fromkeys(ep_ids.tolist()))}
    assert data["episode_index"].to_pylist() == [order[e] for e in ep_ids]
    assert data["frame_index"].to_pylist() == steps["step"].to_pylist()
    np.testing.assert_allclose(_rows(data["timestamp"]), np.asarray(steps["step"]) / 10, rtol=1e-6)
    last = np.r_[ep_ids[1:] != ep_ids[:-1], True]
    assert data["next.done"].to_pylist() == last.tolist()
    assert set(data["task_index"].to_pylist()) == {0}


def test_stats_are_those_of_the_frames(exported):
    stats = json.loads((exported / lr.STATS_PATH).read_text())
    data = _data(exported)
    for name in ("observation.state", "action", "next.reward", "index"):
        rows = _rows(data[name]).reshape(42, -1).astype(np.float64)
        s = stats[name]
        assert s["count"] == [42]
        np.testing.assert_allclose(s["mean"], rows.mean(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_allclose(s["std"], rows.std(0), rtol=1e-9, atol=1e-12)
        np.testing.assert_array_equal(s["min"], rows.min(0))
        np.testing.assert_array_equal(s["max"], rows.max(0))
        for q in lr.QUANTILES:  # 42 frames: all in the reservoir, the quantiles exact
            np.testing.assert_allclose(s[lr.quantile_key(q)], np.quantile(rows, q, axis=0), rtol=1e-12)
    assert set(stats["next.reward"]) == {"min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99"}


def test_episodes_carry_their_own_stats_as_lerobot_writes_them(exported, image_store, tmp_path):
    """`stats/<feature>/<stat>` columns in meta/episodes (LeRobot's `save_episode`), per episode equal to numpy's
    over its frames; LeRobot's `delete_episodes` rebuilds stats.json from them (`make check-lerobot`)."""
    eps = pq.read_table(exported / lr.EPISODES_PATH).to_pydict()
    data = _data(exported)
    feats = json.loads((exported / lr.INFO_PATH).read_text())["features"]
    stat_names = ("min", "max", "mean", "std", "count", "q01", "q10", "q50", "q90", "q99")
    assert {k for k in eps if k.startswith("stats/")} == {f"stats/{f}/{s}" for f in feats for s in stat_names}
    ep_index = np.asarray(data["episode_index"].to_pylist())
    for name in ("observation.state", "action", "next.reward", "next.done", "frame_index"):
        rows = _rows(data[name]).reshape(42, -1).astype(np.float64)
        for i, n in enumerate(eps["length"]):
            mine = rows[ep_index == i]
            assert eps[f"stats/{name}/count"][i] == [n]
            np.testing.assert_allclose(eps[f"stats/{name}/mean"][i], mine.mean(0), rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(eps[f"stats/{name}/std"][i], mine.std(0), rtol=1e-9, atol=1e-12)
            np.testing.assert_array_equal(eps[f"stats/{name}/min"][i], mine.min(0))
            np.testing.assert_array_equal(eps[f"stats/{name}/max"][i], mine.max(0))
            np.testing.assert_allclose(eps[f"stats/{name}/q90"][i], np.quantile(mine, 0.9, axis=0), rtol=1e-12)
    assert eps["stats/frame_index/max"] == [[n - 1] for n in eps["length"]]
    out = tmp_path / "img"
    export(ExportConfig(image_store, out=out, format="lerobot"))
    img_eps = pq.read_table(out / lr.EPISODES_PATH)
    frames = column_to_numpy(Store.open(image_store).read_steps("lift", ["obs.agentview_image"], episodes=[1])
                             .sort_by("step")["obs.agentview_image"], (32, 32, 3))
    mean = np.asarray(img_eps["stats/observation.images.agentview/mean"][1].as_py())
    assert mean.shape == (3, 1, 1)  # LeRobot's per-channel shape, over [0, 1]
    np.testing.assert_allclose(mean.ravel(), (frames / 255).mean((0, 1, 2)), rtol=1e-12)
    assert img_eps["stats/observation.images.agentview/count"][1].as_py() == [5]


def test_reservoir_quantiles_stay_close_beyond_its_size():
    rng = np.random.default_rng(3)
    rows = rng.normal(size=(4 * lr.RESERVOIR_ROWS, 2)) * [1.0, 10.0]
    stats = lr.LowDimStats(2)
    for chunk in np.array_split(rows, 37):
        stats.update(chunk)
    out = stats.result()
    assert out["count"] == [len(rows)] and len(stats.reservoir) == lr.RESERVOIR_ROWS
    np.testing.assert_allclose(out["mean"], rows.mean(0), atol=1e-12)
    np.testing.assert_allclose(out["std"], rows.std(0), rtol=1e-9)
    for q in lr.QUANTILES:
        exact = np.quantile(rows, q, axis=0)
        assert np.all(np.abs(np.array(out[lr.quantile_key(q)]) - exact) < [0.03, 0.3]), q
    late = lr.LowDimStats(1)  # a reservoir that kept only the first rows would miss the late ones
    late.update(np.zeros((lr.RESERVOIR_ROWS, 1)))
    late.update(np.ones((3 * lr.RESERVOIR_ROWS, 1)))
    assert late.result()["q50"] == [1.0]


def test_where_and_select_choose_episodes(store, tmp_path):
    out = tmp_path / "ph"
    export(ExportConfig(store, out=out, format="lerobot", where="source == 'mh' and percentile.dense >= 50"))
    eps = pq.read_table(out / lr.EPISODES_PATH).to_pydict()
    want = Store.open(store).episodes("lift")
    want = want.filter((want["source"] == "mh") & (want["percentile.dense"] >= 50)).sort("episode")
    assert 0 < len(eps["episode_index"]) < 3 and eps["dtdata_episode"] == want["episode"].to_list()
    assert _data(out).num_rows == sum(eps["length"])
    assert json.loads((out / lr.INFO_PATH).read_text())["features"]["next.reward"]["dtype"] == "float32"
    out2 = tmp_path / "train"
    export(ExportConfig(store, out=out2, format="lerobot", select="valid", state_keys=("robot0_eef_pos",)))
    eps2 = pq.read_table(out2 / lr.EPISODES_PATH).to_pydict()
    assert eps2["demo"] == ["demo_1", "demo_2", "demo_1"]  # the last demo of each file is in "valid"
    info = json.loads((out2 / lr.INFO_PATH).read_text())
    assert info["features"]["observation.state"]["names"] == ["robot0_eef_pos_0", "robot0_eef_pos_1", "robot0_eef_pos_2"]
    recorded = Store.open(store).read_steps("lift", ["reward"], episodes=eps2["dtdata_episode"])
    recorded = recorded.sort_by([("episode", "ascending"), ("step", "ascending")])
    np.testing.assert_array_equal(_rows(_data(out2)["next.reward"]), column_to_numpy(recorded["reward"]))


def test_images_are_the_stored_frames_upright(image_store, tmp_path):
    out = tmp_path / "img"
    export(ExportConfig(image_store, out=out, format="lerobot"))
    info = json.loads((out / lr.INFO_PATH).read_text())
    cams = ["observation.images.agentview", "observation.images.robot0_eye_in_hand"]
    hf = json.loads(pq.read_schema(out / "data/chunk-000/file-000.parquet").metadata[b"huggingface"])
    for cam in cams:
        assert hf["info"]["features"][cam] == {"_type": "Image"}
        assert info["features"][cam] == {"dtype": "image", "shape": [32, 32, 3], "names": ["height", "width", "channels"]}
    data = _data(out)
    steps = Store.open(image_store).read_steps("lift", ["obs.agentview_image", "obs.robot0_eye_in_hand_image"])
    steps = steps.sort_by([("episode", "ascending"), ("step", "ascending")])
    stats = json.loads((out / lr.STATS_PATH).read_text())
    for cam, col in zip(cams, ["obs.agentview_image", "obs.robot0_eye_in_hand_image"], strict=True):
        want = column_to_numpy(steps[col], (32, 32, 3))
        got = np.stack([np.asarray(Image.open(io.BytesIO(v["bytes"]))) for v in data[cam].to_pylist()])
        np.testing.assert_array_equal(got, want)  # row 0 the top row, as stored: upright
        s = stats[cam]
        assert np.asarray(s["mean"]).shape == (3, 1, 1) and s["count"] == [12]
        scaled = want.astype(np.float64) / 255
        np.testing.assert_allclose(np.asarray(s["mean"]).ravel(), scaled.mean((0, 1, 2)), rtol=1e-12)
        np.testing.assert_allclose(np.asarray(s["std"]).ravel(), scaled.std((0, 1, 2)), rtol=1e-9)
        np.testing.assert_allclose(np.asarray(s["q50"]).ravel(),
                                   np.quantile(want, 0.5, axis=(0, 1, 2), method="inverted_cdf") / 255)
        np.testing.assert_array_equal(np.asarray(s["max"]).ravel(), want.max((0, 1, 2)) / 255)


def test_data_files_roll_over_and_episodes_point_at_theirs(tmp_path):
    feats = {"action": lr.Feature("float32", (2,))}
    writer = lr.LeRobotWriter(tmp_path, feats, fps=20, robot_type=None, tasks=["t"], data_file_size_in_mb=0)
    for n in (3, 2, 4):
        writer.add_episode({"action": np.full((n, 2), n, np.float32)}, 0, {})
    writer.close()
    eps = pq.read_table(tmp_path / lr.EPISODES_PATH).to_pydict()
    assert eps["data/file_index"] == [0, 1, 2]
    for i, n in enumerate(eps["length"]):
        t = pq.read_table(tmp_path / lr.DATA_PATH.format(chunk_index=0, file_index=eps["data/file_index"][i]))
        assert t["episode_index"].to_pylist() == [i] * n and t["index"].to_pylist() == \
            list(range(eps["dataset_from_index"][i], eps["dataset_to_index"][i]))


def test_force_replaces_a_previous_export(store, tmp_path):
    out = tmp_path / "ds"
    export(ExportConfig(store, out=out, format="lerobot", where="source == 'ph'"))
    result = runner.invoke(app, ["export", str(store), "--format", "lerobot", "--out", str(out)])
    assert result.exit_code == 2 and "--force" in result.stderr
    assert json.loads((out / lr.INFO_PATH).read_text())["total_episodes"] == 2
    result = runner.invoke(app, ["export", str(store), "--format", "lerobot", "--out", str(out), "--force", "--json"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.stdout)["episodes"] == 7
    assert json.loads((out / lr.INFO_PATH).read_text())["total_episodes"] == 7
    assert [p.name for p in tmp_path.iterdir()] == ["ds"]


@pytest.mark.parametrize(("args", "code", "words"), [
    (["--reward", "nope"], 2, "no relabelled reward 'nope'"),
    (["--state-keys", "object,zzz"], 2, "obs key 'zzz'"),
    (["--state-keys", ","], 2, "--state-keys"),
    (["--where", "percentile.dense >"], 2, "--where"),
    (["--where", "source == 'xx'"], 2, "no episode"),
    (["--select", "nope"], 2, "no selection or filter key 'nope'"),
    (["--fps", "0"], 2, "--fps"),
    (["--task", "can"], 1, "no task 'can'"),
    (["--video"], 2, "--video: task 'lift' has no camera observations to encode"),
])
def test_bad_options_fail_cleanly(store, tmp_path, args, code, words):
    before = snapshot(store)
    out = tmp_path / "out" / "ds"
    result = runner.invoke(app, ["export", str(store), "--format", "lerobot", "--out", str(out), *args])
    assert result.exit_code == code, result.output
    lines = result.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error:") and words in lines[0], lines
    assert not out.parent.exists() or not any(out.parent.iterdir())  # no output, no staging folder
    assert snapshot(store) == before


def test_lerobot_options_need_the_lerobot_format(store, tmp_path):
    result = runner.invoke(app, ["export", str(store), "--reward", "dense", "--out", str(tmp_path / "x.hdf5")])
    assert result.exit_code == 2 and "--reward applies to --format lerobot only" in result.stderr
    for fmt in ("robomimic", "minari"):
        result = runner.invoke(app, ["export", str(store), "--format", fmt, "--video", "--out", str(tmp_path / "x")])
        assert result.exit_code == 2 and "--video applies to --format lerobot only" in result.stderr
    result = runner.invoke(app, ["export", str(store), "--format", "lerobot"])
    assert result.exit_code == 2 and "--out" in result.stderr
    assert not (tmp_path / "x.hdf5").exists()


def test_a_failure_while_writing_leaves_no_output_and_keeps_the_old_one(image_store, tmp_path):
    """A frames part that lost rows is found only while the episodes are written: one error line, exit 1, the
    staging folder gone, and a previous export in place as it was."""
    import shutil

    broken = tmp_path / "store"
    shutil.copytree(image_store, broken, symlinks=True)
    entry = Store.open(broken).files("lift")[0]
    frames = Store.open(broken).resolve(entry.frames_part)
    table = pq.read_table(frames)
    pq.write_table(table.slice(0, table.num_rows - 3), frames)
    out = tmp_path / "out" / "ds"
    result = runner.invoke(app, ["export", str(broken), "--format", "lerobot", "--out", str(out)])
    assert result.exit_code == 1 and result.stderr.startswith("error:") and len(result.stderr.splitlines()) == 1
    assert "frames part" in result.stderr
    assert not out.exists() and not any(out.parent.iterdir())
    export(ExportConfig(image_store, out=out, format="lerobot"))
    before = snapshot(out)
    result = runner.invoke(app, ["export", str(broken), "--format", "lerobot", "--out", str(out), "--force"])
    assert result.exit_code == 1
    assert snapshot(out) == before and [p.name for p in out.parent.iterdir()] == ["ds"]


# --- --video: cameras as LeRobot video features ---------------------------------------------------------------

#: the largest mean absolute error, in uint8 levels, of an episode's decoded frames against the stored ones
#: (AV1 at crf 30, yuv420p, 84x84). Measured on the fixture's frames (tests/image_store.py's flat colours and a
#: step-coded square): per episode 2.1 to 3.3 (agentview 3.00 over all frames, eye-in-hand 2.31), the largest
#: single pixel off by 107, at the edges between saturated colours that 4:2:0 chroma subsampling blurs; on
#: rendered Lift frames (`make check-lerobot`) 1.6 to 2.1. The bound leaves margin for another SVT-AV1 build.
VIDEO_MAE_BOUND = 5.0
VIDEO_CAMS = ("observation.images.agentview", "observation.images.robot0_eye_in_hand")


@pytest.fixture(scope="module")
def video_store(tmp_path_factory):
    """Four episodes (7, 12, 5 and 30 steps) with two 84x84 cameras of tests/image_store.py's step-coded frames."""
    from tests.image_store import add_cameras as add_coded_cameras

    tmp = tmp_path_factory.mktemp("lerobot-video")
    src = make_file(tmp / "plain.hdf5", 4, lengths=[7, 12, 5, 30])
    return convert(ConvertConfig((add_coded_cameras(src, tmp / "lift_ph.hdf5"),), tmp / "store")).store


@pytest.fixture(scope="module")
def video_export(video_store, tmp_path_factory):
    out = tmp_path_factory.mktemp("lerobot-video-out") / "ds"
    export(ExportConfig(video_store, out=out, format="lerobot", fps=10, video=True))
    return out


def _decode(path: Path) -> tuple[np.ndarray, np.ndarray, list[bool]]:
    """Every frame of an mp4 with PyAV: (seconds [F], rgb uint8 [F, H, W, 3], key frame or not [F])."""
    import av

    with av.open(str(path)) as container:
        frames = list(container.decode(container.streams.video[0]))
    return (np.array([float(f.pts * f.time_base) for f in frames]),
            np.stack([f.to_ndarray(format="rgb24") for f in frames]), [f.key_frame for f in frames])


def _stored_frames(store: Path, column: str, episode: int) -> np.ndarray:
    steps = Store.open(store).read_steps("lift", [column], episodes=[episode]).sort_by("step")
    return column_to_numpy(steps[column], (84, 84, 3))


def test_video_layout_info_and_episode_columns(video_export, video_store):
    files = sorted(str(p.relative_to(video_export)) for p in video_export.rglob("*") if p.is_file())
    assert files == ["data/chunk-000/file-000.parquet", "meta/episodes/chunk-000/file-000.parquet",
                     "meta/info.json", "meta/stats.json", "meta/tasks.parquet",
                     *(f"videos/{c}/chunk-000/file-000.mp4" for c in VIDEO_CAMS)]
    info = json.loads((video_export / lr.INFO_PATH).read_text())
    assert info["video_path"] == "videos/{video_key}/chunk-{chunk_index:03d}/file-{file_index:03d}.mp4"
    assert info["video_files_size_in_mb"] == 200 and (info["total_episodes"], info["total_frames"]) == (4, 54)
    for cam in VIDEO_CAMS:
        assert info["features"][cam] == {
            "dtype": "video", "shape": [84, 84, 3], "names": ["height", "width", "channels"],
            "info": {"video.height": 84, "video.width": 84, "video.codec": "av1", "video.pix_fmt": "yuv420p",
                     "video.is_depth_map": False, "video.fps": 10, "video.channels": 3, "has_audio": False}}
    schema = pq.read_schema(video_export / "data/chunk-000/file-000.parquet")
    assert schema.names == [k for k, f in info["features"].items() if f["dtype"] != "video"]
    assert not set(VIDEO_CAMS) & set(json.loads(schema.metadata[b"huggingface"])["info"]["features"])
    eps = pq.read_table(video_export / lr.EPISODES_PATH).to_pydict()
    ends = np.cumsum(eps["length"]) / 10
    for cam in VIDEO_CAMS:
        assert eps[f"videos/{cam}/chunk_index"] == [0] * 4 and eps[f"videos/{cam}/file_index"] == [0] * 4
        np.testing.assert_allclose(eps[f"videos/{cam}/from_timestamp"], np.r_[0, ends[:-1]], atol=1e-12)
        np.testing.assert_allclose(eps[f"videos/{cam}/to_timestamp"], ends, atol=1e-12)
    # statistics of the frames as stored (before encoding), as for image features
    stats = json.loads((video_export / lr.STATS_PATH).read_text())
    frames = [_stored_frames(video_store, "obs.agentview_image", e) for e in eps["dtdata_episode"]]
    assert stats[VIDEO_CAMS[0]]["count"] == [54]
    np.testing.assert_allclose(np.asarray(stats[VIDEO_CAMS[0]]["mean"]).ravel(),
                               (np.concatenate(frames) / 255).mean((0, 1, 2)), rtol=1e-9)
    mean = np.asarray(eps[f"stats/{VIDEO_CAMS[0]}/mean"][1])
    assert mean.shape == (3, 1, 1) and eps[f"stats/{VIDEO_CAMS[0]}/count"][1] == [12]
    np.testing.assert_allclose(mean.ravel(), (frames[1] / 255).mean((0, 1, 2)), rtol=1e-12)


def test_video_frames_decode_back_close_to_the_store(video_export, video_store):
    """Each episode's frames, decoded with PyAV between its from/to timestamps: as many as the store holds, in
    order (each frame's step-coded grey square reads its own step), each episode starting on a key frame, and
    within VIDEO_MAE_BOUND of the stored frames on average."""
    from tests.image_store import step_grey, synthetic_frames

    eps = pq.read_table(video_export / lr.EPISODES_PATH).to_pydict()
    for cam, col in zip(VIDEO_CAMS, ("obs.agentview_image", "obs.robot0_eye_in_hand_image"), strict=True):
        seconds, decoded, key = _decode(video_export / f"videos/{cam}/chunk-000/file-000.mp4")
        assert len(seconds) == sum(eps["length"])
        errors = []
        for i, n in enumerate(eps["length"]):
            lo, hi = eps[f"videos/{cam}/from_timestamp"][i], eps[f"videos/{cam}/to_timestamp"][i]
            mine = np.flatnonzero((seconds >= lo - 1e-4) & (seconds < hi - 1e-4))
            assert len(mine) == n and key[mine[0]], (cam, i)
            np.testing.assert_allclose(seconds[mine] - lo, np.arange(n) / 10, atol=1e-4)
            want = _stored_frames(video_store, col, eps["dtdata_episode"][i])
            np.testing.assert_array_equal(want, synthetic_frames(n, col.removeprefix("obs.").removesuffix("_image"), i))
            got = decoded[mine]
            assert all(abs(step_grey(g) - step_grey(w)) < 8 for g, w in zip(got, want, strict=True)), (cam, i)
            errors.append(np.abs(got.astype(int) - want).mean())
        assert max(errors) < VIDEO_MAE_BOUND, (cam, errors)


def test_video_files_roll_over_and_episodes_point_at_theirs(tmp_path):
    """A new file once the current one would reach video_files_size_in_mb (0 here: one episode per file), each
    episode then starting at 0 s in its own file; the data files are not split by it."""
    from tests.image_store import synthetic_frames

    feats = {"action": lr.Feature("float32", (2,)), "cam": lr.Feature("video", (84, 84, 3))}
    writer = lr.LeRobotWriter(tmp_path, feats, fps=20, robot_type=None, tasks=["t"], video_file_size_in_mb=0)
    for i, n in enumerate((3, 2, 4)):
        writer.add_episode({"action": np.zeros((n, 2), np.float32), "cam": synthetic_frames(n, "agentview", i)}, 0, {})
    info = writer.close()
    eps = pq.read_table(tmp_path / lr.EPISODES_PATH).to_pydict()
    assert eps["videos/cam/file_index"] == [0, 1, 2] and eps["data/file_index"] == [0, 0, 0]
    assert eps["videos/cam/from_timestamp"] == [0.0] * 3 and eps["videos/cam/to_timestamp"] == [0.15, 0.1, 0.2]
    assert info["video_files_size_in_mb"] == 0 and info["features"]["cam"]["info"]["video.fps"] == 20
    for i, n in enumerate((3, 2, 4)):
        assert len(_decode(tmp_path / f"videos/cam/chunk-000/file-{i:03d}.mp4")[0]) == n


def test_video_without_pyav_names_the_extra(video_store, tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "av", None)  # `import av` now fails as if it were not installed
    out = tmp_path / "out" / "ds"
    result = runner.invoke(app, ["export", str(video_store), "--format", "lerobot", "--out", str(out), "--video"])
    assert result.exit_code == 2
    assert result.stderr == "error: --video needs the video extra (PyAV): pip install 'dtdata[video]'\n"
    assert not out.parent.exists()


@pytest.mark.parametrize("size", [33, 84])
def test_video_needs_rgb_cameras_of_even_size(tmp_path, size):
    """An odd-sized camera cannot be a yuv420p video; a single-channel one is not an RGB video: one error, nothing
    written (export them without --video, as images)."""
    from tests.image_store import add_cameras as add_coded_cameras

    src = add_coded_cameras(make_file(tmp_path / "plain.hdf5", 1, lengths=[3]), tmp_path / "lift_ph.hdf5", size=size,
                            cameras=("agentview",))
    if size == 84:  # a grey camera: keep one channel
        import h5py

        with h5py.File(src, "r+") as h5:
            frames = h5["data/demo_0/obs/agentview_image"][()]
            del h5["data/demo_0/obs/agentview_image"]
            h5["data/demo_0/obs/agentview_image"] = frames[..., :1]
    store = convert(ConvertConfig((src,), tmp_path / "store")).store
    out = tmp_path / "out" / "ds"
    result = runner.invoke(app, ["export", str(store), "--format", "lerobot", "--out", str(out), "--video"])
    assert result.exit_code == 2, result.output
    shape = f"{size}x{size}x3" if size == 33 else "84x84x1"
    assert result.stderr.startswith(f"error: --video: camera 'obs.agentview_image' is {shape};")
    assert len(result.stderr.splitlines()) == 1 and not out.parent.exists()


def test_a_failure_while_encoding_videos_leaves_no_output_and_keeps_the_old_one(tmp_path):
    """Two files, the second's frames part short of rows: the first file's episodes are encoded into open video
    files before the second's fails. One error line, exit 1, no DIR and no staging folder; with --force a
    previous export stays as it was."""
    import shutil

    from tests.image_store import add_cameras as add_coded_cameras

    files = [add_coded_cameras(make_file(tmp_path / f"plain_{s}.hdf5", 2, lengths=[6, 4]), tmp_path / f"lift_{s}.hdf5")
             for s in ("ph", "mh")]
    good = convert(ConvertConfig(tuple(files), tmp_path / "good")).store
    broken = tmp_path / "store"
    shutil.copytree(good, broken, symlinks=True)
    entries = Store.open(broken).files("lift")
    assert [e.name for e in entries] == ["lift_ph.hdf5", "lift_mh.hdf5"]  # exported in this order
    frames = Store.open(broken).resolve(entries[1].frames_part)
    table = pq.read_table(frames)
    pq.write_table(table.slice(0, table.num_rows - 2), frames)
    out = tmp_path / "out" / "ds"
    args = ["export", str(broken), "--format", "lerobot", "--video", "--out", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 1 and len(result.stderr.splitlines()) == 1 and "frames part" in result.stderr
    assert not out.exists() and not any(out.parent.iterdir())
    export(ExportConfig(good, out=out, format="lerobot", video=True))
    before = snapshot(out)
    result = runner.invoke(app, [*args, "--force"])
    assert result.exit_code == 1
    assert snapshot(out) == before and [p.name for p in out.parent.iterdir()] == ["ds"]
