"""Image-scale stores: camera frames in the frames part, several row groups, relabel leaves the frames alone."""

from __future__ import annotations

import hashlib
import json
import shutil

import h5py
import numpy as np
import polars as pl
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dtdata import schemas as S
from dtdata.io.store import Store
from dtdata.pipelines.convert import ConvertConfig
from dtdata.pipelines.convert import run as convert
from dtdata.pipelines.export import ExportConfig
from dtdata.pipelines.export import run as export
from tests.factories import CAMERAS, add_cameras
from tests.h5compare import differences

FRAMES = "lift/frames/source=ph/part-00000.parquet"
STEPS = "lift/steps/source=ph/part-00000.parquet"


@pytest.fixture(scope="module")
def image_file(generated, tmp_path_factory):
    """The generated PH file with two 84x84x3 cameras in obs and next_obs."""
    return add_cameras(generated["ph"], tmp_path_factory.mktemp("images") / "lift_ph.hdf5")


def _lengths(path) -> list[int]:
    with h5py.File(path, "r") as h5:
        return [h5["data"][d]["actions"].shape[0] for d in sorted(h5["data"], key=lambda n: int(n.split("_")[1]))]


@pytest.fixture(scope="module")
def image_store(image_file, tmp_path_factory):
    """Frames row groups of about two episodes each; light row groups of about three: the cuts differ."""
    lengths = _lengths(image_file)
    per_step = 2 * len(CAMERAS) * 84 * 84 * 3 + 4 + 8  # obs + next_obs frames, and the episode/step key
    out = tmp_path_factory.mktemp("image-store") / "store"
    convert(ConvertConfig((image_file,), out, row_group_bytes=int(2.5 * per_step * np.mean(lengths)),
                          batch_rows=int(2.5 * np.mean(lengths))))
    return out


def _stat(path):
    st = path.stat()
    return st.st_ino, st.st_mtime_ns, st.st_size, hashlib.sha256(path.read_bytes()).hexdigest()


def test_frames_live_apart_in_several_row_groups(image_store):
    steps, frames = pq.ParquetFile(image_store / STEPS), pq.ParquetFile(image_store / FRAMES)
    heavy = [f"{g}.{c}" for g in ("obs", "next_obs") for c in CAMERAS]
    assert sorted(frames.schema_arrow.names) == sorted(["episode", "step", *heavy])
    assert not set(heavy) & set(steps.schema_arrow.names)
    assert frames.num_row_groups >= 2 and steps.num_row_groups >= 2
    bounds = [[pf.metadata.row_group(i).num_rows for i in range(pf.num_row_groups)] for pf in (steps, frames)]
    assert bounds[0] != bounds[1]
    for pf in (steps, frames):  # whole episodes: every row group starts at step 0 of an episode
        for i in range(pf.num_row_groups):
            assert pf.read_row_group(i, columns=["step"])["step"][0].as_py() == 0
    manifest = json.loads((image_store / S.MANIFEST).read_text())
    assert manifest["format_version"] == S.FORMAT_VERSION
    assert manifest["tasks"]["lift"]["files"][0]["frames"] == {"part": FRAMES, "columns": sorted(heavy)}


def test_export_is_bit_exact(image_store, image_file, tmp_path):
    back = export(ExportConfig(image_store, out=tmp_path / "back.hdf5")).path
    assert differences(image_file, back) == []


def test_read_steps_reads_frames_where_they_live(image_store, image_file):
    store = Store.open(image_store)
    cols = ["obs.agentview_image", "action", "next_obs.robot0_eye_in_hand_image"]
    table = store.read_steps("lift", cols, episodes=[3, 1])
    assert table.column_names == ["episode", "step", *cols]
    with h5py.File(image_file, "r") as h5:
        for ep, demo in ((1, "demo_1"), (3, "demo_3")):
            rows = table.filter(pa.compute.equal(table["episode"], ep))
            got = rows["obs.agentview_image"].combine_chunks().flatten().to_numpy().reshape(-1, 84, 84, 3)
            np.testing.assert_array_equal(got, h5["data"][demo]["obs"]["agentview_image"][()])
            eye = rows["next_obs.robot0_eye_in_hand_image"].combine_chunks().flatten().to_numpy()
            np.testing.assert_array_equal(eye.reshape(-1, 84, 84, 3),
                                          h5["data"][demo]["next_obs"]["robot0_eye_in_hand_image"][()])
            np.testing.assert_array_equal(rows["step"].to_numpy(), np.arange(rows.num_rows))
    whole = store.read_steps("lift", ["obs.agentview_image"])
    assert whole.num_rows == sum(_lengths(image_file))


def test_polars_and_duckdb_join_the_parts(image_store):
    """Frames are one binary value per step (the recorded dtype's bytes, row-major), joined on episode and step."""
    import duckdb

    key = ["episode", "step"]
    joined = pl.scan_parquet(image_store / "lift/steps/**/*.parquet").select([*key, "action"]).join(
        pl.scan_parquet(image_store / "lift/frames/**/*.parquet").select([*key, "obs.agentview_image"]), on=key
    ).sort(key).collect()
    direct = Store.open(image_store).read_steps("lift", ["action", "obs.agentview_image"]).sort_by(
        [("episode", "ascending"), ("step", "ascending")])
    want = direct["obs.agentview_image"].combine_chunks().flatten().to_numpy().reshape(direct.num_rows, 84, 84, 3)
    assert joined.height == direct.num_rows
    got = np.stack([np.frombuffer(b, np.uint8).reshape(84, 84, 3) for b in joined["obs.agentview_image"]])
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(joined["action"].to_numpy(), np.stack(direct["action"].to_numpy(zero_copy_only=False)))
    rows = duckdb.sql(f"""SELECT s.episode, s.step, f."obs.agentview_image" AS frame
                          FROM '{image_store}/lift/steps/*/*.parquet' s
                          JOIN '{image_store}/lift/frames/*/*.parquet' f USING (episode, step)
                          ORDER BY s.episode, s.step""").fetchall()
    assert len(rows) == direct.num_rows
    assert [r[2] for r in rows] == [w.tobytes() for w in want]


def test_relabel_rewrites_only_the_steps_part(image_store, generated, tmp_path):
    from dtdata.pipelines.relabel import RelabelConfig
    from dtdata.pipelines.relabel import run as relabel

    store = tmp_path / "images"
    shutil.copytree(image_store, store, symlinks=True, copy_function=shutil.copy2)
    plain = convert(ConvertConfig((generated["ph"],), tmp_path / "plain")).store
    frames_before, steps_before = _stat(store / FRAMES), _stat(store / STEPS)
    for s in (store, plain):
        relabel(RelabelConfig(s, fidelity=False))
    assert _stat(store / FRAMES) == frames_before  # same inode, mtime, size and bytes
    assert _stat(store / STEPS)[0] != steps_before[0]
    cols = [S.reward_column(r) for r in ("dense", "sparse", "semi-sparse")] + [S.SUCCESS]
    got, want = (Store.open(s).read_steps("lift", cols).sort_by([("episode", "ascending"), ("step", "ascending")])
                 for s in (store, plain))
    assert got.num_rows == want.num_rows > 0
    for c in cols:
        np.testing.assert_array_equal(got[c].to_numpy(), want[c].to_numpy())
    from dtdata.pipelines.quality import QualityConfig
    from dtdata.pipelines.quality import run as quality
    from dtdata.pipelines.select import SelectConfig
    from dtdata.pipelines.select import run as select

    quality(QualityConfig(store))
    select(SelectConfig(store, top=0.5, name="top50"))
    assert _stat(store / FRAMES) == frames_before  # nor do quality and selections
    back = export(ExportConfig(store, out=tmp_path / "back.hdf5")).path  # frames still beside the new steps part
    with h5py.File(back, "r") as h5:
        assert h5["data/demo_0/obs/agentview_image"].shape[1:] == (84, 84, 3)


def _as_format_1(store) -> None:
    """Rewrite a store the way format 1 held it: frames inside the steps part (as lists), no frames parts."""
    manifest = json.loads((store / S.MANIFEST).read_text())
    for entry in manifest["tasks"]["lift"]["files"]:
        steps = pq.read_table(store / entry["part"])
        frames = Store.open(store).read_steps("lift", entry.pop("frames")["columns"])
        assert frames["episode"].equals(steps["episode"])
        for name in frames.column_names[2:]:
            steps = steps.append_column(frames.schema.field(name), frames[name])
        pq.write_table(steps, store / entry["part"])
    shutil.rmtree(store / "lift" / S.FRAMES_DIR)
    manifest["format_version"] = 1
    (store / S.MANIFEST).write_text(json.dumps(manifest))


def test_format_1_store_still_reads_and_takes_new_files(tmp_path):
    from tests.factories import make_file

    old = make_file(tmp_path / "lift_ph.hdf5", 3, image=True)
    new = make_file(tmp_path / "lift_mh.hdf5", 2, seed=1, image=True)
    convert(ConvertConfig((old,), tmp_path / "store"))
    _as_format_1(tmp_path / "store")
    store = Store.open(tmp_path / "store")
    assert store.read_steps("lift", ["obs.agentview_image"]).num_rows == sum(_lengths(old))
    assert differences(old, export(ExportConfig(tmp_path / "store", out=tmp_path / "old.hdf5")).path) == []
    convert(ConvertConfig((new,), tmp_path / "store"))  # the new file in format 2's layout beside the old one
    manifest = json.loads((tmp_path / "store" / S.MANIFEST).read_text())
    assert manifest["format_version"] == S.FORMAT_VERSION
    assert [bool(f.get("frames")) for f in manifest["tasks"]["lift"]["files"]] == [False, True]
    both = Store.open(tmp_path / "store").read_steps("lift", ["obs.agentview_image", "action"])
    assert both.num_rows == sum(_lengths(old)) + sum(_lengths(new))
    for src in (old, new):
        back = export(ExportConfig(tmp_path / "store", file=src.name, out=tmp_path / f"back-{src.name}")).path
        assert differences(src, back) == []


def test_validate_checks_the_frames_part(image_store, tmp_path):
    from dtdata.pipelines.validate import ValidateConfig
    from dtdata.pipelines.validate import run as validate

    store = tmp_path / "store"
    shutil.copytree(image_store, store)
    assert validate(ValidateConfig(store)).ok
    frames = pq.read_table(store / FRAMES)
    pq.write_table(frames.slice(0, frames.num_rows - 1), store / FRAMES)  # one step short
    problems = validate(ValidateConfig(store)).problems
    assert [(p.file, p.field) for p in problems] == [(str(store / FRAMES), "episode")]


def test_frames_are_stored_uncompressed_and_keys_zstd(image_store, image_file):
    """The frames part's codecs as the README gives them; the content hash, taken beside the conversion, is the
    file's."""
    meta = pq.ParquetFile(image_store / FRAMES).metadata
    for i in range(meta.num_row_groups):
        codecs = {meta.row_group(i).column(j).path_in_schema: meta.row_group(i).column(j).compression
                  for j in range(meta.num_columns)}
        assert codecs.pop("episode") == codecs.pop("step") == "ZSTD"
        assert set(codecs.values()) == {"UNCOMPRESSED"}
    entry = json.loads((image_store / S.MANIFEST).read_text())["tasks"]["lift"]["files"][0]
    assert entry["sha256"] == hashlib.sha256(image_file.read_bytes()).hexdigest()


def test_a_background_write_error_reaches_the_caller(tmp_path):
    from dtdata.io.layout import GroupWriter

    schema = pa.schema([("episode", pa.int64())])
    writer = GroupWriter(tmp_path / "part.parquet", schema, max_bytes=1, max_rows=1, background=True)
    writer.add(pa.table({"episode": pa.array([0], pa.int64())}))  # fills a row group: written in the thread
    with pytest.raises(ValueError, match="schema"):  # a table that does not match the schema fails in the thread
        writer.add(pa.table({"episode": pa.array(["x"])}))
        writer.close()
    writer.discard()
