"""The training loop on a small learnable dataset: loss goes down, runs repeat exactly, files reload."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest
import torch

from dtdata.learn.model import INPUT_KEYS, ModelConfig
from dtdata.learn.trainer import TrainConfig, load_policy, train
from dtdata.learn.windows import EpisodeArrays, Normalizer, WindowSampler, to_torch

S, A, K = 6, 2, 4
RTG_SCALE = 0.1


@pytest.fixture(scope="module")
def data() -> EpisodeArrays:
    """Actions are a fixed smooth function of the state, so a small model can learn them in a few steps."""
    rng = np.random.default_rng(0)
    lengths = rng.integers(5, 40, size=20)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    states = rng.normal(size=(int(offsets[-1]), S)).astype(np.float32)
    actions = np.tanh(states[:, :3] @ rng.normal(size=(3, A))).astype(np.float32)
    rewards = rng.random(int(offsets[-1])).astype(np.float32)
    return EpisodeArrays(states, actions, rewards, offsets)


MODEL = ModelConfig(S, A, K, d_model=32, n_layer=2, n_head=4, d_ff=64, head="deterministic")
TRAIN = TrainConfig(steps=30, batch_size=32, lr=3e-3, warmup_steps=5, log_every=10, seed=1, device="cpu")


@pytest.fixture(scope="module")
def runs(data: EpisodeArrays, tmp_path_factory: pytest.TempPathFactory) -> list:
    calls: list[tuple[int, float]] = []
    first = train(
        MODEL,
        TRAIN,
        data,
        RTG_SCALE,
        tmp_path_factory.mktemp("a"),
        progress=lambda s, x: calls.append((s, x)),
    )
    second = train(MODEL, TRAIN, data, RTG_SCALE, tmp_path_factory.mktemp("b"))
    return [first, second, calls]


def losses(path: Path) -> np.ndarray:
    return pq.read_table(path).column("loss").to_numpy()


def test_loss_decreases(runs: list) -> None:
    loss = losses(runs[0].metrics_path)
    assert loss[-5:].mean() < 0.5 * loss[:5].mean()


def test_two_runs_are_identical(runs: list) -> None:
    np.testing.assert_array_equal(losses(runs[0].metrics_path), losses(runs[1].metrics_path))
    a, b = runs[0].policy.state_dict(), runs[1].policy.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_other_seed_differs(data: EpisodeArrays, runs: list, tmp_path: Path) -> None:
    other = train(MODEL, replace(TRAIN, steps=3, seed=2), data, RTG_SCALE, tmp_path)
    assert not np.array_equal(losses(other.metrics_path), losses(runs[0].metrics_path)[:3])


def test_files_and_progress(runs: list) -> None:
    result, _, calls = runs
    assert result.checkpoint_path.is_file() and result.metrics_path.is_file()
    assert sorted(p.name for p in result.checkpoint_path.parent.iterdir()) == [
        "checkpoint.pt",
        "metrics.parquet",
    ]
    table = pq.read_table(result.metrics_path)
    assert table.column_names == ["step", "loss", "lr", "elapsed_s"]
    assert table.column("step").to_pylist() == list(range(1, 31))
    lr = table.column("lr").to_numpy()
    np.testing.assert_allclose(lr[:6], [6e-4, 1.2e-3, 1.8e-3, 2.4e-3, 3e-3, 3e-3])  # warm-up, then constant
    assert np.all(np.diff(table.column("elapsed_s").to_numpy()) >= 0)
    assert [s for s, _ in calls] == [10, 20, 30]
    assert calls[-1][1] == pytest.approx(losses(result.metrics_path)[20:].mean())


def test_load_policy_gives_identical_actions(data: EpisodeArrays, runs: list) -> None:
    result = runs[0]
    policy, meta = load_policy(result.checkpoint_path)
    assert meta.model_config == MODEL
    assert meta.rtg_scale == RTG_SCALE
    assert meta.train_config["steps"] == 30
    norm = Normalizer.from_data(data.states)
    np.testing.assert_array_equal(meta.normalizer.mean, norm.mean)
    returns = np.add.reduceat(data.rewards.astype(np.float64), data.offsets[:-1])
    assert meta.target_return["p95"] == pytest.approx(np.percentile(returns, 95))
    assert meta.target_return["max"] == pytest.approx(returns.max())
    batch = to_torch(WindowSampler(data, K, RTG_SCALE, meta.normalizer, seed=5).sample(64))
    x = {k: batch[k] for k in INPUT_KEYS}
    torch.testing.assert_close(policy.act(**x), result.policy.act(**x), rtol=0, atol=0)


def test_train_leaves_global_torch_state_alone(data: EpisodeArrays, tmp_path: Path) -> None:
    torch.manual_seed(123)
    rng_before = torch.get_rng_state()
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    train(MODEL, replace(TRAIN, steps=2), data, RTG_SCALE, tmp_path)
    assert torch.equal(torch.get_rng_state(), rng_before)
    assert torch.are_deterministic_algorithms_enabled() == deterministic_before


def test_train_rejects_mismatched_dims(data: EpisodeArrays, tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="state_dim 6"):
        train(replace(MODEL, state_dim=7), TRAIN, data, RTG_SCALE, tmp_path)


@pytest.mark.parametrize(
    "field, value, message",
    [
        ("steps", 0, "steps must be a positive integer"),
        ("lr", -1.0, "lr must be > 0"),
        ("warmup_steps", -1, "warmup_steps must be an integer >= 0"),
        ("grad_clip", 0.0, "grad_clip must be > 0"),
        ("weight_decay", float("nan"), "weight_decay must be >= 0"),
        ("device", "toaster", "device must be"),
    ],
)
def test_train_config_validation(field: str, value: object, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        TrainConfig(**{"steps": 10, field: value})
