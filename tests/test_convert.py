"""convert -> export round trips, merging and replacing files, multi-task stores (hand-built files)."""

from __future__ import annotations

import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from dtdata.io.store import Store
from dtdata.pipelines.convert import ConvertConfig, detect_source, run
from dtdata.pipelines.export import ExportConfig
from dtdata.pipelines.export import run as export
from tests.factories import LIFT_ENV_ARGS, make_file
from tests.h5compare import differences


@pytest.mark.parametrize(
    "kw",
    [
        {},
        {"next_obs": False},
        {"obs": False},
        {"image": True},
        {"extras": True},
        {"ep_meta": True},
    ],
    ids=["full", "no-next-obs", "states-only", "image", "extras", "ep-meta"],
)
def test_round_trip_is_bit_exact(tmp_path, kw):
    src = make_file(tmp_path / "lift_ph.hdf5", 5, **kw)
    run(ConvertConfig((src,), tmp_path / "store"))
    back = export(ExportConfig(tmp_path / "store", out=tmp_path / "back.hdf5")).path
    assert differences(src, back) == []


def test_store_layout_and_columns(tmp_path):
    src = make_file(tmp_path / "lift_mh.hdf5", 3, lengths=[5, 6, 7], image=True)
    store = Store.open(run(ConvertConfig((src,), tmp_path / "store")).store)
    part = tmp_path / "store" / "lift" / "steps" / "source=mh" / "part-00000.parquet"
    assert part.exists() and (tmp_path / "store" / "lift" / "episodes.parquet").exists()
    assert (tmp_path / "store" / "lift" / "models.parquet").exists()
    schema = pq.read_schema(part)
    assert schema.field("obs.object").type.list_size == 10
    assert str(schema.field("obs.robot0_eef_quat_site").type.value_type) == "float"
    assert str(schema.field("state").type.value_type) == "double"
    assert "obs.agentview_image" not in schema.names  # camera frames live in the frames part
    frames = pq.read_schema(tmp_path / "store" / "lift" / "frames" / "source=mh" / "part-00000.parquet")
    assert frames.names == ["episode", "step", "obs.agentview_image"]
    assert frames.field("obs.agentview_image").type == pa.binary(8 * 8 * 3)  # one value per step
    assert store.steps_schema("lift").field("obs.agentview_image").type.list_size == 8 * 8 * 3
    eps = store.episodes("lift")
    assert eps["length"].to_list() == [5, 6, 7]
    assert eps["source"].to_list() == ["mh"] * 3
    assert eps["filter_keys"].to_list() == [["train"], ["train"], ["valid"]]
    steps = store.read_steps("lift", ["action"], episodes=[1])
    assert steps.num_rows == 6 and steps["step"].to_pylist() == list(range(6))
    manifest = json.loads((tmp_path / "store" / "dtdata.json").read_text())
    assert manifest["tasks"]["lift"]["sources"]["mh"]["env_args"]["env_name"] == "Lift"


def test_merge_and_replace_never_duplicates(tmp_path):
    ph = make_file(tmp_path / "lift_ph.hdf5", 3, seed=1)
    mg = make_file(tmp_path / "lift_mg.hdf5", 4, seed=2)
    out = tmp_path / "store"
    run(ConvertConfig((ph,), out))
    run(ConvertConfig((mg,), out))
    assert Store.open(out).episodes("lift").height == 7
    make_file(ph, 2, seed=3)  # the PH file changed on disk: converting it again replaces its episodes
    run(ConvertConfig((ph,), out))
    store = Store.open(out)
    eps = store.episodes("lift")
    assert eps.height == 6
    assert sorted(eps.filter(source="ph")["demo"].to_list()) == ["demo_0", "demo_1"]
    assert eps["episode"].n_unique() == 6
    assert differences(ph, export(ExportConfig(out, source="ph", out=tmp_path / "ph.hdf5")).path) == []
    assert differences(mg, export(ExportConfig(out, source="mg", out=tmp_path / "mg.hdf5")).path) == []


def test_tasks_go_to_their_own_folders(tmp_path):
    lift = make_file(tmp_path / "lift_ph.hdf5", 2)
    can_args = {**LIFT_ENV_ARGS, "env_name": "PickPlaceCan"}
    can = make_file(tmp_path / "can_ph.hdf5", 2, env_args=can_args)
    store = Store.open(run(ConvertConfig((lift, can), tmp_path / "store")).store)
    assert sorted(store.tasks) == ["can", "lift"]
    assert (tmp_path / "store" / "can" / "steps" / "source=ph" / "part-00000.parquet").exists()
    ids = store.episodes("lift")["episode"].to_list() + store.episodes("can")["episode"].to_list()
    assert len(set(ids)) == 4


def test_row_groups_hold_whole_episodes(tmp_path):
    src = make_file(tmp_path / "lift_mg.hdf5", 9, lengths=[10] * 9)
    run(ConvertConfig((src,), tmp_path / "store", batch_rows=25))
    pf = pq.ParquetFile(tmp_path / "store" / "lift" / "steps" / "source=mg" / "part-00000.parquet")
    assert pf.num_row_groups == 3  # 30 + 30 + 30 rows: batches close after the episode that passes 25
    for i in range(pf.num_row_groups):
        steps = pf.read_row_group(i, columns=["step"])["step"].to_numpy()
        assert steps[0] == 0 and np.count_nonzero(steps == 0) == 3


def test_source_detection(tmp_path):
    from dtdata.io.robomimic import RobomimicReader

    nested = tmp_path / "lift" / "mg"
    nested.mkdir(parents=True)
    f = make_file(nested / "low_dim_sparse_v15.hdf5", 2)
    with RobomimicReader(f) as r:
        assert detect_source(f, r.meta) == "mg"
    g = make_file(tmp_path / "demos.hdf5", 6, masks={"better": ["demo_0"], "okay": ["demo_1"], "worse": ["demo_2"]})
    with RobomimicReader(g) as r:
        assert detect_source(g, r.meta) == "mh"
