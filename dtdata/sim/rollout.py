"""Policy rollouts in robosuite, the per-worker part of `dtdata evaluate`.

`rollout_seeds(spec, seeds)` (module level, so process pools can run it) plays one episode per seed, all of
them side by side: one env per episode, stepped together. The worker keeps its policy and envs between calls.

An episode's actions depend on that episode alone, bit for bit, whatever the worker count, engine or chunk it
was played in: each episode's action comes from a `policy.act` call of its own window (batch 1, one thread).
A batched call is not batch-invariant on CPU (matrix kernels and vectorised tails change with the batch's
shape and an episode's row in it: ~1e-9 in an action, 69.93 vs 70.14 in one 500-step return), and the cost
of the separate calls is small beside the simulator's step (BENCHMARKS.md, evaluation).

Episodes are set up the way `dtdata generate` records them: the env's generator is reseeded in place (it
reaches every sampler holding it), the hard reset builds the episode's model, and the episode then runs on
the model compiled from that model's XML, so replaying the recorded states reproduces the rollout. Every
signal is read on a forwarded state, as relabelling reads it: success via `_check_success()`, the dense
reward via `reward()` with reward shaping on. The reward the policy is conditioned on is the registry's,
computed online from the signals so far; the return-to-go drops by each reward received.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from dtdata import rewards as R
from dtdata.learn.prompts import PromptWindows, attach
from dtdata.learn.windows import RolloutContext
from dtdata.sim import memory, stepper, workers
from dtdata.stats import EpisodeRow

log = logging.getLogger(__name__)


@dataclass(frozen=True)
class RolloutSpec:
    """Everything a worker needs to play episodes of one trained policy."""

    checkpoint: str
    env_args: dict[str, Any]
    obs_keys: tuple[str, ...]
    reward: str
    reward_params: R.RewardParams
    horizon: int
    target_return: float
    device: str = "cpu"
    obs_mode: str = "robomimic"  # the observation semantics of the training data (sim.env.OBS_MODES)
    # a prompted policy's prompt per env seed (learn/prompts.py, prompt_for_seed): seed -> fields [1, P, ...]
    prompts: dict[int, dict[str, np.ndarray]] | None = None


@dataclass
class EpisodeRollout:
    """One played episode; arrays are [L, ...] over its steps t = 0..L-1."""

    seed: int
    target_return: float
    model_xml: str = ""
    states: list[np.ndarray] = field(default_factory=list)  # [1+nq+nv] float64, the state before actions[t]
    obs: list[dict[str, np.ndarray]] = field(default_factory=list)  # robomimic low-dim obs of states[t]
    actions: list[np.ndarray] = field(default_factory=list)  # [A] float64 in [-1, 1]
    success: list[bool] = field(default_factory=list)  # task succeeded at s_{t+1}
    dense: list[float] = field(default_factory=list)  # shaped reward at s_{t+1}
    reward: list[float] = field(default_factory=list)  # the trained reward received for transition t
    rtg: list[float] = field(default_factory=list)  # R̂_t the policy was given (unscaled)

    @property
    def length(self) -> int:
        return len(self.actions)

    @property
    def succeeded(self) -> bool:
        return any(self.success)

    @property
    def success_step(self) -> int | None:
        """1-based step of the first success, as the store's `success_step`; None if never."""
        return self.success.index(True) + 1 if self.succeeded else None

    @property
    def ret(self) -> float:
        return float(np.sum(self.reward, dtype=np.float64))

    def signals(self) -> dict[str, np.ndarray]:
        return {R.SIGNAL_SUCCESS: np.asarray(self.success, bool), R.SIGNAL_DENSE: np.asarray(self.dense, np.float64)}

    def row(self) -> EpisodeRow:
        return EpisodeRow(self.seed, self.succeeded, self.success_step, self.length, self.ret, self.target_return)


def rollout_seeds(spec: RolloutSpec, seeds: list[int], *, actor: Any = None) -> list[EpisodeRollout]:
    """Play one episode per seed with the spec's policy, all at once; episodes end at success or the horizon.

    `actor`, if given, chooses the actions in place of the checkpoint's policy (same `act(**window)` call,
    same windows); the checkpoint still gives the context, normalisation and return-to-go scale.
    """

    policy, meta = _policy(spec.checkpoint, spec.device)
    policy = policy if actor is None else actor
    cfg = meta.model_config
    n = len(seeds)
    envs = _envs(spec.env_args, n)
    episodes = [EpisodeRollout(seed=int(s), target_return=float(spec.target_return)) for s in seeds]
    obs = [_begin(env, ep, spec.obs_mode) for env, ep in zip(envs, episodes, strict=True)]
    reward_def = R.get(spec.reward)
    ctx = RolloutContext(n, cfg.context, cfg.act_dim, meta.normalizer, meta.rtg_scale)
    ctx.reset(np.arange(n), spec.target_return)
    live = np.ones(n, dtype=bool)
    width = sum(int(np.asarray(obs[0][k]).size) for k in spec.obs_keys)
    while live.any():
        states = np.stack([_state_vector(o, spec.obs_keys) if o is not None else np.zeros(width) for o in obs])
        window = ctx.observe(states)  # [n, K, ...]: the windows of every env, built as in training
        if spec.prompts is not None:
            window = attach(window, {k: np.concatenate([spec.prompts[int(s)][k] for s in seeds])
                                     for k in spec.prompts[int(seeds[0])]})
        idx = np.flatnonzero(live)
        chosen = act_each(policy, window, idx, spec.device)  # [len(idx), A]
        actions = np.zeros((n, cfg.act_dim), np.float32)
        received = np.zeros(n, np.float64)
        for j, i in enumerate(idx):
            ep = episodes[i]
            ep.rtg.append(float(window.rtg[i, -1, 0]) / meta.rtg_scale)
            ep.obs.append(obs[i])
            actions[i] = chosen[j]
            obs[i] = _step(envs[i], ep, chosen[j].astype(np.float64), spec.obs_mode)
            # the registry's rewards are causal: r_t is the last entry of the reward of the episode so far
            received[i] = reward_def.compute(ep.signals(), spec.reward_params)[-1]
            ep.reward.append(float(received[i]))
            if ep.success[-1] or ep.length >= spec.horizon:
                live[i], obs[i] = False, None
        ctx.record(actions, received)
    log.info("played seeds %s: %d of %d succeeded", seeds, sum(e.succeeded for e in episodes), n)
    return episodes


def act_each(policy: Any, window: Any, idx: np.ndarray, device: str = "cpu") -> np.ndarray:
    """The action of each window in `idx`, each from a call of its own (batch 1) on one thread: [len(idx), A].

    The same window gives the same action bit for bit, whichever other episodes are being played beside it.
    """
    import torch

    from dtdata.learn.model import INPUT_KEYS, PROMPT_KEYS

    keys = INPUT_KEYS + (PROMPT_KEYS if isinstance(window, PromptWindows) else ())
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a kernel's split over threads may change its sums' order
    act = _acting(policy)
    try:
        rows = [act(**{k: torch.from_numpy(getattr(window, k)[i : i + 1]).to(device) for k in keys}) for i in idx]
    finally:
        torch.set_num_threads(threads)
    return torch.cat(rows).cpu().numpy() if rows else np.zeros((0, window.prev_actions.shape[-1]), np.float32)


def _acting(policy: Any) -> Any:
    """`policy.act`, for dtdata's own Policy in eval mode (as load_policy gives it) without the two walks over
    every module that act() makes on each call (eval(), then train() back to the mode it found): the same
    forward and head without autograd, so the same action bit for bit (tests/test_rollout_act.py), at about
    three quarters of the time for a small DT on one core. Any other policy or actor acts through its own act.
    """
    import torch

    from dtdata.learn.model import Policy

    if not isinstance(policy, Policy) or policy.training or type(policy).act is not Policy.act:
        return policy.act

    def act(**inputs: Any) -> Any:
        with torch.inference_mode():  # as act's no_grad, without autograd's version counters
            return policy.head.act(policy(**inputs)[:, -1])  # Policy.act's body, in the mode it sets

    return act


def _state_vector(obs: dict[str, np.ndarray], keys: tuple[str, ...]) -> np.ndarray:
    """The policy's state: the chosen obs keys side by side, as the training data concatenates them."""
    return np.concatenate([np.asarray(obs[k], np.float64).ravel() for k in keys])


def _begin(env: Any, ep: EpisodeRollout, obs_mode: str) -> dict[str, np.ndarray]:
    """Reset `env` for the episode's seed and put it on the model compiled from the recorded XML.

    The first observation is read as a recording's first one is in `obs_mode`: in robomimic's semantics from
    the observation cache a model load leaves (sim.env.prime_observations).
    """
    from dtdata.sim import env as E

    env.rng.bit_generator.state = np.random.default_rng(ep.seed).bit_generator.state
    E.reset(env)  # with the env's own hard_reset (robosuite's default: the episode's model)
    ep.model_xml = E.model_xml(env)
    start = E.get_state(env)
    E.restore_model(env, ep.model_xml, cache=False)
    E.set_state(env, start)
    E.refresh_controllers(env)
    if obs_mode == "robomimic":
        E.prime_observations(env)
    return E.observe(env, obs_mode)


def _step(env: Any, ep: EpisodeRollout, action: np.ndarray, obs_mode: str) -> dict[str, np.ndarray]:
    """Record the state, step the action, read the signals and the next observation on the forwarded state.

    The observation is in `obs_mode`, the semantics of the training data, never step()'s own (its values are
    a physics substep stale). In robomimic's single pass the object-to-eef values read what the previous
    state's read left in the observation cache, as in its files: step() overwrites the cache, so it is put
    back first.
    """
    from dtdata.sim import env as E

    ep.states.append(E.get_state(env))
    ep.actions.append(action)
    cache = E.observation_cache(env)
    stepper.step(env, action)
    env.sim.forward()  # step() ends on a physics step: bring derived quantities up to the new state
    success, dense = E.read_signals(env)
    ep.success.append(success)
    ep.dense.append(dense)
    if obs_mode == "robomimic":
        E.restore_observation_cache(env, cache)
    return E.observe(env, obs_mode)


def _policy(checkpoint: str, device: str) -> tuple[Any, Any]:
    """The checkpoint's policy and its metadata, loaded once per worker (again if the file changes)."""
    from dtdata.learn.trainer import load_policy

    key = [checkpoint, os.stat(checkpoint).st_mtime_ns, device]
    return workers.get("policy", key, lambda: load_policy(checkpoint, device=device), only=True)


def _envs(env_args: dict[str, Any], n: int) -> list[Any]:
    """n envs of `env_args` with reward shaping on, kept between calls."""
    from dtdata.sim import env as E

    envs: list[Any] = workers.get("rollout-envs", env_args, list, close=lambda es: [e.close() for e in es],
                                  only=True)
    if len(envs) < n:
        while len(envs) < n:
            envs.append(E.make_env(env_args, reward_shaping=True, seed=len(envs)))
        memory.release()  # what the model compiles left free, before the resets compile again
    return envs[:n]
