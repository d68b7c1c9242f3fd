"""Training windows: episode arrays, returns-to-go, state normalisation, the vectorised window sampler, the
evaluation-time context that builds the very same windows online, and a torch adaptor.

numpy only at import; torch is imported inside `to_torch` and `make_dataloader`.

Window semantics (shared by `WindowSampler` and `RolloutContext`): a window ends at the current step e and
holds steps e-K+1..e; steps before the episode start are left padding (all fields zero, mask False). During
training e is uniform over all steps of all episodes, which is the same as drawing an episode with probability
proportional to its length and then e uniformly inside it; at evaluation e is the step being acted on.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass, fields
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    import torch

# Dimensions whose training std is below this are treated as constant: they are centred, not scaled, so that
# a tiny deviation at evaluation time cannot blow up to a huge normalised value.
MIN_STD = 1e-6


@dataclass(frozen=True)
class EpisodeArrays:
    """Concatenated steps of a set of episodes; episode i is rows offsets[i]:offsets[i+1]."""

    states: np.ndarray  # [T_total, state_dim] float32
    actions: np.ndarray  # [T_total, act_dim] float32, in [-1, 1]
    rewards: np.ndarray  # [T_total] float32
    offsets: np.ndarray  # [n_episodes + 1] int64

    def __post_init__(self) -> None:
        s, a, r, o = self.states, self.actions, self.rewards, self.offsets
        if s.ndim != 2 or a.ndim != 2 or r.ndim != 1 or o.ndim != 1:
            raise ValueError(
                f"EpisodeArrays wants states [T, S], actions [T, A], rewards [T], offsets [n+1]; "
                f"got shapes {s.shape}, {a.shape}, {r.shape}, {o.shape}"
            )
        total = s.shape[0]
        if a.shape[0] != total or r.shape[0] != total:
            raise ValueError(
                f"states, actions and rewards must have the same number of rows; got {total}, {a.shape[0]}, {r.shape[0]}"
            )
        if o.shape[0] < 2:
            raise ValueError(f"offsets must describe at least one episode; got {o.shape[0]} offsets")
        if not np.issubdtype(o.dtype, np.integer):
            raise ValueError(f"offsets must be integers; got dtype {o.dtype}")
        if o[0] != 0 or o[-1] != total:
            raise ValueError(
                f"offsets must start at 0 and end at {total} (the row count); got {o[0]} .. {o[-1]}"
            )
        if np.any(np.diff(o) <= 0):
            bad = int(np.flatnonzero(np.diff(o) <= 0)[0])
            raise ValueError(
                f"offsets must be strictly increasing (no empty episodes); episode {bad} is empty"
            )

    @property
    def n_episodes(self) -> int:
        return int(self.offsets.shape[0] - 1)

    @property
    def lengths(self) -> np.ndarray:  # [n_episodes] int64
        return np.diff(self.offsets).astype(np.int64)


def returns_to_go(rewards: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """R̂_t = sum of r_t' for t' >= t within t's episode. rewards [T] -> [T] float32.

    One float64 cumulative sum: R̂_t = C[end of episode] - C[t - 1], with C the running total.
    """
    c = np.cumsum(rewards, dtype=np.float64)  # [T]
    lengths = np.diff(offsets)  # [n]
    episode_total = np.repeat(c[offsets[1:] - 1], lengths)  # [T] running total at each episode's last step
    before = np.concatenate([[0.0], c[:-1]])  # [T] running total just before step t
    return (episode_total - before).astype(np.float32)


def episode_returns(rewards: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Sum of rewards per episode: rewards [T] -> [n_episodes] float64."""
    return np.add.reduceat(rewards.astype(np.float64), offsets[:-1])


@dataclass(frozen=True)
class Normalizer:
    """Per-dimension state standardisation with the training data's mean and std."""

    mean: np.ndarray  # [state_dim] float32
    std: np.ndarray  # [state_dim] float32, > 0

    @classmethod
    def from_data(cls, states: np.ndarray) -> Normalizer:
        mean = states.mean(axis=0, dtype=np.float64)  # [S]
        std = states.std(axis=0, dtype=np.float64)  # [S]
        std = np.where(std < MIN_STD, 1.0, std)
        return cls(mean.astype(np.float32), std.astype(np.float32))

    def apply(self, x: np.ndarray) -> np.ndarray:
        """x [..., state_dim] -> normalised float32, same shape."""
        return ((x - self.mean) / self.std).astype(np.float32)

    def to_dict(self) -> dict[str, list[float]]:
        # Plain lists: loadable with torch.load(weights_only=True) and writable as JSON. float32 -> float is exact.
        return {"mean": self.mean.tolist(), "std": self.std.tolist()}

    @classmethod
    def from_dict(cls, d: dict[str, Any]) -> Normalizer:
        return cls(np.asarray(d["mean"], dtype=np.float32), np.asarray(d["std"], dtype=np.float32))


@dataclass(frozen=True)
class Windows:
    """A batch of K-step windows; position K-1 is the current step."""

    states: np.ndarray  # [B, K, S] float32, normalised
    actions: np.ndarray  # [B, K, A] float32, the targets a_t (zeros at evaluation)
    prev_actions: np.ndarray  # [B, K, A] float32, a_{t-1}, zero at an episode's first step
    rtg: np.ndarray  # [B, K, 1] float32, R̂_t * rtg_scale
    timesteps: np.ndarray  # [B, K] int64, step within the episode
    mask: np.ndarray  # [B, K] bool, True = real step


class WindowSampler:
    """Draws training windows from EpisodeArrays with numpy fancy indexing (no per-window Python code)."""

    def __init__(
        self, data: EpisodeArrays, context: int, rtg_scale: float, normalizer: Normalizer, seed: int
    ) -> None:
        if context < 1:
            raise ValueError(f"context must be >= 1, got {context}")
        if not rtg_scale > 0:
            raise ValueError(f"rtg_scale must be > 0, got {rtg_scale}")
        self.data = data
        self.context = context
        self.rtg_scale = float(rtg_scale)
        self.normalizer = normalizer
        self._rng = np.random.default_rng(seed)
        self._offsets = data.offsets.astype(np.int64)
        total = data.states.shape[0]
        # Per-step tables with one extra zero row at index `total`: padded positions gather from it.
        starts = np.zeros(total, dtype=bool)
        starts[self._offsets[:-1]] = True
        prev = np.concatenate([np.zeros_like(data.actions[:1]), data.actions[:-1]])  # [T, A]
        prev[starts] = 0.0
        rtg = returns_to_go(data.rewards, self._offsets) * np.float32(rtg_scale)  # [T]
        self._states = _with_zero_row(normalizer.apply(data.states))  # [T+1, S]
        self._actions = _with_zero_row(data.actions.astype(np.float32))  # [T+1, A]
        self._prev = _with_zero_row(prev.astype(np.float32))  # [T+1, A]
        self._rtg = _with_zero_row(rtg[:, None])  # [T+1, 1]
        self._pad_row = total

    def draw(self, batch_size: int) -> tuple[np.ndarray, np.ndarray]:
        """(episode [B], end [B]) int64: a uniform step over all data, i.e. episode ∝ length, end uniform in it."""
        g = self._rng.integers(0, self._pad_row, size=batch_size)  # [B] global step
        episode = np.searchsorted(self._offsets, g, side="right") - 1  # [B]
        return episode.astype(np.int64), (g - self._offsets[episode]).astype(np.int64)

    def windows_at(self, episode: np.ndarray, end: np.ndarray) -> Windows:
        """Windows ending at step end[b] of episode[b]."""
        k = np.arange(self.context, dtype=np.int64) - (self.context - 1)  # [K], -(K-1)..0
        local = end[:, None] + k[None, :]  # [B, K] step within episode
        mask = local >= 0  # [B, K]
        rows = np.where(mask, self._offsets[episode][:, None] + local, self._pad_row)  # [B, K]
        flat = rows.ravel()

        def gather(table: np.ndarray) -> np.ndarray:  # table[rows]; np.take of flat rows is about twice as fast
            return np.take(table, flat, axis=0).reshape(*rows.shape, table.shape[1])

        return Windows(
            states=gather(self._states),
            actions=gather(self._actions),
            prev_actions=gather(self._prev),
            rtg=gather(self._rtg),
            timesteps=np.where(mask, local, 0),
            mask=mask,
        )

    def sample(self, batch_size: int) -> Windows:
        return self.windows_at(*self.draw(batch_size))


def _with_zero_row(x: np.ndarray) -> np.ndarray:
    return np.concatenate([x, np.zeros_like(x[:1])])


class RolloutContext:
    """The window of the current step for N environments during a rollout, built like WindowSampler's.

    Call `reset` when an episode starts, `observe` with each new state (returns the window to act on), then
    `record` with the action taken and the reward received.
    """

    def __init__(
        self, n_envs: int, context: int, act_dim: int, normalizer: Normalizer, rtg_scale: float
    ) -> None:
        state_dim = normalizer.mean.shape[0]
        self.context, self.normalizer, self.rtg_scale = context, normalizer, float(rtg_scale)
        self._states = np.zeros((n_envs, context, state_dim), np.float32)  # [N, K, S]
        self._prev = np.zeros((n_envs, context, act_dim), np.float32)  # [N, K, A]
        self._rtg = np.zeros((n_envs, context, 1), np.float32)  # [N, K, 1]
        self._timesteps = np.zeros((n_envs, context), np.int64)  # [N, K]
        self._mask = np.zeros((n_envs, context), bool)  # [N, K]
        self._step = np.zeros(n_envs, np.int64)  # [N]
        self._return_left = np.zeros(n_envs, np.float64)  # [N] unscaled R̂ of the next step
        self._last_action = np.zeros((n_envs, act_dim), np.float32)  # [N, A]

    def reset(self, envs: np.ndarray, target_return: float | np.ndarray) -> None:
        """Start new episodes in envs (indices) aiming at target_return (unscaled)."""
        for buf in (self._states, self._prev, self._rtg, self._timesteps, self._mask, self._last_action):
            buf[envs] = 0
        self._step[envs] = 0
        self._return_left[envs] = target_return

    def observe(self, states: np.ndarray) -> Windows:
        """states [N, S] (raw) -> the windows ending at the current step of every env."""
        for buf in (self._states, self._prev, self._rtg, self._timesteps, self._mask):
            buf[:, :-1] = buf[:, 1:].copy()
        self._states[:, -1] = self.normalizer.apply(states)
        self._prev[:, -1] = self._last_action
        self._rtg[:, -1, 0] = self._return_left * self.rtg_scale
        self._timesteps[:, -1] = self._step
        self._mask[:, -1] = True
        return Windows(
            states=self._states.copy(),
            actions=np.zeros_like(self._prev),
            prev_actions=self._prev.copy(),
            rtg=self._rtg.copy(),
            timesteps=self._timesteps.copy(),
            mask=self._mask.copy(),
        )

    def record(self, actions: np.ndarray, rewards: np.ndarray) -> None:
        """actions [N, A] taken at the observed step, rewards [N] received for it."""
        self._last_action[:] = actions
        self._return_left -= rewards
        self._step += 1


def to_torch(windows: Windows, device: str | torch.device = "cpu") -> dict[str, torch.Tensor]:
    """Windows -> dict of tensors with the same field names (the model's batch format)."""
    import torch

    return {f.name: torch.from_numpy(getattr(windows, f.name)).to(device) for f in fields(windows)}


def make_dataloader(
    sampler: WindowSampler, batch_size: int, steps: int, device: str | torch.device = "cpu"
) -> Iterator[dict[str, torch.Tensor]]:
    """`steps` batches of `batch_size` windows as dicts of tensors on `device`.

    A plain iterator rather than a torch DataLoader: sampling a batch takes well under a millisecond, so worker
    processes would cost more than they save, and one seeded generator keeps runs reproducible. For DDP give each
    rank its own sampler seed.
    """
    for _ in range(steps):
        yield to_torch(sampler.sample(batch_size), device)
