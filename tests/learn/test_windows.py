"""Window sampler, returns-to-go, normalisation and the evaluation-time context, against slow obvious code."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from dtdata.learn.windows import (
    EpisodeArrays,
    Normalizer,
    RolloutContext,
    WindowSampler,
    episode_returns,
    make_dataloader,
    returns_to_go,
)

K = 6
RTG_SCALE = 0.5


def random_data(seed: int = 0, n: int = 12, state_dim: int = 5, act_dim: int = 3) -> EpisodeArrays:
    rng = np.random.default_rng(seed)
    lengths = np.concatenate([[1, 2, K - 1, K, K + 1], rng.integers(1, 30, size=n - 5)])  # short ones too
    offsets = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
    total = int(offsets[-1])
    return EpisodeArrays(
        states=rng.normal(3.0, 2.0, size=(total, state_dim)).astype(np.float32),
        actions=rng.uniform(-1, 1, size=(total, act_dim)).astype(np.float32),
        rewards=rng.uniform(0, 2, size=total).astype(np.float32),
        offsets=offsets,
    )


def reference_window(data: EpisodeArrays, norm: Normalizer, rtg: np.ndarray, episode: int, end: int) -> dict:
    """One window the obvious way: a Python loop over its K positions."""
    start = data.offsets[episode]
    S, A = data.states.shape[1], data.actions.shape[1]
    out = {
        "states": np.zeros((K, S), np.float32),
        "actions": np.zeros((K, A), np.float32),
        "prev_actions": np.zeros((K, A), np.float32),
        "rtg": np.zeros((K, 1), np.float32),
        "timesteps": np.zeros(K, np.int64),
        "mask": np.zeros(K, bool),
    }
    for j in range(K):
        t = end - (K - 1) + j
        if t < 0:
            continue
        out["states"][j] = norm.apply(data.states[start + t])
        out["actions"][j] = data.actions[start + t]
        if t > 0:
            out["prev_actions"][j] = data.actions[start + t - 1]
        out["rtg"][j, 0] = rtg[start + t] * np.float32(RTG_SCALE)
        out["timesteps"][j] = t
        out["mask"][j] = True
    return out


def reference_rtg(rewards: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    out = np.zeros_like(rewards, dtype=np.float64)
    for i in range(len(offsets) - 1):
        total = 0.0
        for t in range(offsets[i + 1] - 1, offsets[i] - 1, -1):
            total += float(rewards[t])
            out[t] = total
    return out


def test_windows_equal_per_item_reference() -> None:
    data = random_data()
    norm = Normalizer.from_data(data.states)
    sampler = WindowSampler(data, K, RTG_SCALE, norm, seed=7)
    episode, end = sampler.draw(400)
    w = sampler.windows_at(episode, end)
    rtg = returns_to_go(data.rewards, data.offsets)
    for b in range(len(episode)):
        ref = reference_window(data, norm, rtg, int(episode[b]), int(end[b]))
        for name, value in ref.items():
            got = getattr(w, name)[b]
            assert got.dtype == value.dtype, name
            np.testing.assert_array_equal(got, value, err_msg=f"{name} of window {b}")
    assert (end < data.lengths[episode]).all() and (end >= 0).all()


def test_sample_is_draw_then_windows_and_seeded() -> None:
    data = random_data()
    norm = Normalizer.from_data(data.states)
    a, b, c = (WindowSampler(data, K, RTG_SCALE, norm, seed=s) for s in (3, 3, 4))
    wa = a.sample(64)
    wb = b.windows_at(*b.draw(64))
    np.testing.assert_array_equal(wa.states, wb.states)
    np.testing.assert_array_equal(wa.rtg, wb.rtg)
    assert not np.array_equal(wa.states, c.sample(64).states)


def test_episodes_drawn_in_proportion_to_length_and_end_uniform() -> None:
    data = random_data(n=8)
    sampler = WindowSampler(data, K, RTG_SCALE, Normalizer.from_data(data.states), seed=0)
    n = 200_000
    episode, end = sampler.draw(n)
    freq = np.bincount(episode, minlength=data.n_episodes) / n
    expected = data.lengths / data.lengths.sum()
    np.testing.assert_allclose(freq, expected, atol=0.01)
    longest = int(np.argmax(data.lengths))
    ends = np.bincount(end[episode == longest], minlength=data.lengths[longest])
    assert len(ends) == data.lengths[longest]
    assert ends.min() > 0.7 * ends.mean() and ends.max() < 1.3 * ends.mean()


def test_returns_to_go_hand_case() -> None:
    rewards = np.array([1, 2, 3, 4, 5, 6], np.float32)
    offsets = np.array([0, 3, 4, 6])
    np.testing.assert_array_equal(returns_to_go(rewards, offsets), [6, 5, 3, 4, 11, 6])
    np.testing.assert_array_equal(episode_returns(rewards, offsets), [6, 4, 11])


def test_returns_to_go_matches_loop() -> None:
    data = random_data(seed=1, n=30)
    got = returns_to_go(data.rewards, data.offsets)
    assert got.dtype == np.float32
    np.testing.assert_allclose(got, reference_rtg(data.rewards, data.offsets), rtol=1e-6)


def test_prev_actions_zero_at_episode_start_and_padding_zero() -> None:
    data = random_data()
    sampler = WindowSampler(data, K, RTG_SCALE, Normalizer.from_data(data.states), seed=1)
    w = sampler.sample(2000)
    first = w.mask & (w.timesteps == 0)
    assert first.any() and (~w.mask).any()
    assert (w.prev_actions[first] == 0).all()
    inside = w.mask[:, 1:] & (w.timesteps[:, 1:] > 0)  # [B, K-1], a_{t-1} is in the window too
    assert inside.any()
    np.testing.assert_array_equal(w.prev_actions[:, 1:][inside], w.actions[:, :-1][inside])
    pad = ~w.mask
    for x in (w.states, w.actions, w.prev_actions, w.rtg):
        assert (x[pad] == 0).all()
    assert (w.timesteps[pad] == 0).all()
    assert w.mask[:, -1].all()  # the current step is always real


@pytest.mark.parametrize(
    "offsets, message",
    [
        ([0, 3, 3, 10], "strictly increasing"),
        ([1, 5, 10], "start at 0"),
        ([0, 5, 9], "end at 10"),
        ([0], "at least one"),
    ],
)
def test_episode_arrays_validate_offsets(offsets: list[int], message: str) -> None:
    with pytest.raises(ValueError, match=message):
        EpisodeArrays(
            np.zeros((10, 2), np.float32),
            np.zeros((10, 1), np.float32),
            np.zeros(10, np.float32),
            np.array(offsets, np.int64),
        )


def test_episode_arrays_validate_rows() -> None:
    with pytest.raises(ValueError, match="same number of rows"):
        EpisodeArrays(
            np.zeros((10, 2), np.float32),
            np.zeros((9, 1), np.float32),
            np.zeros(10, np.float32),
            np.array([0, 10]),
        )


def test_normalizer_round_trip_and_constant_dims() -> None:
    states = np.random.default_rng(0).normal(2, 3, size=(500, 3)).astype(np.float32)
    states[:, 1] = 4.0  # constant dimension
    norm = Normalizer.from_data(states)
    assert norm.std[1] == 1.0
    z = norm.apply(states)
    np.testing.assert_allclose(z[:, [0, 2]].mean(0), 0, atol=1e-5)
    np.testing.assert_allclose(z[:, [0, 2]].std(0), 1, atol=1e-4)
    back = Normalizer.from_dict(norm.to_dict())
    np.testing.assert_array_equal(back.mean, norm.mean)
    np.testing.assert_array_equal(back.std, norm.std)


def test_rollout_context_builds_the_training_windows() -> None:
    """Envs side by side, each replaying an episode of its own: every window equals the training sampler's,
    while the window fills, once it is full and slides (episodes of 2K+ steps), and after an env whose episode
    ended starts the next one (reset clears what the last episode left)."""
    data = random_data(seed=2, n=16)
    norm = Normalizer.from_data(data.states)
    sampler = WindowSampler(data, K, RTG_SCALE, norm, seed=0)
    long = np.flatnonzero(data.lengths > 2 * K)
    assert len(long) >= 3
    queues = [[5, int(long[0])], [int(long[1])], [6, int(long[2])]]  # env -> the episodes it plays in turn
    returns = episode_returns(data.rewards, data.offsets)
    ctx = RolloutContext(len(queues), K, data.actions.shape[1], norm, RTG_SCALE)
    playing = np.array([q.pop(0) for q in queues])  # the episode each env plays
    step = np.zeros(len(queues), np.int64)
    ctx.reset(np.arange(len(queues)), returns[playing])
    slid = checked = 0
    while (playing >= 0).any():
        live = playing >= 0
        rows = np.where(live, data.offsets[np.maximum(playing, 0)] + step, 0)
        online = ctx.observe(np.where(live[:, None], data.states[rows], 0.0))
        idx = np.flatnonzero(live)
        offline = sampler.windows_at(playing[idx], step[idx])
        for name in ("states", "prev_actions", "timesteps", "mask"):
            np.testing.assert_array_equal(getattr(online, name)[idx], getattr(offline, name), err_msg=name)
        np.testing.assert_allclose(online.rtg[idx], offline.rtg, rtol=1e-5, atol=1e-5)
        slid += int((step[idx] >= K).sum())  # windows that evicted a step
        checked += len(idx)
        ctx.record(np.where(live[:, None], data.actions[rows], 0.0), np.where(live, data.rewards[rows], 0.0))
        step[live] += 1
        for i in idx:
            if step[i] == data.lengths[playing[i]]:  # this env's episode is over: the next one, or none
                playing[i], step[i] = (queues[i].pop(0), 0) if queues[i] else (-1, 0)
                if playing[i] >= 0:
                    ctx.reset(np.array([i]), returns[playing[i]])
    assert slid > 3 * K and checked == int(data.lengths[[5, 6, *long[:3]]].sum())


def test_make_dataloader_yields_tensors() -> None:
    data = random_data()
    sampler = WindowSampler(data, K, RTG_SCALE, Normalizer.from_data(data.states), seed=0)
    batches = list(make_dataloader(sampler, 8, steps=3))
    assert len(batches) == 3
    b = batches[0]
    assert b["states"].shape == (8, K, 5) and b["states"].dtype == torch.float32
    assert b["rtg"].shape == (8, K, 1)
    assert b["timesteps"].dtype == torch.int64 and b["mask"].dtype == torch.bool
