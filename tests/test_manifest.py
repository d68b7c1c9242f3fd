"""The typed manifest (io/manifest.py), the run-folder records (io/runs.py) and atomic writes (io/atomic.py)."""

from __future__ import annotations

import json
import shutil

import pyarrow as pa
import pytest

from dtdata import schemas as S
from dtdata.errors import InputError
from dtdata.io.atomic import atomic_path
from dtdata.io.manifest import SelectionRecord, TaskMeta, selection_stale_reason
from dtdata.io.runs import RUN_FILE, EvalRecord, RunRecord
from dtdata.io.store import Store


def test_task_meta_reads_what_the_raw_manifest_holds(generated_store):
    store = Store.open(generated_store)
    raw, meta = store.task("lift"), store.meta("lift")
    assert meta.env_name == raw["env_name"] == "Lift"
    assert meta.sources == list(raw["sources"]) and set(meta.sources) == {"ph", "mh", "mg"}
    for source in meta.sources:
        assert meta.env_args(source) == raw["sources"][source]["env_args"]
    assert meta.env_args() == raw["sources"][meta.sources[0]]["env_args"]
    files = meta.files()
    assert [(f.name, f.source, f.part, f.episodes, f.steps, f.sha256) for f in files] == [
        (d["name"], d["source"], d["part"], d["episodes"], d["steps"], d.get("sha256")) for d in raw["files"]]
    assert [f.name for f in meta.files(["mh"])] == [d["name"] for d in raw["files"] if d["source"] == "mh"]
    assert meta.file(files[0].name) == files[0] and meta.file("nope.hdf5") is None
    assert set(meta.columns) == set(raw["columns"]) and meta.has_column(S.ACTION)
    assert meta.rewards == raw["rewards"] == {}
    two = TaskMeta("t", {"env_name": "X", "sources": {"mg": {"env_args": {"n": 1}}, "ph": {"env_args": {"n": 2}}}})
    assert (two.env_args(), two.env_args("ph"), two.sources) == ({"n": 1}, {"n": 2}, ["mg", "ph"])


def test_transaction_edits_say_what_they_mean(generated_store, tmp_path):
    path = tmp_path / "store"
    shutil.copytree(generated_store, path)
    store = Store.open(path)
    with store.transaction("test") as txn:
        eps = pa.table({S.EPISODE: pa.array(store.episodes("lift")[S.EPISODE].to_list(), pa.int64())})
        n = eps.num_rows
        txn.set_episode_columns("lift", eps.append_column(S.return_column("dense"), pa.array([1.0] * n))
                                .append_column(S.SUCCESS_STEP, pa.array([3] * n, pa.int64())))
        txn.set_rewards("lift", {"dense": {"kind": "dense"}})
        txn.record_quality("lift", ["dense"])
        assert txn.meta("lift").quality == {"dense": {"kind": "dense"}}
        assert txn.meta("lift").quality_is_current("dense")
        record = SelectionRecord("top", 2, 10, reward="dense", top=0.5, by="trajectories", sources=("ph",),
                                 basis=txn.selection_basis("lift", "dense", False))
        txn.record_selection("lift", "top", record)
        txn.commit()
    store = Store.open(path)
    assert store.meta("lift").selection("top") == record
    assert store.task("lift")["selections"]["top"] == record.to_dict()
    assert selection_stale_reason(store.meta("lift"), "top") is None
    with store.transaction("test") as txn:
        txn.invalidate_quality("lift")
        txn.commit()
    store = Store.open(path)
    assert store.meta("lift").quality == {}
    assert not {S.return_column("dense"), S.SUCCESS_STEP} & set(store.episodes("lift").columns)
    assert "recomputed" in selection_stale_reason(store.meta("lift"), "top")


def test_run_record_round_trip_and_errors(tmp_path):
    doc = {"name": "r", "model": "dt", "checkpoint": "checkpoint.pt", "metrics": "metrics.parquet",
           "config": {"steps": 3}, "resolved": {"store": "/s", "task": "lift"},
           "data": {"task": "lift", "reward": "dense", "obs_keys": ["object"], "by_source": {"ph": {}, "mg": {}}},
           "env_args": {"env_name": "Lift"}, "train": {"steps": 3}, "stages": [], "dtdata": "0"}
    (tmp_path / RUN_FILE).write_text(json.dumps(doc))
    record = RunRecord.read(tmp_path)
    assert record.to_dict() == doc
    assert (record.task, record.reward, record.obs_keys, record.sources) == ("lift", "dense", ("object",), ["ph", "mg"])
    (tmp_path / "copy").mkdir()
    record.write(tmp_path / "copy")
    assert json.loads((tmp_path / "copy" / RUN_FILE).read_text()) == doc
    assert EvalRecord.read(tmp_path) is None
    (tmp_path / "eval.json").write_text(json.dumps({"episodes": 2}))
    with pytest.raises(InputError, match="is not an evaluation written by `dtdata evaluate`"):
        EvalRecord.read(tmp_path)
    with pytest.raises(InputError, match="not a run folder"):
        RunRecord.read(tmp_path / "copy" / "none")


def test_atomic_path_keeps_the_old_file_when_the_write_fails(tmp_path):
    target = tmp_path / "f.json"
    target.write_text("old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("interrupted")
    assert target.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]
    with atomic_path(target) as tmp:
        tmp.write_text("new")
    assert target.read_text() == "new" and sorted(p.name for p in tmp_path.iterdir()) == ["f.json"]
