"""Policy, token layouts, heads and the baseline registry, with real torch."""

from __future__ import annotations

import pytest
import torch
from torch import distributions as D

from dtdata.learn.baselines import MODELS, ModelOptions, build_model_config
from dtdata.learn.heads import HEADS, GMMHead
from dtdata.learn.model import INPUT_KEYS, TOKEN_LAYOUTS, ModelConfig, Policy

S, A, K, B = 5, 3, 6, 4


def tiny(**overrides) -> ModelConfig:
    # the previous action on, so that every token layout's widest embedding is under test
    cfg = dict(state_dim=S, act_dim=A, context=K, d_model=32, n_layer=2, n_head=4, d_ff=64, dropout=0.0,
               use_prev_action=True)
    return ModelConfig(**{**cfg, **overrides})


def batch(seed: int = 0, pad: tuple[int, ...] = (0, 2, 5, 0)) -> dict[str, torch.Tensor]:
    """Left-padded windows: window b has pad[b] padded steps."""
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(B, K, dtype=torch.bool)
    for b, p in enumerate(pad):
        mask[b, :p] = False
    timesteps = torch.arange(K)[None] - torch.tensor(pad)[:, None] + torch.tensor([10, 0, 0, 3])[:, None]
    m = mask[..., None]
    return {
        "states": torch.randn(B, K, S, generator=g) * m,
        "actions": (torch.rand(B, K, A, generator=g) * 2 - 1) * m,
        "prev_actions": (torch.rand(B, K, A, generator=g) * 2 - 1) * m,
        "rtg": torch.rand(B, K, 1, generator=g) * m,
        "timesteps": torch.where(mask, timesteps, 0),
        "mask": mask,
    }


def inputs(b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {k: b[k] for k in INPUT_KEYS}


def with_garbage_in_padding(b: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    pad = ~b["mask"]
    out = {k: v.clone() for k, v in b.items()}
    for k in ("states", "actions", "prev_actions", "rtg"):
        out[k][pad] = torch.full_like(out[k][pad], 1e6)
    out["states"][pad] = float("nan")
    out["timesteps"][pad] = 999_999
    return out


def test_config_validation() -> None:
    with pytest.raises(ValueError, match="n_head must divide d_model"):
        tiny(n_head=5)
    with pytest.raises(ValueError, match="tokens must be one of"):
        tiny(tokens="braided")
    with pytest.raises(ValueError, match="head must be one of"):
        tiny(head="flow")


@pytest.mark.parametrize("tokens", TOKEN_LAYOUTS)
@pytest.mark.parametrize("head", list(HEADS))
def test_shapes_loss_gradient_and_act_range(tokens: str, head: str) -> None:
    torch.manual_seed(0)
    policy = Policy(tiny(tokens=tokens, head=head))
    b = batch()
    out = policy(**inputs(b))
    assert out.shape[:2] == (B, K)
    loss = policy.loss(b)
    assert loss.ndim == 0 and torch.isfinite(loss)
    loss.backward()
    for name, p in policy.named_parameters():
        assert p.grad is not None, name
    assert policy.head.proj.weight.grad.abs().sum() > 0
    assert policy.blocks[0].attn.qkv.weight.grad.abs().sum() > 0
    action = policy.act(**{k: v * 100 if v.is_floating_point() else v for k, v in inputs(b).items()})
    assert action.shape == (B, A)
    assert (action.abs() <= 1).all()


def test_targets_at_the_bounds_give_finite_loss() -> None:
    for head in HEADS:
        policy = Policy(tiny(head=head))
        b = batch()
        b["actions"] = torch.sign(b["actions"]) * b["mask"][..., None]  # exactly ±1 (gripper) and 0
        assert torch.isfinite(policy.loss(b)), head


def test_gmm_has_five_modes_and_acts_with_the_likeliest_mean() -> None:
    head = GMMHead(8, A)
    assert head.n_modes == 5
    params = torch.randn(7, head.proj.out_features)
    dist = head.distribution(params)
    assert dist.mixture_distribution.logits.shape == (7, 5)
    assert dist.component_distribution.mean.shape == (7, 5, A)
    best = dist.mixture_distribution.logits.argmax(-1)
    expected = dist.component_distribution.mean[torch.arange(7), best]
    torch.testing.assert_close(head.act(params), expected)


def test_gaussian_nll_is_tanh_transformed_normal() -> None:
    head = HEADS["gaussian"](8, A)
    params = torch.randn(10, 2 * A)
    target = torch.rand(10, A) * 1.8 - 0.9
    mu, std = head._split(params)
    reference = D.Independent(D.TransformedDistribution(D.Normal(mu, std), [D.TanhTransform()]), 1)
    torch.testing.assert_close(head.loss(params, target), -reference.log_prob(target), rtol=1e-4, atol=1e-4)


@pytest.mark.parametrize("tokens", TOKEN_LAYOUTS)
def test_padding_changes_neither_loss_nor_real_outputs(tokens: str) -> None:
    policy = Policy(tiny(tokens=tokens, head="gaussian"))
    b = batch()
    dirty = with_garbage_in_padding(b)
    real = b["mask"]
    assert torch.isfinite(policy(**inputs(dirty))).all()  # padded rows too
    clean_out, dirty_out = policy(**inputs(b))[real], policy(**inputs(dirty))[real]
    torch.testing.assert_close(clean_out, dirty_out, rtol=0, atol=0)
    torch.testing.assert_close(policy.loss(b), policy.loss(dirty), rtol=0, atol=0)
    torch.testing.assert_close(policy.act(**inputs(b)), policy.act(**inputs(dirty)), rtol=0, atol=0)


@pytest.mark.parametrize("tokens", TOKEN_LAYOUTS)
def test_left_padding_equals_the_unpadded_shorter_window(tokens: str) -> None:
    policy = Policy(tiny(tokens=tokens))
    b = batch(pad=(2, 2, 2, 2))
    short = {k: v[:, 2:] for k, v in inputs(b).items()}
    torch.testing.assert_close(policy(**inputs(b))[:, 2:], policy(**short), rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("tokens", TOKEN_LAYOUTS)
def test_causal_output_ignores_later_steps(tokens: str) -> None:
    policy = Policy(tiny(tokens=tokens))
    b = batch(pad=(0, 0, 0, 0))
    t = 2
    later = {k: v.clone() for k, v in inputs(b).items()}
    for k in ("states", "prev_actions", "rtg"):  # prev_actions[t+1] is a_t, the target at t
        later[k][:, t + 1 :] += 5.0
    before, after = policy(**inputs(b)), policy(**later)
    torch.testing.assert_close(before[:, : t + 1], after[:, : t + 1], rtol=0, atol=0)
    assert not torch.allclose(before[:, t + 1 :], after[:, t + 1 :])


def test_dropout_off_in_act() -> None:
    policy = Policy(tiny(dropout=0.5)).train()
    x = inputs(batch())
    torch.testing.assert_close(policy.act(**x), policy.act(**x), rtol=0, atol=0)
    assert policy.training


def test_baseline_registry() -> None:
    assert set(MODELS) == {"dt", "bc", "bc-action"}
    dt = build_model_config("dt", S, A, ModelOptions(context=8, head="deterministic", size="large"))
    assert (dt.context, dt.use_rtg, dt.use_prev_action, dt.head, dt.d_model) == (
        8,
        True,
        False,  # the previous action is off by default (it broke Can)
        "deterministic",
        512,
    )
    bc = build_model_config("bc", S, A, ModelOptions())
    assert (bc.context, bc.use_rtg, bc.use_prev_action, bc.use_timestep) == (1, False, False, False)
    bca = build_model_config("bc-action", S, A, ModelOptions())
    assert (bca.context, bca.use_rtg, bca.use_prev_action) == (1, False, True)
    assert build_model_config("dt", S, A, ModelOptions()).context == 20
    with pytest.raises(ValueError, match="bc uses context 1"):
        build_model_config("bc", S, A, ModelOptions(context=5))
    with pytest.raises(ValueError, match="model must be one of dt, bc, bc-action"):
        build_model_config("iql", S, A, ModelOptions())
    assert not build_model_config("dt", S, A, ModelOptions(prev_action=False)).use_prev_action
    assert build_model_config("dt", S, A, ModelOptions(prev_action=True)).use_prev_action  # the seed's layout
    with pytest.raises(ValueError, match="--prev-action does not apply to bc, .* use --model bc-action"):
        build_model_config("bc", S, A, ModelOptions(prev_action=True))
    with pytest.raises(ValueError, match="--no-prev-action does not apply to bc-action, .* use --model bc"):
        build_model_config("bc-action", S, A, ModelOptions(prev_action=False))


def test_bc_ignores_rtg_and_prev_action() -> None:
    cfg = build_model_config("bc", S, A, ModelOptions(dropout=0.0))
    policy = Policy(cfg)
    b = {k: v[:, -1:] for k, v in inputs(batch()).items()}
    other = dict(b, rtg=b["rtg"] + 3, prev_actions=-b["prev_actions"], timesteps=b["timesteps"] + 7)
    torch.testing.assert_close(policy.act(**b), policy.act(**other), rtol=0, atol=0)


@pytest.mark.parametrize("tokens", ["stacked", "interleaved"])
def test_dt_without_prev_action_ignores_it(tokens) -> None:
    cfg = build_model_config("dt", S, A, ModelOptions(context=4, tokens=tokens, dropout=0.0, prev_action=False))
    policy = Policy(cfg)
    b = inputs(batch())
    b = {k: v[:, -4:] for k, v in b.items()}
    flipped = dict(b, prev_actions=-b["prev_actions"] + 0.5)
    torch.testing.assert_close(policy.act(**b), policy.act(**flipped), rtol=0, atol=0)
    changed = dict(b, rtg=b["rtg"] + 3)  # the returns-to-go still count
    assert not torch.equal(policy.act(**b), policy.act(**changed))
