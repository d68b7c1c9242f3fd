"""The Python API: open a store, select episodes, read only the steps columns and rows needed."""

from __future__ import annotations

import shutil

import numpy as np
import pyarrow.parquet as pq
import pytest

from dtdata.api import Dataset, Selection, open_store
from dtdata.errors import ConfigError, StoreError
from dtdata.pipelines.convert import ConvertConfig
from dtdata.pipelines.convert import run as convert
from dtdata.pipelines.quality import QualityConfig
from dtdata.pipelines.quality import run as quality
from dtdata.pipelines.select import SelectConfig
from dtdata.pipelines.select import run as select
from tests.factories import LIFT_ENV_ARGS, make_file
from tests.quality_helpers import add_rewards, make_store


@pytest.fixture
def store(tmp_path):
    """ph 0-1, mh 2-4 (better: 2, 3), mg 5-6, with an image key; semi-sparse returns 500, 10, 497, 500, 3, 4, 4."""
    masks = {"mh": {"better": ["demo_0", "demo_1"], "worse": ["demo_2"]}}
    path = make_store(tmp_path, {"ph": [4, 4], "mh": [6, 6, 6], "mg": [8, 8]}, masks=masks, image=True)
    add_rewards(path, {0: 1.0, 1: [1.0, 2.0, 3.0, 4.0], 3: 1.0}, {0: 2, 2: 6, 3: 3})
    return path


def _reference(path, column, ids):
    """The column for these episodes straight from the part files, in (episode, step) order."""
    rows = []
    for part in sorted(path.glob("lift/steps/source=*/part-*.parquet")):
        t = pq.read_table(part, columns=["episode", "step", column]).to_pylist()
        rows += [r for r in t if r["episode"] in ids]
    rows.sort(key=lambda r: (r["episode"], r["step"]))
    return [r[column] for r in rows]


def test_open_store(store):
    ds = open_store(store)
    assert isinstance(ds, Dataset) and ds.tasks == ["lift"] and ds.path == store
    eps = ds.episodes()
    assert eps.height == 7 and eps["source"].to_list() == ["ph"] * 2 + ["mh"] * 3 + ["mg"] * 2
    assert ds.episodes(columns=["episode", "length"]).columns == ["episode", "length"]
    assert {"action", "obs.object", "reward.semi_sparse", "success"} <= set(ds.columns())
    with pytest.raises(StoreError, match="not a dtdata store"):
        open_store(store / "lift")


def test_selection_steps_are_exact(store):
    sel = open_store(store).select('source == "mh" or length == 8', mask=None)
    assert isinstance(sel, Selection) and len(sel) == 5
    assert sel.episode_ids.tolist() == [2, 3, 4, 5, 6]
    assert sel.offsets.tolist() == [0, 6, 12, 18, 26, 34] and sel.num_steps == 34
    arrays = sel.steps(["action", "obs.object", "obs.agentview_image", "reward.semi_sparse", "success"])
    assert set(arrays) == {"action", "obs.object", "obs.agentview_image", "reward.semi_sparse", "success"}
    assert arrays["action"].shape == (34, 7) and arrays["action"].dtype == np.float64
    assert arrays["obs.object"].shape == (34, 10)
    assert arrays["obs.agentview_image"].shape == (34, 8, 8, 3) and arrays["obs.agentview_image"].dtype == np.uint8
    assert arrays["success"].dtype == np.bool_ and arrays["success"].shape == (34,)
    ids = set(sel.episode_ids.tolist())
    np.testing.assert_array_equal(arrays["action"], np.array(_reference(store, "action", ids)))
    np.testing.assert_array_equal(arrays["reward.semi_sparse"], _reference(store, "reward.semi_sparse", ids))
    # episode 3 (rows 6:12) succeeds at step 3: dense 1, 1 + 497, then nothing
    first = arrays["reward.semi_sparse"][sel.offsets[1]:sel.offsets[2]]
    assert first.tolist() == [1.0, 1.0, 498.0, 0.0, 0.0, 0.0]


def test_select_filters_and_top(store):
    ds = open_store(store)
    assert ds.select(mask="better").episode_ids.tolist() == [2, 3]
    assert ds.select(mask=["train"], sources="ph,mg").episode_ids.tolist() == [0, 5]
    assert ds.select(mask=["better", "worse"]).episode_ids.tolist() == []
    assert ds.select(sources=["ph", "mg"]).episode_ids.tolist() == [0, 1, 5, 6]
    with pytest.raises(StoreError, match="run `dtdata quality"):
        ds.select(top="50%")
    quality(QualityConfig(store))
    assert ds.select(top="30%").episode_ids.tolist() == [0, 3]  # 500 (ep 0), 500 (ep 3): ties by id
    assert ds.select(top=0.5, by="steps", sources="mh,mg").episode_ids.tolist() == [2, 3]
    select(SelectConfig(store, top=0.3, name="top30"))
    assert ds.select(mask="top30").episode_ids.tolist() == ds.select(top="30%").episode_ids.tolist()
    assert ds.selections()["top30"]["episodes"] == 2
    with pytest.raises(ConfigError, match="--where"):
        ds.select("len(source) > 1")
    with pytest.raises(ConfigError, match="by must be"):
        ds.select(top=0.1, by="knapsack")


def test_empty_selection(store):
    sel = open_store(store).select("length > 100")
    assert len(sel) == 0 and sel.offsets.tolist() == [0]
    arrays = sel.steps(["action", "success"])
    assert arrays["action"].shape == (0, 7) and arrays["success"].shape == (0,)


def test_reads_only_the_task_and_columns_needed(tmp_path, store):
    can_args = {**LIFT_ENV_ARGS, "env_name": "PickPlaceCan"}
    convert(ConvertConfig((make_file(tmp_path / "can_ph.hdf5", 2, lengths=[3, 5], env_args=can_args),), store))
    ds = open_store(store)
    assert sorted(ds.tasks) == ["can", "lift"]
    with pytest.raises(StoreError, match="holds 2 tasks"):
        ds.select()
    assert ds.episodes().height == 9  # every task's episodes, stacked
    # the lift steps are gone: reading can's steps must not touch them
    shutil.rmtree(store / "lift" / "steps")
    sel = ds.select(task="can")
    assert sel.episode_ids.tolist() == [7, 8]
    assert sel.steps(["action"])["action"].shape == (8, 7)
    with pytest.raises(StoreError, match="no steps column 'obs.nope'"):
        sel.steps(["obs.nope"])
    with pytest.raises(StoreError, match="no task 'square'"):
        ds.select(task="square")
