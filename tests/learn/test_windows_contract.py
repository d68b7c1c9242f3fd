"""The window code's contract beyond the values: dtypes a policy relies on, the exact errors a bad input gets,
and the sampler's draw frequencies (episode ∝ length, the end step uniform inside it)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dtdata.learn.windows import (
    MIN_STD,
    EpisodeArrays,
    Normalizer,
    RolloutContext,
    WindowSampler,
    episode_returns,
    make_dataloader,
    returns_to_go,
    to_torch,
)

DTYPES = {"states": np.float32, "actions": np.float32, "prev_actions": np.float32, "rtg": np.float32,
          "timesteps": np.int64, "mask": np.bool_}


def arrays(lengths=(3, 1, 4), state_dim=2, act_dim=2) -> EpisodeArrays:
    total = sum(lengths)
    rng = np.random.default_rng(0)
    return EpisodeArrays(rng.normal(size=(total, state_dim)).astype(np.float32),
                         rng.uniform(-1, 1, size=(total, act_dim)).astype(np.float32),
                         np.arange(total, dtype=np.float32), np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64))


def test_bad_arrays_get_exact_errors():
    good = arrays()
    s, a, r, o = good.states, good.actions, good.rewards, good.offsets
    cases = [
        ((s[:, 0], a, r, o), "EpisodeArrays wants states [T, S], actions [T, A], rewards [T], offsets [n+1]; "
                             "got shapes (8,), (8, 2), (8,), (4,)"),
        ((s, a, r[:, None], o), "EpisodeArrays wants states [T, S], actions [T, A], rewards [T], offsets [n+1]; "
                                "got shapes (8, 2), (8, 2), (8, 1), (4,)"),
        ((s, a[:-1], r, o), "states, actions and rewards must have the same number of rows; got 8, 7, 8"),
        ((s, a, r[:-1], o), "states, actions and rewards must have the same number of rows; got 8, 8, 7"),
        ((s, a, r, o[:1]), "offsets must describe at least one episode; got 1 offsets"),
        ((s, a, r, o.astype(np.float64)), "offsets must be integers; got dtype float64"),
        ((s, a, r, o + 1), "offsets must start at 0 and end at 8 (the row count); got 1 .. 9"),
        ((s, a, r, np.array([0, 3, 8], np.int64) - np.array([0, 0, 1])), "offsets must start at 0 and end at 8"),
        ((s, a, r, np.array([0, 3, 3, 8])), "offsets must be strictly increasing (no empty episodes); episode 1 is empty"),
        ((s, a, r, np.array([0, 5, 3, 8])), "offsets must be strictly increasing (no empty episodes); episode 1 is empty"),
        ((s, a, r, np.array([0, 1, 1, 8])), "offsets must be strictly increasing (no empty episodes); episode 1 is empty"),
    ]
    for args, message in cases:
        with pytest.raises(ValueError) as info:
            EpisodeArrays(*args)
        assert str(info.value).startswith(message), (str(info.value), message)
    assert arrays((1,)).n_episodes == 1 and arrays().lengths.tolist() == [3, 1, 4]
    assert arrays().lengths.dtype == np.int64


def test_sums_and_their_dtypes():
    data = arrays()
    rtg = returns_to_go(data.rewards, data.offsets)
    assert rtg.dtype == np.float32 and rtg.tolist() == [3, 3, 2, 3, 22, 18, 13, 7]
    ret = episode_returns(data.rewards, data.offsets)
    assert ret.dtype == np.float64 and ret.tolist() == [3.0, 3.0, 22.0]


def test_normaliser_dtypes_and_constant_dimensions():
    states = np.stack([np.array([1.0, 5.0, 0.0]), np.array([3.0, 5.0, 2 * MIN_STD])]).astype(np.float64)
    norm = Normalizer.from_data(states)
    assert norm.mean.dtype == np.float32 and norm.std.dtype == np.float32
    np.testing.assert_allclose(norm.mean, [2.0, 5.0, MIN_STD], rtol=1e-6)
    assert norm.std[0] == 1.0 and norm.std[1] == 1.0  # std 1 by chance, and a constant dimension: 1
    assert norm.std[2] == pytest.approx(MIN_STD, rel=1e-5)  # std exactly MIN_STD is kept, not replaced
    z = norm.apply(np.array([[3.0, 6.0, MIN_STD]]))
    assert z.dtype == np.float32
    np.testing.assert_allclose(z, [[1.0, 1.0, 0.0]], atol=1e-6)
    back = Normalizer.from_dict({"mean": [1, 2], "std": [3, 4]})
    assert back.mean.dtype == np.float32 and back.std.dtype == np.float32
    assert back.mean.tolist() == [1.0, 2.0] and back.std.tolist() == [3.0, 4.0]


def test_windows_have_the_dtypes_a_policy_takes():
    data = arrays()
    norm = Normalizer.from_data(data.states)
    sampler = WindowSampler(data, 3, 0.5, norm, seed=0)
    window = sampler.sample(5)
    ctx = RolloutContext(2, 3, 2, norm, 0.5)
    ctx.reset(np.arange(2), 10.0)
    online = ctx.observe(data.states[:2])
    for name, dtype in DTYPES.items():
        assert getattr(window, name).dtype == dtype, name
        assert getattr(online, name).dtype == dtype, name
    assert online.rtg[:, -1, 0].tolist() == [5.0, 5.0]  # 10 * the rtg scale
    ctx.record(np.ones((2, 2), np.float32), np.array([4.0, 0.0]))
    again = ctx.observe(data.states[2:4])
    assert again.rtg[:, -1, 0].tolist() == [3.0, 5.0] and again.timesteps[:, -1].tolist() == [1, 1]
    assert again.prev_actions[:, -1].tolist() == [[1.0, 1.0], [1.0, 1.0]]
    batch = to_torch(window)
    assert set(batch) == set(DTYPES) and batch["states"].dtype == torch.float32 and batch["mask"].dtype == torch.bool
    assert batch["timesteps"].dtype == torch.int64 and batch["states"].shape == (5, 3, 2)
    loader = list(make_dataloader(sampler, 4, steps=2))
    assert len(loader) == 2 and all(b["states"].shape == (4, 3, 2) for b in loader)


def test_sampler_arguments_are_checked():
    data, norm = arrays(), Normalizer.from_data(arrays().states)
    with pytest.raises(ValueError, match=r"^context must be >= 1, got 0$"):
        WindowSampler(data, 0, 1.0, norm, seed=0)
    with pytest.raises(ValueError, match=r"^rtg_scale must be > 0, got 0.0$"):
        WindowSampler(data, 2, 0.0, norm, seed=0)
    assert WindowSampler(data, 1, 1e-9, norm, seed=0).sample(1).states.shape == (1, 1, 2)


def test_draws_are_steps_uniform_over_all_data():
    """Episode drawn ∝ its length, the end step uniform inside it: every global step about equally often."""
    data = arrays((1, 3, 6))
    sampler = WindowSampler(data, 2, 1.0, Normalizer.from_data(data.states), seed=1)
    episode, end = sampler.draw(50_000)
    assert episode.dtype == np.int64 and end.dtype == np.int64
    assert (end >= 0).all() and (end < data.lengths[episode]).all()
    counts = np.bincount(data.offsets[episode] + end, minlength=10)  # how often each global step was drawn
    expected = 50_000 / 10
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    assert chi2 < 27.9  # the chi-square(9) 0.999 quantile
    assert np.bincount(episode).tolist() == pytest.approx([5000, 15000, 30000], rel=0.05)
    same = WindowSampler(data, 2, 1.0, Normalizer.from_data(data.states), seed=1).draw(50_000)
    assert (same[0] == episode).all() and (same[1] == end).all()  # the seed fixes the draws
