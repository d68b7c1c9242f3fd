"""evaluate's per-episode actions (sim/rollout.act_each): Policy.act's actions, bit for bit."""

from __future__ import annotations

import numpy as np
import pytest


def _windows(config, n: int, steps: int, seed: int = 0):
    from dtdata.learn.windows import Normalizer, RolloutContext

    rng = np.random.default_rng(seed)
    normalizer = Normalizer(rng.normal(size=config.state_dim).astype(np.float32),
                            rng.uniform(0.5, 2, config.state_dim).astype(np.float32))
    ctx = RolloutContext(n, config.context, config.act_dim, normalizer, 10.0)
    ctx.reset(np.arange(n), 50.0)
    for _ in range(steps):
        ctx.observe(rng.normal(size=(n, config.state_dim)))
        ctx.record(rng.uniform(-1, 1, (n, config.act_dim)).astype(np.float32), rng.normal(size=n))
    return ctx.observe(rng.normal(size=(n, config.state_dim)))


@pytest.mark.parametrize("head", ["gmm", "gaussian", "deterministic"])
@pytest.mark.parametrize("tokens", ["stacked", "interleaved"])
def test_act_each_gives_policy_act_s_actions_bit_for_bit(head, tokens):
    import torch

    from dtdata.learn.model import INPUT_KEYS, ModelConfig, Policy
    from dtdata.sim.rollout import _acting, act_each

    torch.manual_seed(0)
    config = ModelConfig(state_dim=9, act_dim=7, context=5, d_model=32, n_layer=2, n_head=2, d_ff=64, head=head,
                         tokens=tokens)
    policy = Policy(config).eval()
    assert _acting(policy) != policy.act  # the lean path is the one under test
    for steps in (0, 2, 7):  # padded windows and full ones
        window = _windows(config, 3, steps, seed=steps)
        idx = np.array([0, 2])
        ours = act_each(policy, window, idx)
        theirs = np.concatenate([policy.act(**{k: torch.from_numpy(getattr(window, k)[i : i + 1]) for k in INPUT_KEYS})
                                 .numpy() for i in idx])
        assert ours.dtype == theirs.dtype and ours.shape == (2, 7)
        assert np.array_equal(ours, theirs)
    assert not policy.training


def test_a_policy_in_training_mode_or_another_actor_acts_through_its_own_act():
    from dtdata.learn.model import ModelConfig, Policy
    from dtdata.sim.rollout import _acting

    policy = Policy(ModelConfig(state_dim=3, act_dim=2, context=2, d_model=16, n_layer=1, n_head=2, d_ff=32))
    assert policy.training and _acting(policy) == policy.act

    class Actor:
        def act(self, **inputs):
            return inputs

    actor = Actor()
    assert _acting(actor) == actor.act


def test_a_prompted_policy_acts_as_its_act_too():
    import torch

    from dtdata.learn.model import INPUT_KEYS, PROMPT_KEYS, ModelConfig, Policy
    from dtdata.learn.prompts import attach
    from dtdata.sim.rollout import act_each

    torch.manual_seed(1)
    config = ModelConfig(state_dim=4, act_dim=3, context=3, d_model=16, n_layer=1, n_head=2, d_ff=32, prompt=2)
    policy = Policy(config).eval()
    rng = np.random.default_rng(3)
    n, p = 2, config.prompt
    window = attach(_windows(config, n, 4), {
        "prompt_states": rng.normal(size=(n, p, 4)).astype(np.float32),
        "prompt_actions": rng.uniform(-1, 1, (n, p, 3)).astype(np.float32),
        "prompt_rtg": rng.normal(size=(n, p, 1)).astype(np.float32),
        "prompt_mask": np.array([[True, True], [False, True]])})
    idx = np.arange(n)
    ours = act_each(policy, window, idx)
    theirs = np.concatenate([policy.act(**{k: torch.from_numpy(getattr(window, k)[i : i + 1])
                                           for k in INPUT_KEYS + PROMPT_KEYS}).numpy() for i in idx])
    assert np.array_equal(ours, theirs)
