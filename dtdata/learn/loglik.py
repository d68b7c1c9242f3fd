"""The learned quality score `bc-loglik`: each episode's mean action log-likelihood (nats per step) under a
small Gaussian BC model trained on the other groups' episodes, never its own.

Groups are the MH operators where the episodes carry robomimic's operator filter keys (leave-one-operator-out),
and K seeded folds by episode id for the rest (k-fold). The model is an MLP over the standardised state with a
state-dependent diagonal Gaussian; seeded, one CPU thread, so a store gives the same scores on every run.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

log = logging.getLogger(__name__)

FOLDS = 5


@dataclass(frozen=True)
class LoglikConfig:
    hidden: int = 128
    steps: int = 600
    batch_size: int = 256
    lr: float = 1e-3
    seed: int = 0
    folds: int = FOLDS


def groups_of(episode_ids: Sequence[int], operators: Sequence[str | None], folds: int = FOLDS) -> list[str]:
    """An episode's group: its operator, else `fold-<i>` with i = its position among the operator-less ones
    modulo `folds` (in episode-id order)."""
    out: list[str] = [""] * len(episode_ids)
    plain = sorted((int(e), i) for i, (e, op) in enumerate(zip(episode_ids, operators, strict=True)) if op is None)
    for rank, (_, i) in enumerate(plain):
        out[i] = f"fold-{rank % folds}"
    for i, op in enumerate(operators):
        if op is not None:
            out[i] = op
    return out


def bc_loglik(states: Sequence[np.ndarray], actions: Sequence[np.ndarray], groups: Sequence[str],
              config: LoglikConfig = LoglikConfig()) -> np.ndarray:
    """Per episode, the mean log-likelihood of its actions under a model trained on every other group."""
    import torch

    torch.set_num_threads(1)
    names = sorted(set(groups))
    out = np.full(len(states), np.nan)
    if len(names) < 2:
        log.info("bc-loglik needs two groups of episodes; got %d", len(names))
        return out
    lengths = np.array([len(a) for a in actions])
    owner = np.repeat(np.arange(len(states)), lengths)
    x_all = np.concatenate(states).astype(np.float32)
    y_all = np.clip(np.concatenate(actions), -1, 1).astype(np.float32)
    group_of_step = np.asarray(groups, dtype=object)[owner]
    for k, name in enumerate(names):
        held = group_of_step == name
        model, mu, sd = _fit(x_all[~held], y_all[~held], config, seed=config.seed + k)
        with torch.no_grad():
            ll = _loglik(model, torch.from_numpy((x_all[held] - mu) / sd), torch.from_numpy(y_all[held])).numpy()
        idx = owner[held]
        sums = np.bincount(idx, weights=ll, minlength=len(states))
        members = np.flatnonzero(np.asarray(groups, dtype=object) == name)
        out[members] = sums[members] / lengths[members]
    return out


def _fit(x: np.ndarray, y: np.ndarray, config: LoglikConfig, seed: int):
    import torch
    from torch import nn

    torch.manual_seed(seed)
    rng = np.random.default_rng(seed)
    mu, sd = x.mean(axis=0), x.std(axis=0) + 1e-6
    xt, yt = torch.from_numpy((x - mu) / sd), torch.from_numpy(y)
    model = nn.Sequential(nn.Linear(x.shape[1], config.hidden), nn.ReLU(), nn.Linear(config.hidden, config.hidden),
                          nn.ReLU(), nn.Linear(config.hidden, 2 * y.shape[1]))
    opt = torch.optim.Adam(model.parameters(), lr=config.lr)
    for _ in range(config.steps):
        batch = torch.from_numpy(rng.integers(0, len(x), size=min(config.batch_size, len(x))))
        loss = -_loglik(model, xt[batch], yt[batch]).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    model.eval()
    return model, mu, sd


def _loglik(model, x, y):
    out = model(x)
    mean, log_std = out.chunk(2, dim=-1)
    log_std = log_std.clamp(-5.0, 2.0)
    z = (y - mean) / log_std.exp()
    return (-0.5 * z**2 - log_std - 0.5 * math.log(2 * math.pi)).sum(dim=-1)
