"""Mixing sources at fixed ratios with optional PER priorities (learn/mixing.py, pipelines/train/mixing_data.py):
ratios hold in every batch, priorities give the right frequencies (χ² on many seeded draws), weights follow
the formula."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
from scipy import stats

from dtdata import schemas as S
from dtdata.api import MixPart, mix_transitions, mix_windows, open_store
from dtdata.errors import ConfigError, StoreError
from dtdata.learn import mixing as M
from dtdata.learn.transitions import TransitionArrays, TransitionSampler
from dtdata.learn.windows import EpisodeArrays, Normalizer, WindowSampler
from dtdata.pipelines.returns import ReturnsConfig
from dtdata.pipelines.returns import run as returns
from dtdata.pipelines.train.mixing_data import parse_mix, resolve
from tests.quality_helpers import add_rewards, make_store


def transitions(lengths: list[int], sign: float, seed: int = 0) -> TransitionSampler:
    """Hand-made transitions whose obs carry their own row number (times `sign`), so a row's source shows."""
    total = sum(lengths)
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    rows = np.arange(total, dtype=np.float32)
    arrays = TransitionArrays(obs=sign * (rows[:, None] + 1) * np.ones((1, 3), np.float32),
                              actions=np.zeros((total, 2), np.float32), returns=rows.astype(np.float64),
                              bootstrap=np.full(total, -1), discount=np.zeros(total), offsets=offsets)
    return TransitionSampler(arrays, seed=seed)


@pytest.mark.parametrize(("ratios", "batch", "expected"), [
    ([0.75, 0.25], 64, [48, 16]), ([0.75, 0.25], 10, [8, 2]), ([1 / 3, 1 / 3, 1 / 3], 10, [4, 3, 3]),
    ([0.5, 0.5], 1, [1, 0]), ([0.1, 0.9], 7, [1, 6]), ([1.0], 5, [5]),
])
def test_batch_counts(ratios, batch, expected):
    assert M.batch_counts(ratios, batch).tolist() == expected


def test_batch_counts_are_floor_or_ceil_and_sum_to_the_batch():
    rng = np.random.default_rng(0)
    for _ in range(200):
        r = rng.dirichlet(np.ones(rng.integers(1, 6)))
        b = int(rng.integers(1, 300))
        c = M.batch_counts(r, b)
        assert c.sum() == b
        assert np.all((c == np.floor(r * b)) | (c == np.ceil(r * b)))


def test_ratios_hold_in_every_batch():
    demos, rollouts = transitions([5, 7, 3], 1.0), transitions([4, 4], -1.0)
    sampler = M.MixedSampler([M.Source("demos", demos, 0.75), M.Source("rollouts", rollouts, 0.25)], seed=1)
    for _ in range(50):
        mb = sampler.sample(64)
        assert np.bincount(mb.source, minlength=2).tolist() == [48, 16]
        from_demos = mb.source == 0
        # every row is its source's item `index`: positive obs from demos, negative from rollouts
        np.testing.assert_array_equal(mb.batch.obs[from_demos, 0], mb.index[from_demos] + 1)
        np.testing.assert_array_equal(mb.batch.obs[~from_demos, 0], -(mb.index[~from_demos] + 1))
        assert mb.index[from_demos].max() < 15 and mb.index[~from_demos].max() < 8
        np.testing.assert_array_equal(mb.weights, 1.0)  # uniform sources weigh 1


def test_uniform_source_draws_every_step_alike():
    sampler = M.MixedSampler([M.Source("a", transitions([2, 10, 5], 1.0), 1.0)], seed=2)
    counts = np.bincount(np.concatenate([sampler.draw(500)[1] for _ in range(200)]), minlength=17)
    assert stats.chisquare(counts).pvalue > 1e-3


def test_priorities_give_per_frequencies():
    p = np.array([0.0, 1.0, 2.0, 3.0, 0.5, 8.0, 1.0, 0.25, 4.0, 2.5])
    alpha, draws = 0.7, 400
    sampler = M.MixedSampler([M.Source("demos", transitions([4, 6], 1.0), 0.5, p),
                              M.Source("agent", transitions([3], -1.0), 0.5)], alpha=alpha, beta=0.5, seed=3)
    index = np.concatenate([sampler.draw(draws)[1][:draws // 2] for _ in range(500)])  # demos' half
    counts = np.bincount(index, minlength=10)
    expected_p = p**alpha / (p**alpha).sum()
    assert counts[0] == 0  # priority 0 is never drawn
    nz = expected_p > 0
    assert stats.chisquare(counts[nz], expected_p[nz] * index.size).pvalue > 1e-3
    # the test can tell: the same draws are far from uniform and from α = 1
    assert stats.chisquare(counts[nz], np.full(nz.sum(), index.size / nz.sum())).pvalue < 1e-6
    p1 = p[nz] / p[nz].sum()
    assert stats.chisquare(counts[nz], p1 * index.size).pvalue < 1e-6
    np.testing.assert_allclose(sampler.probabilities("demos"), expected_p)


def test_importance_weights_match_the_formula():
    p = np.array([1.0, 3.0, 0.0, 0.5, 2.0, 6.0])
    alpha, beta = 0.6, 0.4
    sampler = M.MixedSampler([M.Source("a", transitions([6], 1.0), 1.0, p)], alpha=alpha, beta=beta, seed=4)
    source, index, weights = sampler.draw(256)
    n = len(p)
    probs = [pi**alpha / sum(q**alpha for q in p) for pi in p]
    w_of = [(n * pr) ** -beta if pr > 0 else None for pr in probs]
    w_max = max(w for w in w_of if w is not None)
    for i, w in zip(index.tolist(), weights.tolist(), strict=True):
        assert w == pytest.approx(w_of[i] / w_max, rel=1e-12)
    assert weights.max() <= 1.0 and 2 not in index.tolist()
    assert weights[index == 3].size and np.all(weights[index == 3] == pytest.approx(1.0))  # the rarest weighs 1


def test_episode_priorities_spread_over_their_steps():
    lengths = [2, 5, 3]
    offsets = np.concatenate([[0], np.cumsum(lengths)])
    per_step = M.step_priorities(np.array([4.0, 1.0, 0.0]), offsets)
    assert per_step.tolist() == [4.0, 4.0, 1, 1, 1, 1, 1, 0, 0, 0]
    sampler = M.MixedSampler([M.Source("a", transitions(lengths, 1.0), 1.0, per_step)], alpha=1.0, seed=5)
    index = np.concatenate([sampler.draw(1000)[1] for _ in range(100)])
    episode = np.searchsorted(offsets, index, side="right") - 1
    counts = np.bincount(episode, minlength=3)
    assert counts[2] == 0
    expected = np.array([2 * 4.0, 5 * 1.0]) / 13  # an episode ∝ its length × its priority
    assert stats.chisquare(counts[:2], expected * index.size).pvalue > 1e-3


def test_update_priorities():
    sampler = M.MixedSampler([M.Source("a", transitions([4], 1.0), 0.5, np.ones(4)),
                              M.Source("b", transitions([4], -1.0), 0.5)], alpha=1.0, seed=6)
    sampler.update_priorities("a", np.array([0, 1, 2]), np.zeros(3))
    assert set(sampler.draw(100)[1][:50].tolist()) == {3}
    with pytest.raises(ValueError, match="mix source 'b' is not prioritised"):
        sampler.update_priorities("b", np.array([0]), np.ones(1))
    with pytest.raises(ValueError, match="priorities of 'a' are all 0"):
        sampler.update_priorities(0, np.array([3]), np.zeros(1))


def test_windows_mix_like_the_window_sampler():
    rng = np.random.default_rng(7)
    data = EpisodeArrays(states=rng.normal(size=(12, 3)).astype(np.float32),
                         actions=rng.uniform(-1, 1, (12, 2)).astype(np.float32),
                         rewards=rng.normal(size=12).astype(np.float32), offsets=np.array([0, 5, 12]))
    ws = WindowSampler(data, 4, 0.1, Normalizer.from_data(data.states), seed=0)
    items = M.WindowItems(ws)
    assert items.n_items == 12
    got = items.take(np.array([0, 4, 5, 11]))
    want = ws.windows_at(np.array([0, 0, 1, 1]), np.array([0, 4, 0, 6]))
    for f in ("states", "actions", "prev_actions", "rtg", "timesteps", "mask"):
        np.testing.assert_array_equal(getattr(got, f), getattr(want, f))
    mb = M.MixedSampler([M.Source("x", items, 0.5), M.Source("y", M.WindowItems(ws), 0.5)], seed=0).sample(6)
    assert mb.batch.states.shape == (6, 4, 3) and mb.source.tolist() == [0, 0, 0, 1, 1, 1]


@pytest.mark.parametrize(("kwargs", "message"), [
    ({"ratios": (0.5, 0.4)}, "mix ratios must sum to 1"),
    ({"ratios": (1.0, 0.0)}, "mix ratio of 'b' must be > 0"),
    ({"priorities": np.array([1.0, -1.0, 1.0])}, "item 1 has -1.0"),
    ({"priorities": np.zeros(3)}, "are all 0"),
    ({"priorities": np.ones(2)}, "must have one value per item \\(3\\)"),
    ({"beta": 1.5}, "beta must be in \\[0, 1\\]"),
])
def test_bad_mixes(kwargs, message):
    ra, rb = kwargs.get("ratios", (0.5, 0.5))
    with pytest.raises(ValueError, match=message):
        M.MixedSampler([M.Source("a", transitions([3], 1.0), ra, kwargs.get("priorities")),
                        M.Source("b", transitions([3], 1.0), rb)], beta=kwargs.get("beta", 0.4))


# --- stores -----------------------------------------------------------------------------------------------


@pytest.mark.parametrize(("text", "expected"), [
    ("demos:0.75,run/rollouts:0.25", [("demos", 0.75), ("run/rollouts", 0.25)]),
    ("ph:0.5, mg:0.5", [("ph", 0.5), ("mg", 0.5)]), ("demos:1", [("demos", 1.0)]),
])
def test_parse_mix(text, expected):
    assert parse_mix(text) == expected


@pytest.mark.parametrize(("text", "message"), [
    ("demos:0.75,run:0.2", "ratios must sum to 1, got 0.95"), ("demos", "must look like NAME:RATIO"),
    ("demos:x,b:1", "got 'demos:x'"), ("demos:0,b:1", "with a ratio > 0"), ("a:0.5,a:0.5", "names a source twice"),
    (":1", "must look like NAME:RATIO"),
])
def test_parse_mix_errors(text, message):
    with pytest.raises(ConfigError, match=message) as err:
        parse_mix(text)
    assert err.value.field == "--mix"


@pytest.fixture
def stores(tmp_path):
    demos = make_store(tmp_path / "d", {"ph": [6, 5], "mg": [7, 5]})
    add_rewards(demos, {0: 1.0, 1: 2.0, 2: 0.5, 3: 0.25}, {0: 4, 1: 5})
    returns(ReturnsConfig(demos, rewards=("semi-sparse",)))
    run = tmp_path / "run"
    shutil.move(make_store(tmp_path / "r", {"mg": [4, 3, 6]}), run / "rollouts")
    add_rewards(run / "rollouts", {}, {})
    returns(ReturnsConfig(run / "rollouts", rewards=("semi-sparse",)))
    return demos, run


def test_resolve_sources(stores):
    demos_path, run = stores
    demos = open_store(demos_path).select()
    assert resolve("demos", demos) is demos
    assert resolve("ph", demos).episode_ids.tolist() == [0, 1]
    assert resolve("train", demos).episode_ids.tolist() == [0, 2]  # a filter key of the demos' store
    rollouts = resolve(str(run), demos)  # a run folder: its rollouts store
    assert rollouts.store.path == run / "rollouts" and len(rollouts) == 3
    assert len(resolve(f"{run / 'rollouts'}#train", demos)) == 2
    with pytest.raises(ConfigError, match="source 'nope' is not demos, a store or run folder"):
        resolve("nope", demos)


def test_mixed_transitions_from_stores(stores):
    demos_path, run = stores
    demos = open_store(demos_path).select(sources="ph")
    rollouts = open_store(run / "rollouts").select()
    sampler = mix_transitions([MixPart("demos", demos, 0.25), MixPart("rollouts", rollouts, 0.75)],
                              priority="length", alpha=1.0, beta=1.0, seed=0)
    mine = demos.transitions("semi-sparse")
    theirs = rollouts.transitions("semi-sparse")
    for _ in range(10):
        mb = sampler.sample(32)
        assert np.bincount(mb.source).tolist() == [8, 24]
        d = mb.source == 0
        np.testing.assert_array_equal(mb.batch.obs[d], mine.obs[mb.index[d]])
        np.testing.assert_array_equal(mb.batch.ret[~d], theirs.returns[mb.index[~d]])
    # priority = episode length, α = β = 1: w = (N·P)^-1 / max, P ∝ length per step
    lengths = np.repeat(rollouts.lengths, rollouts.lengths).astype(float)
    probs = lengths / lengths.sum()
    w = (13 * probs) ** -1.0 / (13 * probs.min()) ** -1.0
    np.testing.assert_allclose(mb.weights[~d], w[mb.index[~d]], rtol=1e-12)


def test_mixed_windows_from_stores(stores):
    demos_path, run = stores
    demos = open_store(demos_path).select()
    rollouts = open_store(run / "rollouts").select()
    sampler, normalizer, scale = mix_windows([MixPart("demos", demos, 0.5), MixPart("rollouts", rollouts, 0.5)],
                                             context=3, reward="dense", seed=0)
    all_dense = np.concatenate([demos.steps(["reward.dense"])["reward.dense"],
                                rollouts.steps(["reward.dense"])["reward.dense"]])
    assert scale == pytest.approx(1 / max(7 * 0.5, 1.0, 6 * 1.0, 5 * 2.0))  # the largest return: episode 1
    assert all_dense.size == 36 and normalizer.mean.shape == (19,)
    mb = sampler.sample(8)
    assert mb.batch.states.shape == (8, 3, 19) and np.bincount(mb.source).tolist() == [4, 4]


def test_store_priority_errors(stores):
    demos_path, _ = stores
    demos = open_store(demos_path).select()
    with pytest.raises(ConfigError, match="no episodes or steps column 'nope'"):
        mix_transitions([MixPart("demos", demos, 1.0)], priority="nope")
    with pytest.raises(StoreError, match=r"d/store/lift: 1: reward.dense: priority -2.0 is not a finite number"):
        add_rewards(demos_path, {0: 1.0, 1: [1.0, 1.0, -2.0, 1.0, 1.0]}, {})
        returns(ReturnsConfig(demos_path, rewards=("semi-sparse",)))
        mix_transitions([MixPart("demos", open_store(demos_path).select(), 1.0)], priority=S.reward_column("dense"))
