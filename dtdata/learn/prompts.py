"""Demonstration prompts (Prompt-DT, Xu et al. 2022): a K*-step segment of another demonstration of the task,
prepended to the DT's context, so the policy is conditioned on what a demonstration did as well as on a
return target.

A prompt is the segment's states (normalised as the window's), actions and returns-to-go (scaled as the
window's), with a mask; a segment shorter than K* (a short episode) is left-padded. Segments end at a step
e uniform in [min(K*, N) - 1, N - 1] of a prompt episode, so every full-length segment is equally likely.

- training (`PromptedSampler`): each window gets a prompt from a pool episode drawn uniformly among those
  other than the window's own episode (its own only when the pool holds nothing else);
- evaluation (`prompt_for_seed`): each evaluation episode's prompt is drawn from the pool by a generator
  seeded with its env seed, so it does not depend on how the episodes were scheduled.

numpy only.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from dtdata.learn.windows import EpisodeArrays, Normalizer, Windows, WindowSampler, returns_to_go


@dataclass(frozen=True)
class PromptWindows(Windows):
    """Windows with a prompt segment each; the prompt_* fields are the model's extra inputs."""

    prompt_states: np.ndarray  # [B, P, S] float32, normalised
    prompt_actions: np.ndarray  # [B, P, A] float32
    prompt_rtg: np.ndarray  # [B, P, 1] float32, R̂ * rtg_scale of the prompt episode
    prompt_mask: np.ndarray  # [B, P] bool, True = real step


class PromptPool:
    """The episodes prompts are cut from, prepared once: normalised states, actions, scaled returns-to-go."""

    def __init__(self, data: EpisodeArrays, ids: np.ndarray, k: int, normalizer: Normalizer, rtg_scale: float) -> None:
        if k < 1:
            raise ValueError(f"prompt must be >= 1 steps, got {k}")
        if ids.shape != (data.n_episodes,):
            raise ValueError(f"prompt pool: {ids.shape[0]} ids for {data.n_episodes} episodes")
        self.k, self.ids = int(k), np.asarray(ids)
        self._offsets = data.offsets.astype(np.int64)
        self._lengths = data.lengths
        rtg = returns_to_go(data.rewards, self._offsets) * np.float32(rtg_scale)  # [T]
        self._states = _with_zero_row(normalizer.apply(data.states))  # [T+1, S]
        self._actions = _with_zero_row(data.actions.astype(np.float32))  # [T+1, A]
        self._rtg = _with_zero_row(rtg[:, None].astype(np.float32))  # [T+1, 1]
        self._pad_row = int(self._offsets[-1])

    @property
    def n_episodes(self) -> int:
        return int(self._lengths.shape[0])

    def draw_ends(self, episode: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A segment end per chosen pool episode: uniform in [min(k, N) - 1, N - 1]."""
        n = self._lengths[episode]
        first = np.minimum(self.k, n) - 1
        return first + np.floor(rng.random(episode.shape[0]) * (n - first)).astype(np.int64)

    def segments(self, episode: np.ndarray, end: np.ndarray) -> dict[str, np.ndarray]:
        """The prompt fields of segments ending at step end[b] of pool episode episode[b]."""
        local = end[:, None] + np.arange(self.k, dtype=np.int64)[None, :] - (self.k - 1)  # [B, P]
        mask = local >= 0
        rows = np.where(mask, self._offsets[episode][:, None] + local, self._pad_row)  # [B, P]
        return {"prompt_states": self._states[rows], "prompt_actions": self._actions[rows],
                "prompt_rtg": self._rtg[rows], "prompt_mask": mask}


def attach(windows: Windows, prompt: dict[str, np.ndarray]) -> PromptWindows:
    """Windows plus their prompts (row for row)."""
    return PromptWindows(**{f: getattr(windows, f) for f in Windows.__dataclass_fields__}, **prompt)


def other_episodes(own: np.ndarray, pool_ids: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A pool episode index per window, uniform among the pool episodes whose id is not the window's own."""
    n = pool_ids.shape[0]
    where = {int(e): i for i, e in enumerate(pool_ids.tolist())}
    at = np.array([where.get(int(e), -1) for e in own], np.int64)  # [B] the own episode's index, or -1
    if n == 1:
        return np.zeros(own.shape[0], np.int64)
    excluded = at >= 0
    j = np.where(excluded, rng.integers(0, n - 1, size=own.shape[0]), rng.integers(0, n, size=own.shape[0]))
    return np.where(excluded & (j >= at), j + 1, j)


class PromptedSampler:
    """A WindowSampler whose windows each carry a prompt from another episode of the pool."""

    def __init__(self, sampler: WindowSampler, episode_ids: np.ndarray, pool: PromptPool, seed: int) -> None:
        if episode_ids.shape != (sampler.data.n_episodes,):
            raise ValueError(f"{episode_ids.shape[0]} ids for {sampler.data.n_episodes} training episodes")
        self.sampler, self.pool = sampler, pool
        self._ids = np.asarray(episode_ids)
        self._rng = np.random.default_rng([seed, 1])  # apart from the window draws' generator

    def sample(self, batch_size: int) -> PromptWindows:
        episode, end = self.sampler.draw(batch_size)
        chosen = other_episodes(self._ids[episode], self.pool.ids, self._rng)
        return attach(self.sampler.windows_at(episode, end), self.pool.segments(chosen, self.pool.draw_ends(
            chosen, self._rng)))


def prompt_for_seed(pool: PromptPool, seed: int) -> dict[str, np.ndarray]:
    """The prompt of the evaluation episode played with env seed `seed`: fields of shape [1, P, ...]."""
    rng = np.random.default_rng([seed, 2])
    episode = rng.integers(0, pool.n_episodes, size=1)
    return pool.segments(episode, pool.draw_ends(episode, rng))


def _with_zero_row(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.zeros_like(x[:1])])


@dataclass(frozen=True)
class PromptSource:
    """What a trainer needs to prompt its windows: the pool's steps and ids, and the training episodes' ids."""

    arrays: EpisodeArrays
    ids: np.ndarray  # [pool episodes] int64; a training episode with the same id is never its own prompt
    train_ids: np.ndarray  # [training episodes] int64, in the order of the training arrays' episodes

    def sampler(self, base: WindowSampler, k: int, normalizer: Normalizer, rtg_scale: float,
                seed: int) -> PromptedSampler:
        return PromptedSampler(base, self.train_ids, PromptPool(self.arrays, self.ids, k, normalizer, rtg_scale),
                               seed)
