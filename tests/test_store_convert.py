"""Re-converting: an unchanged file is a no-op, `--force` redoes it, a changed file replaces its episodes
(and the models only it used); selections whose basis changed are stale and `train --select` remakes them."""

from __future__ import annotations

import json

import pyarrow.parquet as pq
from typer.testing import CliRunner

from dtdata import schemas as S
from dtdata.cli import app
from dtdata.io.store import Store
from dtdata.pipelines import select
from dtdata.pipelines.convert import ConvertConfig, run
from tests.factories import make_file

runner = CliRunner()


def _ok(*args: str) -> str:
    result = runner.invoke(app, list(args))
    assert result.exit_code == 0, result.output
    return result.output


def _prepared(tmp_path):
    """A store with quality (by the recorded reward) and a selection made from it."""
    src = make_file(tmp_path / "lift_mg.hdf5", 4, seed=1)
    store = tmp_path / "store"
    _ok("convert", str(src), "--out", str(store))
    _ok("quality", str(store), "--reward", "recorded")
    _ok("select", str(store), "--top", "50%", "--reward", "recorded", "--name", "best")
    return src, store


def test_unchanged_file_is_skipped_keeping_everything(tmp_path):
    src, store = _prepared(tmp_path)
    manifest = (store / S.MANIFEST).read_text()
    episodes = pq.read_table(store / "lift" / S.EPISODES_FILE)
    out = _ok("convert", str(src), "--out", str(store), "--json")
    assert json.loads(out)["files"][0]["skipped"] is True
    assert (store / S.MANIFEST).read_text() == manifest  # no commit at all: ids, quality, selection kept
    assert pq.read_table(store / "lift" / S.EPISODES_FILE).equals(episodes)
    assert select.stale_reason(Store.open(store).meta("lift"), "best") is None


def test_force_converts_again_and_marks_selections_stale(tmp_path):
    src, store = _prepared(tmp_path)
    before = Store.open(store).episodes("lift")["episode"].to_list()
    out = _ok("convert", str(src), "--out", str(store), "--force", "--json")
    assert json.loads(out)["files"][0]["skipped"] is False
    s = Store.open(store)
    after = s.episodes("lift")
    assert after.height == len(before) and set(after["episode"].to_list()).isdisjoint(before)
    assert "converted" in select.stale_reason(s.meta("lift"), "best")
    assert "stale" in _ok("info", str(store))


def test_changed_file_replaces_its_episodes_and_orphaned_models(tmp_path):
    src = make_file(tmp_path / "lift_mg.hdf5", 4, seed=1)
    store = tmp_path / "store"
    run(ConvertConfig((src,), store))
    old_models = set(pq.read_table(store / "lift" / S.MODELS_FILE)["model_sha256"].to_pylist())
    make_file(tmp_path / "lift_mg.hdf5", 3, seed=2)  # same name, new content (other models)
    result = run(ConvertConfig((src,), store))
    assert result.files[0].replaced and not result.files[0].skipped
    s = Store.open(store)
    eps = s.episodes("lift")
    assert eps.height == 3
    models = set(pq.read_table(store / "lift" / S.MODELS_FILE)["model_sha256"].to_pylist())
    assert models == set(eps["model_sha256"].to_list())  # the replaced episodes' models went with them
    assert old_models - models


def test_train_select_remakes_a_stale_selection(tmp_path):
    from dtdata.pipelines.train import stages as _stages
    from dtdata.pipelines.train.stages import StageLog

    src, store = _prepared(tmp_path)
    _ok("convert", str(src), "--out", str(store), "--force")
    stale = Store.open(store)
    assert select.stale_reason(stale.meta("lift"), "best") is not None

    class Config:
        top, select = None, "best"

    stages = StageLog()
    name, fresh = _stages.select_stage(Config(), stale, "lift", stages)
    assert name == "best" and select.stale_reason(fresh.meta("lift"), "best") is None
    assert "made again" in stages.done[0].detail
    eps = fresh.episodes("lift")
    chosen = eps.filter(eps["filter_keys"].list.contains("best"))
    assert chosen.height == fresh.task("lift")["selections"]["best"]["episodes"] == 2
