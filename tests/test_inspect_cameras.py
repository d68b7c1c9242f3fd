"""`dtdata inspect` on an image store: recorded camera frames read back from the .rrd against the file."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.io.store import Store
from dtdata.pipelines import inspect as I
from dtdata.viz import blueprint
from dtdata.viz import cameras as C
from dtdata.viz import episodes as V
from tests import image_store as IS

runner = CliRunner()
TASK = "lift"


@pytest.fixture(scope="module")
def image_file(generated, tmp_path_factory) -> Path:
    """The generated PH file (real states and rewards) with two synthetic 84×84 cameras."""
    return IS.add_cameras(generated["ph"], tmp_path_factory.mktemp("images") / "lift_ph_image.hdf5")


@pytest.fixture(scope="module")
def image_store(image_file, tmp_path_factory) -> Path:
    from dtdata.pipelines.convert import ConvertConfig, run

    out = tmp_path_factory.mktemp("image_store") / "store"
    run(ConvertConfig((image_file,), out))
    return out


@pytest.fixture(scope="module")
def saved(image_store, tmp_path_factory) -> tuple[I.InspectResult, Path]:
    out = tmp_path_factory.mktemp("image_rrd") / "images.rrd"
    return I.run(I.InspectConfig(image_store, save=out)), out


def _recording(rrd: Path):
    import rerun as rr

    return rr.dataframe.load_recording(str(rrd))


def _columns(rrd: Path) -> set[str]:
    schema = _recording(rrd).schema()
    return {f"{c.entity_path}:{c.component_name.rsplit('.', 1)[-1]}" for c in schema.component_columns()}


def _frame_entities(rrd: Path) -> set[str]:
    """Entities holding encoded frames."""
    return {c.split(":")[0] for c in _columns(rrd) if c.endswith(":Blob")}


def _decoded(rrd: Path, path: str) -> tuple[list[int], np.ndarray, list[bytes]]:
    """Steps, decoded frames [F, H, W, 3] and the blobs of one frame entity."""
    from PIL import Image

    table = _recording(rrd).view(index=V.TIMELINE, contents=path).select().read_all()
    blobs = [bytes(bytearray(row[0])) for row in table.column(f"{path}:Blob").to_pylist()]
    frames = np.stack([np.asarray(Image.open(io.BytesIO(b)).convert("RGB")) for b in blobs])
    return table.column(V.TIMELINE).to_pylist(), frames, blobs


def _views(container) -> list:
    """Every view in a blueprint container tree."""
    out = []
    for item in container.contents:
        out += [item] if hasattr(item, "class_identifier") else _views(item)
    return out


def test_one_entity_and_one_view_per_camera(saved, image_store):
    result, rrd = saved
    eps = Store.open(image_store).episodes(TASK)["episode"].to_list()
    assert result.cameras == list(IS.CAMERAS) and len(eps) == 4
    assert _frame_entities(rrd) == {f"/obs/{cam}/ep{e}" for cam in IS.CAMERAS for e in eps}
    assert result.camera_frames == 2 * result.steps
    views = V.load_views(Store.open(image_store), TASK, Store.open(image_store).episodes(TASK).to_dicts(),
                         color_by=None)
    layout = blueprint.build(views, V.signals_of(views), cameras=result.cameras)
    spatial2d = [(v.origin, v.name) for v in _views(layout.root_container) if v.class_identifier == "2D"]
    assert spatial2d == [(f"/obs/{cam}", f"{cam} (recorded)") for cam in IS.CAMERAS]


def test_frames_are_the_recorded_ones_upright_on_the_reward_timeline(saved, image_store, image_file):
    _, rrd = saved
    rows = Store.open(image_store).episodes(TASK).sort("episode").to_dicts()
    for row in (rows[0], rows[-1]):
        ep, length = row["episode"], row["length"]
        rewards = _recording(rrd).view(index=V.TIMELINE, contents=f"/series/reward/recorded/ep{ep}").select()
        reward_steps = rewards.read_all().column(V.TIMELINE).to_pylist()
        for cam in IS.CAMERAS:
            steps, frames, _ = _decoded(rrd, f"/obs/{cam}/ep{ep}")
            want = IS.recorded_frames(image_file, row["demo"], cam)
            assert steps == reward_steps == list(range(length)) and len(frames) == len(want) == length
            diff = np.abs(frames.astype(np.int16) - want.astype(np.int16))
            assert diff.mean() < 2.0 and np.percentile(diff, 99) < 16  # JPEG at quality 90
            # each frame at its own step: the step-coded square changes by 37 grey levels a step
            shown = [IS.step_grey(f) for f in frames]
            np.testing.assert_allclose(shown, [IS.step_grey(f) for f in want], atol=6)
            # upright: the top half is the top colour, as recorded (row 0 is the top of the picture)
            half = frames.shape[1] // 2
            np.testing.assert_allclose(frames[:, half + 4:].reshape(-1, 3).mean(0), IS.BOTTOM[cam], atol=4)
            np.testing.assert_allclose(frames[:, :4].reshape(-1, 3).mean(0), IS.TOP[cam], atol=4)


def test_frames_are_encoded_and_small(saved):
    result, rrd = saved
    columns = _columns(rrd)
    path = "/obs/agentview/ep0"
    assert f"{path}:Blob" in columns and f"{path}:ImageBuffer" not in columns
    media = _recording(rrd).view(index=V.TIMELINE, contents=path).select_static().read_all()
    assert media.column(f"{path}:MediaType")[0].as_py() == ["image/jpeg"]
    _, _, blobs = _decoded(rrd, path)
    assert all(b[:3] == b"\xff\xd8\xff" for b in blobs)  # JPEG start-of-image
    raw = 84 * 84 * 3
    assert result.camera_bytes / result.camera_frames < raw / 8
    assert rrd.stat().st_size < result.camera_frames * raw / 5  # the whole file, signals and all


def test_tiles_carry_the_episode_colours_and_labels(saved, image_store):
    _, rrd = saved
    row = Store.open(image_store).episodes(TASK).sort("episode").row(1, named=True)
    label = f"/obs/agentview/ep{row['episode']}/label"
    static = _recording(rrd).view(index=V.TIMELINE, contents=label).select_static().read_all()
    assert static.column(f"{label}:Text")[0].as_py() == [f"ep{row['episode']} ph/{row['demo']}"]
    packed = static.column(f"{label}:Color")[0].as_py()[0]
    assert (packed >> 24 & 255, packed >> 16 & 255, packed >> 8 & 255) == V.SOURCE_COLORS["ph"]
    corners = {}
    for e in range(4):
        tile = _recording(rrd).view(index=V.TIMELINE, contents=f"/obs/agentview/ep{e}").select_static().read_all()
        corners[e] = tuple(tile.column(f"/obs/agentview/ep{e}:Translation3D")[0].as_py()[0])
    assert len(set(corners.values())) == 4  # side by side, not stacked


def test_batches_bound_what_is_read_at_once(image_store):
    assert list(C.batches([(0, 10), (1, 10), (2, 30), (3, 5)], step_bytes=100, budget=2000)) == [[0, 1], [2], [3]]
    store = Store.open(image_store)
    cams = C.recorded_cameras(store, TASK)
    lengths = [(int(r["episode"]), int(r["length"])) for r in store.episodes(TASK).sort("episode").to_dicts()]
    one_by_one = list(C.iter_frames(store, TASK, lengths, cams, budget=1))
    all_at_once = list(C.iter_frames(store, TASK, lengths[::-1], cams, budget=1 << 40))[::-1]
    assert [e for e, _, _ in one_by_one] == [e for e, _, _ in all_at_once] == [e for e, _ in lengths]
    for (_, s1, f1), (_, s2, f2) in zip(one_by_one, all_at_once, strict=True):
        np.testing.assert_array_equal(s1, s2)
        for cam in IS.CAMERAS:
            np.testing.assert_array_equal(f1[cam], f2[cam])


def test_cameras_option_chooses(image_store, tmp_path):
    out = tmp_path / "one.rrd"
    res = runner.invoke(app, ["inspect", str(image_store), "--episode", "2", "--cameras", "agentview",
                              "--save", str(out)])
    assert res.exit_code == 0, res.output
    assert "recorded frames of agentview (" in res.stdout
    assert _frame_entities(out) == {"/obs/agentview/ep2"}
    res = I.run(I.InspectConfig(image_store, episodes=(2,), cameras=I.parse_cameras("none"), save=tmp_path / "n.rrd"))
    assert res.cameras == [] and res.camera_frames == 0 and not _frame_entities(tmp_path / "n.rrd")
    assert I.parse_cameras("agentview_image, robot0_eye_in_hand") == ("agentview_image", "robot0_eye_in_hand")
    res = I.run(I.InspectConfig(image_store, episodes=(2,), cameras=("agentview_image",), save=tmp_path / "k.rrd"))
    assert res.cameras == ["agentview"]


@pytest.mark.parametrize("args, code, message", [
    (["--cameras", "frontview"], 1,
     "lift: --cameras: has no recorded camera 'frontview' (recorded: agentview, robot0_eye_in_hand)"),
    (["--jpeg-quality", "0"], 2, "error: --jpeg-quality must be an integer in [1, 100], got 0"),
])
def test_bad_camera_options(image_store, tmp_path, monkeypatch, args, code, message):
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["inspect", str(image_store), *args, "--save", "x.rrd"])
    assert res.exit_code == code and res.stderr.startswith("error: ") and message in res.stderr
    assert not list(tmp_path.iterdir())


def test_low_dim_store_has_no_recorded_cameras(generated_store, tmp_path):
    res = I.run(I.InspectConfig(generated_store, episodes=(0,), save=tmp_path / "low.rrd"))
    assert res.cameras == [] and res.camera_frames == 0
    assert not any(c.startswith(V.OBS) for c in _columns(tmp_path / "low.rrd"))
    with pytest.raises(Exception, match="has no recorded camera 'agentview' \\(recorded: none\\)"):
        I.run(I.InspectConfig(generated_store, episodes=(0,), cameras=("agentview",), save=tmp_path / "x.rrd"))
    assert not (tmp_path / "x.rrd").exists()


def test_frames_robomimic_writes_show_upright(generated, tmp_path):
    """robomimic's own image pipeline flips MuJoCo's bottom-up renders, so a frame shown as stored is upright."""
    pytest.importorskip("robomimic")
    from dtdata.pipelines.convert import ConvertConfig
    from dtdata.pipelines.convert import run as convert

    h5, raw = IS.robomimic_image_file(generated["ph"], tmp_path / "lift_ph_image.hdf5")
    convert(ConvertConfig((h5,), tmp_path / "store"))
    I.run(I.InspectConfig(tmp_path / "store", save=tmp_path / "rm.rrd"))
    for cam in IS.CAMERAS:
        stored = IS.recorded_frames(h5, "demo_0", cam)
        np.testing.assert_array_equal(stored, raw[cam][:, ::-1])  # robosuite 1.5 "opengl" rows, flipped once
        _, shown, _ = _decoded(tmp_path / "rm.rrd", f"/obs/{cam}/ep0")
        assert np.abs(shown.astype(np.int16) - stored).mean() < 3
    # agentview upright: the robot and the dark back wall above, the bright table below
    _, shown, _ = _decoded(tmp_path / "rm.rrd", "/obs/agentview/ep0")
    assert shown[:, :20].mean() + 60 < shown[:, -20:].mean()
