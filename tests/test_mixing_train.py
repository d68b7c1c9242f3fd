"""`dtdata train --mix` / `--priority`: DT windows drawn from several stores at fixed ratios (no simulator:
hand-built stores, no evaluation)."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from typer.testing import CliRunner

from dtdata.api import open_store
from dtdata.cli import app
from dtdata.learn.windows import Normalizer
from dtdata.pipelines.train.mixing_data import episode_arrays, window_mix
from dtdata.pipelines.train.training_data import DataSpec
from tests.quality_helpers import add_rewards, make_store

runner = CliRunner()
FAST = ["--steps", "4", "--batch-size", "8", "--eval-episodes", "0", "--device", "cpu"]


@pytest.fixture
def stores(tmp_path):
    demos = make_store(tmp_path / "d", {"ph": [6, 5], "mg": [7, 5]})
    add_rewards(demos, {0: 1.0, 1: 2.0, 2: 0.5, 3: 0.25}, {0: 4, 1: 5})
    run = tmp_path / "first"
    shutil.move(make_store(tmp_path / "r", {"mg": [4, 3, 6]}, masks={"mg": {"success": ["demo_0", "demo_2"]}}),
                run / "rollouts")
    add_rewards(run / "rollouts", {}, {0: 2})
    return demos, run


def test_train_mixes_demos_and_rollouts(stores, tmp_path):
    demos, run = stores
    out = tmp_path / "mixed"
    res = runner.invoke(app, ["train", str(demos), "--out", str(out), "--model", "dt", "--context", "3", *FAST,
                              "--sources", "ph", "--mix", f"demos:0.75,{run}#success:0.25", "--json"])
    assert res.exit_code == 0, res.output
    info = json.loads((out / "run.json").read_text())
    mix = info["resolved"]["mix"]
    assert [(m["name"], m["episodes"], m["steps"], m["ratio"]) for m in mix["sources"]] == [
        ("demos", 2, 11, 0.75), (f"{run}#success", 2, 10, 0.25)]
    assert mix["sources"][1]["store"] == str(run / "rollouts")
    assert info["config"]["mix"] == [["demos", 0.75], [f"{run}#success", 0.25]]
    # the states were normalised over every mixed step: the ph demos and the two successful rollouts
    ph = open_store(demos).select(sources="ph")
    wins = open_store(run / "rollouts").select(mask="success")
    states = np.concatenate([episode_arrays(s, "semi-sparse", info["config"]["obs_keys"]).states for s in (ph, wins)])
    payload = torch.load(out / "checkpoint.pt", weights_only=True)
    np.testing.assert_array_equal(np.asarray(payload["normalizer"]["mean"], np.float32),
                                  Normalizer.from_data(states).mean)


def test_unmixed_runs_record_no_mix(stores, tmp_path):
    demos, _ = stores
    res = runner.invoke(app, ["train", str(demos), "--out", str(tmp_path / "plain"), "--model", "bc", *FAST])
    assert res.exit_code == 0, res.output
    info = json.loads((tmp_path / "plain" / "run.json").read_text())
    assert "mix" not in info["config"] and "mix" not in info["resolved"]


def test_window_mix_batches_hold_the_ratio(stores):
    demos, run = stores
    store = open_store(demos).store
    spec = DataSpec(reward="semi-sparse", task="lift")
    mix, record = window_mix(store, "lift", spec, (("ph", 0.5), (str(run), 0.5)), "length", 1.0)
    assert [r["episodes"] for r in record] == [2, 3]
    sampler = mix.sampler(context=2, rtg_scale=0.1, normalizer=Normalizer.from_data(mix.combined().states), seed=0)
    for _ in range(20):
        mb = sampler.mixed.sample(10)
        assert np.bincount(mb.source).tolist() == [5, 5]
        assert mb.batch.states.shape == (10, 2, 19)
    combined = mix.combined()
    assert combined.offsets.tolist() == [0, 6, 11, 15, 18, 24]


@pytest.mark.parametrize(("mix", "message"), [
    ("demos:0.5,nope:0.5", "error: --mix: source 'nope' is not demos, a store or run folder, a source or a filter key"),
    ("demos:0.5,ph:0.4", "error: --mix: ratios must sum to 1, got 0.9 in 'demos:0.5,ph:0.4'"),
    ("demos", "error: --mix: each source must look like NAME:RATIO with a ratio > 0, got 'demos'"),
])
def test_bad_mix_is_usage_error_and_writes_no_run(stores, tmp_path, mix, message):
    demos, _ = stores
    out = tmp_path / "bad"
    res = runner.invoke(app, ["train", str(demos), "--out", str(out), "--model", "bc", *FAST, "--mix", mix])
    assert res.exit_code == 2, res.output
    assert res.stderr.startswith(message) and len(res.stderr.strip().splitlines()) == 1
    assert not out.exists()


def test_rewards_defined_differently_are_refused(stores, tmp_path):
    demos, run = stores
    add_rewards(run / "rollouts", {}, {0: 2}, horizon=100)
    res = runner.invoke(app, ["train", str(demos), "--out", str(tmp_path / "run-out"), "--model", "bc", *FAST,
                              "--mix", f"demos:0.5,{run}:0.5"])
    assert res.exit_code == 2
    assert "defines semi-sparse as {'horizon': 100, 'base': 'dense'}, 'demos' as {'horizon': 500" in res.stderr


def test_missing_priorities_name_the_episode(stores, tmp_path):
    demos, _ = stores
    res = runner.invoke(app, ["train", str(demos), "--out", str(tmp_path / "run-out"), "--model", "bc", *FAST,
                              "--sources", "mg", "--priority", "success_step"])
    assert res.exit_code == 1
    assert res.stderr == f"error: {demos / 'lift'}: 2: success_step: priority nan is not a finite number >= 0\n"
    assert not (tmp_path / "run-out").exists()
