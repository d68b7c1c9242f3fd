"""The other heads and token layouts through `dtdata train` and `dtdata evaluate`, on a store relabelled
with `--no-fidelity`: each trains, evaluates, and acts at evaluation on exactly the windows the training
sampler builds from the recorded rollouts."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from dtdata.cli import app
from dtdata.io.store import Store

runner = CliRunner()
CONTEXT = 3
HORIZON = 14


def _cli(*args: str) -> dict:
    res = runner.invoke(app, [*args, "--json"])
    assert res.exit_code == 0, res.output
    return json.loads(res.stdout)


@pytest.fixture(scope="module")
def no_fidelity_store(generated_store, tmp_path_factory) -> Path:
    store = tmp_path_factory.mktemp("variants") / "store"
    shutil.copytree(generated_store, store)
    _cli("relabel", str(store), "--no-fidelity")
    return store


def test_no_fidelity_relabel_compares_no_observations(no_fidelity_store):
    store = Store.open(no_fidelity_store)
    assert set(store.task("lift")["rewards"]) == {"dense", "sparse", "semi-sparse"}
    columns = store.episodes("lift").columns
    assert "fidelity.reward_mismatch" in columns
    assert not [c for c in columns if c.startswith("fidelity.obs_err")]


@pytest.mark.parametrize(("head", "tokens"), [("gaussian", "stacked"), ("gmm", "interleaved")])
def test_head_and_tokens_train_and_evaluate(no_fidelity_store, tmp_path, head, tokens):
    import torch

    from dtdata.learn.heads import HEADS
    from dtdata.learn.model import INPUT_KEYS
    from dtdata.learn.trainer import load_policy
    from dtdata.learn.windows import EpisodeArrays, WindowSampler
    from dtdata.pipelines.train.training_data import DataSpec, load

    run_dir = tmp_path / "run"
    _cli("train", str(no_fidelity_store), "--out", str(run_dir), "--model", "dt", "--context", str(CONTEXT),
         "--head", head, "--tokens", tokens, "--steps", "10", "--batch-size", "16", "--device", "cpu",
         "--eval-episodes", "0")
    info = json.loads((run_dir / "run.json").read_text())
    assert info["resolved"]["model_config"]["head"] == head
    assert info["resolved"]["model_config"]["tokens"] == tokens
    policy, meta = load_policy(run_dir / info["checkpoint"])
    assert isinstance(policy.head, HEADS[head])  # the checkpoint rebuilds the head it was trained with

    doc = _cli("evaluate", str(run_dir), "--episodes", "2", "--horizon", str(HORIZON), "--seed", "1")
    assert doc["episodes"] == 2 and [r["seed"] for r in doc["rows"]] == [1, 2]
    saved = json.loads((run_dir / "eval.json").read_text())
    assert saved["rows"] == doc["rows"]

    rollouts = Store.open(run_dir / "rollouts")
    data = load(rollouts, DataSpec(reward=info["data"]["reward"])).arrays
    assert (data.lengths > CONTEXT).all()  # the context slides
    # the loop's return-to-go counts down from the target: carry the difference on each episode's last step
    rewards = data.rewards.astype(np.float64)
    for i in range(data.n_episodes):
        lo, hi = data.offsets[i], data.offsets[i + 1]
        rewards[hi - 1] += doc["target_return"] - rewards[lo:hi].sum()
    data = EpisodeArrays(data.states, data.actions, rewards, data.offsets)
    sampler = WindowSampler(data, CONTEXT, meta.rtg_scale, meta.normalizer, seed=0)
    episode = np.repeat(np.arange(data.n_episodes), data.lengths)
    end = np.concatenate([np.arange(n) for n in data.lengths])
    window = sampler.windows_at(episode, end)
    with torch.no_grad():
        acted = policy.act(**{k: torch.from_numpy(getattr(window, k)) for k in INPUT_KEYS}).numpy()
    assert np.abs(acted).max() <= 1.0
    np.testing.assert_allclose(data.actions, acted, atol=1e-5)
