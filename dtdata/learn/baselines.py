"""The model registry: a model name (`dtdata train --model`) -> a function building its ModelConfig.

- `dt`: the Decision Transformer, conditioned on returns-to-go, K = the user's context. The previous action is
  an input only with `--prev-action` (the seed's layout): with it the model learns to copy a_{t-1}, which
  broke Can (DT-3 2% with it, 54% without, RESULTS.md).
- `bc`: naive behaviour cloning, state only (no RTG, no previous action, no timestep), K = 1. It is the same
  transformer with a one-step window, so it shares heads, trainer and checkpoints with DT; with K = 1 the
  attention reduces to a per-token linear map, which makes it a residual MLP over the state.
- `bc-action`: `bc` plus the previous action.
- %BC is `bc` trained on a selection, DT-1 is `dt` with context 1: the caller chooses the data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from dtdata.errors import OptionError
from dtdata.learn.model import SIZES, ModelConfig

DEFAULT_DT_CONTEXT = 20


@dataclass(frozen=True)
class ModelOptions:
    """What the user may choose; None means the model's own default."""

    context: int | None = None
    head: str = "gmm"
    tokens: str = "stacked"
    size: str = "small"
    dropout: float = 0.1
    prev_action: bool | None = None  # the previous action among the inputs; None: the model's own (DT no)

    def __post_init__(self) -> None:
        if self.size not in SIZES:
            raise OptionError(f"size must be one of {', '.join(SIZES)}, got {self.size!r}", field="size")
        if self.context is not None and self.context < 1:
            raise OptionError(f"context must be >= 1, got {self.context}", field="context")


def _common(state_dim: int, act_dim: int, options: ModelOptions) -> dict:
    return dict(
        state_dim=state_dim,
        act_dim=act_dim,
        head=options.head,
        tokens=options.tokens,
        dropout=options.dropout,
        **SIZES[options.size],
    )


def _bc_context(name: str, options: ModelOptions) -> int:
    if options.context not in (None, 1):
        raise ValueError(f"{name} uses context 1 (naive BC), got context {options.context}; use --model dt")
    return 1


def _fixed_prev_action(name: str, options: ModelOptions, has: bool) -> bool:
    if options.prev_action is not None and options.prev_action != has:
        flag, other = ("--prev-action", "bc-action") if options.prev_action else ("--no-prev-action", "bc")
        raise ValueError(f"{flag} does not apply to {name}, which {'takes' if has else 'does not take'} the previous action; "
                         f"use --model {other}")
    return has


def build_dt(state_dim: int, act_dim: int, options: ModelOptions) -> ModelConfig:
    context = DEFAULT_DT_CONTEXT if options.context is None else options.context
    return ModelConfig(
        context=context,
        use_rtg=True,
        use_prev_action=bool(options.prev_action),
        use_timestep=True,
        **_common(state_dim, act_dim, options),
    )


def build_bc(state_dim: int, act_dim: int, options: ModelOptions) -> ModelConfig:
    return ModelConfig(
        context=_bc_context("bc", options),
        use_rtg=False,
        use_prev_action=_fixed_prev_action("bc", options, False),
        use_timestep=False,
        **_common(state_dim, act_dim, options),
    )


def build_bc_action(state_dim: int, act_dim: int, options: ModelOptions) -> ModelConfig:
    return ModelConfig(
        context=_bc_context("bc-action", options),
        use_rtg=False,
        use_prev_action=_fixed_prev_action("bc-action", options, True),
        use_timestep=False,
        **_common(state_dim, act_dim, options),
    )


MODELS: dict[str, Callable[[int, int, ModelOptions], ModelConfig]] = {
    "dt": build_dt,
    "bc": build_bc,
    "bc-action": build_bc_action,
}


def build_model_config(name: str, state_dim: int, act_dim: int, options: ModelOptions) -> ModelConfig:
    if name not in MODELS:
        raise ValueError(f"model must be one of {', '.join(MODELS)}, got {name!r}")
    return MODELS[name](state_dim, act_dim, options)
