"""Returns, success, percentiles and the quality summary, on hand-computed cases and small built stores."""

from __future__ import annotations

import json

import numpy as np
import polars as pl
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from dtdata import schemas as S
from dtdata.cli import app
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store
from dtdata.pipelines.quality import QualityConfig, run
from dtdata.quality import episodes as Q
from tests.quality_helpers import add_rewards, make_store

runner = CliRunner()


@pytest.mark.parametrize(
    ("returns", "expected"),
    [
        ([3.0, 1.0, 3.0, 2.0], [250 / 3, 0.0, 250 / 3, 100 / 3]),  # ranks 3.5, 1, 3.5, 2 over n = 4
        ([5.0, 5.0, 5.0], [50.0, 50.0, 50.0]),  # all tied: rank 2 of 3
        ([7.0], [100.0]),  # n = 1
        ([1.0, 2.0], [0.0, 100.0]),
        ([-1.0, 0.0, 10.0, 0.0, 4.0], [0.0, 37.5, 100.0, 37.5, 75.0]),
    ],
)
def test_percentiles_by_hand(returns, expected):
    frame = pl.DataFrame({"episode": range(len(returns)), "return.dense": returns})
    got = Q.add_percentiles(frame, ["dense"])["percentile.dense"].to_list()
    assert got == pytest.approx(expected)


def _steps() -> pl.DataFrame:
    return pl.DataFrame({
        "episode": [4, 4, 4, 7, 7, 9],
        "step": [0, 1, 2, 0, 1, 0],
        "reward.dense": [0.5, 0.25, 1.0, 2.0, 3.0, -1.0],
        "success": [False, True, True, False, False, True],
    })


def test_episode_stats_by_hand():
    stats = Q.combine_stats([Q.episode_stats(_steps(), ["dense"], success=True)], ["dense"], success=True)
    assert stats.to_dicts() == [
        {"episode": 4, Q.STEPS_SEEN: 3, "return.dense": 1.75, "success": True, "success_step": 2},
        {"episode": 7, Q.STEPS_SEEN: 2, "return.dense": 5.0, "success": False, "success_step": None},
        {"episode": 9, Q.STEPS_SEEN: 1, "return.dense": -1.0, "success": True, "success_step": 1},
    ]


def test_partial_stats_combine_exactly():
    steps = _steps()
    whole = Q.combine_stats([Q.episode_stats(steps, ["dense"], success=True)], ["dense"], success=True)
    halves = [Q.episode_stats(steps.slice(0, 2), ["dense"], success=True),
              Q.episode_stats(steps.slice(2), ["dense"], success=True)]
    assert Q.combine_stats(halves, ["dense"], success=True).equals(whole)


@pytest.fixture
def store(tmp_path):
    """ph: ids 0-1 (4 steps), mh: 2-4 (6 steps), mg: 5-6 (8 steps)."""
    path = make_store(tmp_path, {"ph": [4, 4], "mh": [6, 6, 6], "mg": [8, 8]})
    add_rewards(path, {0: 1.0, 1: [1.0, 2.0, 3.0, 4.0]}, {0: 2, 2: 6, 3: 3})
    return path


def test_quality_writes_episode_columns(store):
    result = run(QualityConfig(store))
    assert result.rewards == {"lift": ["dense", "sparse", "semi-sparse"]}
    eps = Store.open(store).episodes("lift").sort("episode")
    assert eps["return.dense"].to_list() == [4.0, 10.0, 3.0, 3.0, 3.0, 4.0, 4.0]
    assert eps["return.sparse"].to_list() == [3.0, 0.0, 1.0, 4.0, 0.0, 0.0, 0.0]
    # semi-sparse: dense before t*, dense + (500 - (t* + 1)) at t*, nothing after
    assert eps["return.semi_sparse"].to_list() == [1.0 + 1.0 + 498, 10.0, 2.5 + 0.5 + 494, 1.0 + 0.5 + 497, 3.0, 4.0, 4.0]
    assert eps["success"].to_list() == [True, False, True, True, False, False, False]
    assert eps["success_step"].to_list() == [2, None, 6, 3, None, None, None]
    assert eps["length"].to_list() == [4, 4, 6, 6, 6, 8, 8]
    # dense returns 4, 10, 3, 3, 3, 4, 4: three tied at rank 2, three tied at rank 5, then 7
    assert eps["percentile.dense"].to_list() == pytest.approx([400 / 6, 100, 100 / 6, 100 / 6, 100 / 6, 400 / 6, 400 / 6])
    schema = pq.read_schema(store / "lift" / S.EPISODES_FILE)
    assert schema.field("success").type == "bool" and schema.field("success_step").type == "int64"
    assert schema.field("filter_keys").type.value_type == "string"  # untouched columns keep their types
    assert Store.open(store).manifest["tasks"]["lift"]["quality"]["semi-sparse"] == {"horizon": 500, "base": "dense"}


def test_semi_sparse_ranks_tiers_where_dense_inverts_them(tmp_path):
    """Fast PH successes, slower MH successes, MG failures that pile up dense reward for longer."""
    path = make_store(tmp_path, {"ph": [5, 6], "mh": [9, 10], "mg": [20, 22]})
    add_rewards(path, {i: 0.25 for i in range(6)}, {0: 5, 1: 6, 2: 9, 3: 10})
    result = run(QualityConfig(path))
    ranking = {r.reward: r for r in result.rankings}
    # tiers of two episodes each are ties, so a perfect ordering gives rho 0.956, not 1
    assert ranking["semi-sparse"].rho_tier == pytest.approx(0.9562, abs=1e-4)
    assert ranking["semi-sparse"].rho_speed == pytest.approx(1.0)
    assert ranking["semi-sparse"].rho_success > 0.8
    assert ranking["dense"].rho_tier == pytest.approx(-0.9562, abs=1e-4)
    assert ranking["dense"].rho_success < 0
    by_source = {s.source: s for s in result.sources if s.reward == "semi-sparse"}
    assert [by_source[s].success_rate for s in ("ph", "mh", "mg")] == [1.0, 1.0, 0.0]
    assert by_source["ph"].mean_percentile > by_source["mh"].mean_percentile > by_source["mg"].mean_percentile
    assert [s.source for s in result.sources if s.reward == "dense"] == ["ph", "mh", "mg"]


def test_quality_needs_relabelled_rewards(tmp_path):
    path = make_store(tmp_path, {"ph": [4, 5]})
    before = (path / "lift" / S.EPISODES_FILE).read_bytes()
    with pytest.raises(StoreError, match="run `dtdata relabel"):
        run(QualityConfig(path))
    res = runner.invoke(app, ["quality", str(path)])
    assert res.exit_code == 1
    assert res.stderr.startswith("error: ") and "dtdata relabel" in res.stderr and "--reward recorded" in res.stderr
    assert (path / "lift" / S.EPISODES_FILE).read_bytes() == before


def test_recorded_reward_without_relabelling(tmp_path):
    path = make_store(tmp_path, {"ph": [4, 5], "mg": [3]})
    run(QualityConfig(path, rewards=("recorded",)))
    eps = Store.open(path).episodes("lift").sort("episode")
    recorded = pq.read_table(path / "lift" / "steps" / "source=ph" / "part-00000.parquet", columns=["episode", "reward"])
    ph = pl.from_arrow(recorded).group_by("episode").agg(pl.col("reward").sum()).sort("episode")
    assert eps["return.recorded"].to_list()[:2] == ph["reward"].to_list()
    assert "percentile.recorded" in eps.columns
    assert "success" not in eps.columns  # no success signal before relabelling


def test_unknown_reward_and_bad_config(store):
    with pytest.raises(StoreError, match="no relabelled reward 'shaped'"):
        run(QualityConfig(store, rewards=("shaped",)))
    assert run(QualityConfig(store, rewards=("all",))).rewards == {"lift": ["dense", "sparse", "semi-sparse"]}
    with pytest.raises(ConfigError, match="twice"):
        QualityConfig(store, rewards=("dense", "dense"))
    res = runner.invoke(app, ["quality", str(store), "--task", "can"])
    assert res.exit_code == 1 and "no task 'can'" in res.stderr


def test_rerun_replaces_and_keeps_other_rewards(store):
    run(QualityConfig(store, rewards=("dense",)))
    add_rewards(store, {i: 2.0 for i in range(7)}, {})  # relabelled again: every step 2.0, never a success
    run(QualityConfig(store, rewards=("sparse",)))
    eps = Store.open(store).episodes("lift").sort("episode")
    assert eps["return.dense"].to_list() == [4.0, 10.0, 3.0, 3.0, 3.0, 4.0, 4.0]  # not asked for: kept
    assert eps["return.sparse"].to_list() == [0.0] * 7
    assert eps["success"].to_list() == [False] * 7
    assert eps.columns.count("return.sparse") == 1


def test_cli_prints_the_tables(store):
    res = runner.invoke(app, ["quality", str(store)], env={"COLUMNS": "200"})
    assert res.exit_code == 0, res.output
    for needle in ("lift: semi-sparse return by source", "return p50", "mean length", "Spearman",
                   "ρ success", "ρ -length", "ρ tier", "semi-sparse", "mh"):
        assert needle in res.stdout
    # PH: 2 episodes, one success, semi-sparse returns 500 and 10 -> p50 255
    ph_rows = [line for line in res.stdout.splitlines() if "│ ph " in line]
    assert any("255.00" in line and "50%" in line for line in ph_rows)


def test_cli_json(store):
    res = runner.invoke(app, ["quality", str(store), "--reward", "semi-sparse", "--json"])
    assert res.exit_code == 0, res.output
    doc = json.loads(res.stdout)
    assert doc["rewards"] == {"lift": ["semi-sparse"]}
    ph = next(s for s in doc["sources"] if s["source"] == "ph")
    assert ph["episodes"] == 2 and ph["success_rate"] == 0.5 and ph["return_p50"] == 255.0
    assert doc["rankings"][0]["successes"] == 3
    assert np.isfinite(doc["rankings"][0]["rho_success"])
