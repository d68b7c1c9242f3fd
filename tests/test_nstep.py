"""Discounted and n-step returns (dtdata/returns.py), `dtdata returns` and the transitions view, against a plain
per-step loop on hand-made episodes."""

from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from dtdata import schemas as S
from dtdata.api import open_store
from dtdata.cli import app
from dtdata.errors import ConfigError, StoreError
from dtdata.io.store import Store
from dtdata.learn.transitions import TransitionSampler
from dtdata.pipelines.returns import ReturnsConfig, run
from dtdata.returns import ReturnParams, discounted_returns, nstep_returns
from tests.quality_helpers import add_rewards, make_store

runner = CliRunner()


def loop_targets(episodes: list[list[float]], gamma: float, n: int):
    """The definitions, one step at a time: G_t, R^(n)_t, bootstrap step, discount."""
    g_all, r_all, b_all, d_all = [], [], [], []
    for rewards in episodes:
        big_n = len(rewards)
        for t in range(big_n):
            g = 0.0
            for k in range(big_n - 1, t - 1, -1):  # backwards, as the recursion G_t = r_t + γ G_{t+1}
                g = rewards[k] + gamma * g
            acc = 0.0
            for k in range(min(n, big_n - t)):
                acc += gamma**k * rewards[t + k]
            ends_first = t + n >= big_n  # s_{t+n} is not a recorded state
            g_all.append(g)
            r_all.append(acc)
            b_all.append(-1 if ends_first else t + n)
            d_all.append(0.0 if ends_first else gamma**n)
    return np.array(g_all), np.array(r_all), np.array(b_all), np.array(d_all)


def concat(episodes):
    rewards = np.concatenate([np.asarray(e, np.float64) for e in episodes])
    offsets = np.concatenate([[0], np.cumsum([len(e) for e in episodes])])
    return rewards, offsets


HAND = [
    [1.0, 0.0, 2.0, 0.5, -1.0, 3.0, 0.0],  # 7 steps: n = 3 ends inside the window for t >= 4
    [5.0],  # one step: no bootstrap at all
    [0.0, 0.0, 1.0],  # shorter than n = 3 from t = 0: R^(3)_0 sums the whole episode, discount 0
    [0.25, -0.5, 0.75, 1.0, 0.0, 0.0, 0.0, 0.0, 2.0, 1.5],
]


@pytest.mark.parametrize(("gamma", "n"), [(0.9, 3), (0.99, 1), (1.0, 2), (0.0, 1), (0.5, 10), (0.97, 4)])
def test_returns_match_a_plain_loop(gamma, n):
    rewards, offsets = concat(HAND)
    g, r, b, d = loop_targets(HAND, gamma, n)
    assert discounted_returns(rewards, offsets, gamma) == pytest.approx(g, rel=1e-12, abs=1e-12)
    ns = nstep_returns(rewards, offsets, gamma, n)
    np.testing.assert_array_equal(ns.ret, r)  # same order of summation: bit for bit
    np.testing.assert_array_equal(ns.bootstrap, b)
    np.testing.assert_array_equal(ns.discount, d)
    assert ns.bootstrap.dtype == np.int32


def test_episode_end_inside_the_window_by_hand():
    rewards, offsets = concat([[1.0, 2.0, 4.0], [8.0, 16.0]])
    ns = nstep_returns(rewards, offsets, 0.5, 2)
    # episode 0: t=0 -> 1 + 0.5*2, bootstrap s_2, γ^2; t=1 -> 2 + 0.5*4, ends (t+2 = 3 = N): no bootstrap
    # t=2 -> 4 alone; episode 1 never reaches its next episode's rewards
    assert ns.ret.tolist() == [2.0, 4.0, 4.0, 16.0, 16.0]
    assert ns.bootstrap.tolist() == [2, -1, -1, -1, -1]
    assert ns.discount.tolist() == [0.25, 0.0, 0.0, 0.0, 0.0]
    assert discounted_returns(rewards, offsets, 0.5).tolist() == [1 + 1 + 1.0, 2 + 2.0, 4.0, 16.0, 16.0]


@pytest.mark.parametrize(("gamma", "n", "message"), [
    (1.5, 3, "--gamma must be in [0, 1], got 1.5"), (-0.1, 3, "--gamma must be in [0, 1]"),
    (float("nan"), 3, "--gamma must be in [0, 1]"), (0.9, 0, "--n must be an integer >= 1, got 0"),
    (0.9, 2.5, "--n must be an integer >= 1"),
])
def test_bad_parameters(gamma, n, message):
    with pytest.raises(ConfigError, match=message.replace("[", r"\[").replace("]", r"\]")):
        ReturnParams(gamma, n)


# --- the store ------------------------------------------------------------------------------------------

DENSE = {0: [0.1, 0.2, 0.3, 0.4, 0.5, 0.6], 1: [1.0, -1.0, 0.5, 0.0, 2.0], 2: [0.3] * 7, 3: [0.9, 0.8, 0.7, 0.6, 0.5]}


@pytest.fixture
def store(tmp_path):
    path = make_store(tmp_path, {"ph": [6, 5], "mg": [7, 5]})
    add_rewards(path, DENSE, {0: 4, 2: None, 1: 5})
    return path


def _expected(store_path, reward, gamma, n):
    sel = open_store(store_path).select()
    rewards = sel.steps([S.reward_column(reward)])[S.reward_column(reward)]
    episodes = [rewards[a:b].tolist() for a, b in zip(sel.offsets[:-1], sel.offsets[1:], strict=True)]
    return sel, episodes, loop_targets(episodes, gamma, n)


def test_returns_columns_in_the_store(store):
    result = run(ReturnsConfig(store, rewards=("semi-sparse", "dense"), params=ReturnParams(0.9, 3)))
    assert {(t.reward, t.up_to_date) for t in result.tasks} == {("semi-sparse", False), ("dense", False)}
    for reward in ("semi-sparse", "dense"):
        sel, _, (g, r, b, d) = _expected(store, reward, 0.9, 3)
        cols = [S.discounted_column(reward), S.nstep_column(reward), S.bootstrap_column(reward),
                S.discount_column(reward)]
        got = sel.steps(cols)
        assert got[cols[0]] == pytest.approx(g, rel=1e-12, abs=1e-12)
        np.testing.assert_array_equal(got[cols[1]], r)
        np.testing.assert_array_equal(got[cols[2]], b)
        np.testing.assert_array_equal(got[cols[3]], d)
    meta = Store.open(store).meta("lift")
    assert meta.returns["semi-sparse"]["gamma"] == 0.9 and meta.returns["semi-sparse"]["n"] == 3
    assert meta.returns["semi-sparse"]["end"] == "terminal"
    assert meta.returns["semi-sparse"]["basis"]["reward"] == meta.reward("semi-sparse")
    assert "sparse" not in meta.returns
    # the other columns are kept as they were
    part = Store.open(store).part_paths("lift")[0]
    assert {"obs.object", "action", "state", S.reward_column("dense")} <= set(pq.read_schema(part).names)


def test_unchanged_parameters_are_not_recomputed_and_new_ones_replace(store):
    run(ReturnsConfig(store, rewards=("dense",), params=ReturnParams(0.9, 3)))
    before = Store.open(store).manifest
    again = run(ReturnsConfig(store, rewards=("dense",), params=ReturnParams(0.9, 3)))
    assert [t.up_to_date for t in again.tasks] == [True]
    assert Store.open(store).manifest == before  # nothing committed
    run(ReturnsConfig(store, rewards=("dense",), params=ReturnParams(0.5, 2)))
    sel, _, (_, r, b, d) = _expected(store, "dense", 0.5, 2)
    got = sel.steps([S.nstep_column("dense"), S.bootstrap_column("dense"), S.discount_column("dense")])
    np.testing.assert_array_equal(got[S.nstep_column("dense")], r)
    np.testing.assert_array_equal(got[S.discount_column("dense")], d)
    assert Store.open(store).meta("lift").returns["dense"]["n"] == 2


def test_relabelling_makes_them_stale(store):
    run(ReturnsConfig(store, rewards=("semi-sparse",)))
    assert S.nstep_column("semi-sparse") in open_store(store).columns()
    add_rewards(store, DENSE, {0: 4}, horizon=100)  # semi-sparse relabelled with another horizon
    ds = open_store(store)
    assert S.nstep_column("semi-sparse") not in ds.columns()
    with pytest.raises(StoreError, match="are stale \\(the reward was relabelled since they were computed\\); "
                                         "run `dtdata returns"):
        ds.select().transitions("semi-sparse")
    assert [t.up_to_date for t in run(ReturnsConfig(store, rewards=("semi-sparse",))).tasks] == [False]
    ds.select().transitions("semi-sparse")  # current again


def test_transitions_view(store):
    run(ReturnsConfig(store, rewards=("semi-sparse",), params=ReturnParams(0.9, 3)))
    sel, episodes, (_, r, b, d) = _expected(store, "semi-sparse", 0.9, 3)
    arrays = sel.transitions("semi-sparse", obs_keys=("object", "robot0_eef_pos"))
    steps = sel.steps(["obs.object", "obs.robot0_eef_pos", "action"])
    obs = np.concatenate([steps["obs.object"], steps["obs.robot0_eef_pos"]], axis=1).astype(np.float32)
    sampler = TransitionSampler(arrays, seed=3)
    rows = np.arange(arrays.n_steps)
    batch = sampler.take(rows)
    np.testing.assert_array_equal(batch.obs, obs)
    np.testing.assert_array_equal(batch.action, steps["action"].astype(np.float32))
    np.testing.assert_array_equal(batch.ret, r)
    np.testing.assert_array_equal(batch.discount, d)
    # next_obs: the obs of step t+n of the same episode, zeros where the episode ends first
    first = np.repeat(sel.offsets[:-1], sel.lengths)
    for row in rows:
        if b[row] >= 0:
            np.testing.assert_array_equal(batch.next_obs[row], obs[first[row] + b[row]])
        else:
            assert not batch.next_obs[row].any() and batch.discount[row] == 0
    assert (b >= 0).any() and (b < 0).any()
    drawn = sampler.sample(32)
    assert drawn.obs.shape == (32, 13) and drawn.next_obs.shape == (32, 13) and drawn.ret.shape == (32,)


def test_transitions_without_returns_say_what_to_run(store):
    with pytest.raises(StoreError, match=r"has no n-step returns of 'dense'; run `dtdata returns .* --reward dense`"):
        open_store(store).select().transitions("dense")


def test_cli(store):
    res = runner.invoke(app, ["returns", str(store), "--reward", "dense", "--gamma", "0.8", "--n", "2", "--json"])
    assert res.exit_code == 0, res.output
    rows = json.loads(res.stdout)["tasks"]
    assert [(t["reward"], t["gamma"], t["n"], t["episodes"], t["steps"]) for t in rows] == [("dense", 0.8, 2, 4, 23)]
    sel, _, (g, _, _, _) = _expected(store, "dense", 0.8, 2)
    assert rows[0]["mean_discounted_start"] == pytest.approx(float(np.mean(g[sel.offsets[:-1]])))
    res = runner.invoke(app, ["returns", str(store), "--reward", "dense", "--gamma", "0.8", "--n", "2"])
    assert res.exit_code == 0 and "up to date" in res.stdout


def test_cli_bad_usage_writes_nothing(store):
    before = Store.open(store).manifest
    res = runner.invoke(app, ["returns", str(store), "--gamma", "2"])
    assert res.exit_code == 2 and res.stderr.strip() == "error: --gamma must be in [0, 1], got 2.0"
    res = runner.invoke(app, ["returns", str(store), "--reward", "shaped"])
    assert res.exit_code == 1
    assert "has no relabelled reward 'shaped' (relabelled: dense, sparse, semi-sparse)" in res.stderr
    assert Store.open(store).manifest == before


def test_unrelabelled_store(tmp_path):
    path = make_store(tmp_path, {"ph": [4]})
    res = runner.invoke(app, ["returns", str(path)])
    assert res.exit_code == 1
    assert res.stderr.strip() == (f"error: {path}: rewards: task 'lift' has no relabelled rewards; "
                                  f"run `dtdata relabel {path}` first")


def test_non_finite_reward_names_episode_and_field_and_writes_nothing(store):
    dense = dict(DENSE)
    dense[2] = [0.3, 0.3, float("nan"), 0.3, 0.3, 0.3, 0.3]
    add_rewards(store, dense, {0: 4})
    before = Store.open(store).manifest
    res = runner.invoke(app, ["returns", str(store), "--reward", "dense"])
    assert res.exit_code == 1
    part = Store.open(store).files("lift", ["mg"])[0].part
    assert res.stderr.strip() == (f"error: {store / part}: 2: reward.dense: reward is nan at step 2; "
                                  "returns need finite rewards")
    assert Store.open(store).manifest == before
    assert S.nstep_column("dense") not in pq.read_schema(Store.open(store).resolve(part)).names


def test_returns_and_transitions_need_no_torch_or_simulator(store):
    import subprocess
    import sys

    code = ("import sys; from dtdata.pipelines.returns import ReturnsConfig, run; from dtdata.api import open_store; "
            f"run(ReturnsConfig({str(store)!r})); open_store({str(store)!r}).select().transitions('dense'); "
            "heavy = [m for m in ('torch', 'robosuite', 'mujoco') if m in sys.modules]; "
            "assert not heavy, heavy")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
