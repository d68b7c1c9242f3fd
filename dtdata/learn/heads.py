"""Action heads: how the transformer's output becomes an action distribution, its training loss and the
action taken at evaluation. One registry, `HEADS`, maps a head name to its class.

Every head maps h [..., d_model] to a flat parameter tensor [..., n_params] (`forward`), and reads that tensor
in `loss` (per-position loss [...], the caller masks and averages) and `act` (deterministic action [..., A]
in [-1, 1]). Keeping the parameters one tensor lets the model treat all heads alike.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import distributions as D
from torch import nn

MIN_STD = 1e-4  # robomimic's GMM min_std; also used by the Gaussian head
TANH_EPS = 1e-6  # targets are clamped to ±(1 - TANH_EPS) before atanh


class DeterministicHead(nn.Module):
    """tanh(Linear(h)), trained with mean squared error."""

    def __init__(self, d_model: int, act_dim: int) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.proj = nn.Linear(d_model, act_dim)

    def forward(self, h: torch.Tensor) -> torch.Tensor:  # h [..., d] -> [..., A]
        return self.proj(h)

    def loss(self, params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:  # -> [...]
        return ((torch.tanh(params) - target) ** 2).mean(dim=-1)

    def act(self, params: torch.Tensor) -> torch.Tensor:  # -> [..., A]
        return torch.tanh(params)


class GaussianHead(nn.Module):
    """Diagonal Gaussian squashed by tanh; NLL with the change-of-variables term."""

    def __init__(self, d_model: int, act_dim: int) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.proj = nn.Linear(d_model, 2 * act_dim)

    def forward(self, h: torch.Tensor) -> torch.Tensor:  # h [..., d] -> [..., 2A]
        return self.proj(h)

    def _split(self, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        mu, raw_std = params.chunk(2, dim=-1)  # [..., A] each, pre-tanh mean and scale
        return mu, F.softplus(raw_std) + MIN_STD

    def loss(self, params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:  # -> [...]
        mu, std = self._split(params)
        a = target.clamp(-1 + TANH_EPS, 1 - TANH_EPS)  # [..., A]
        u = torch.atanh(a)  # [..., A] pre-tanh action
        # log p(a) = log N(u; mu, std) - sum log(1 - tanh(u)^2)
        log_prob = D.Normal(mu, std).log_prob(u) - torch.log1p(-a * a)  # [..., A]
        return -log_prob.sum(dim=-1)

    def act(self, params: torch.Tensor) -> torch.Tensor:  # -> [..., A]
        return torch.tanh(params[..., : self.act_dim])  # the mode of the pre-tanh Gaussian, squashed


class GMMHead(nn.Module):
    """robomimic's GMM: `n_modes` diagonal Gaussians with tanh-squashed means and softplus scales.

    As in robomimic the means are squashed, not the distribution, so the NLL needs no tanh correction.
    `act` returns the mean of the most likely component: robomimic evaluates GMM policies by sampling with the
    scales forced to min_std ("low noise"), which is this mean plus ~1e-4 noise once a component is picked;
    taking the most likely component instead of sampling one makes evaluation deterministic.
    """

    def __init__(self, d_model: int, act_dim: int, n_modes: int = 5) -> None:
        super().__init__()
        self.act_dim, self.n_modes = act_dim, n_modes
        self.proj = nn.Linear(d_model, n_modes * (2 * act_dim + 1))

    def forward(self, h: torch.Tensor) -> torch.Tensor:  # h [..., d] -> [..., M * (2A + 1)]
        return self.proj(h)

    def _split(self, params: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        m, a = self.n_modes, self.act_dim
        means = torch.tanh(params[..., : m * a]).unflatten(-1, (m, a))  # [..., M, A]
        scales = (F.softplus(params[..., m * a : 2 * m * a]) + MIN_STD).unflatten(-1, (m, a))  # [..., M, A]
        logits = params[..., 2 * m * a :]  # [..., M]
        return means, scales, logits

    def distribution(self, params: torch.Tensor) -> D.MixtureSameFamily:
        means, scales, logits = self._split(params)
        components = D.Independent(D.Normal(means, scales), 1)  # batch [..., M], event [A]
        return D.MixtureSameFamily(D.Categorical(logits=logits), components)

    def loss(self, params: torch.Tensor, target: torch.Tensor) -> torch.Tensor:  # -> [...]
        return -self.distribution(params).log_prob(target)

    def act(self, params: torch.Tensor) -> torch.Tensor:  # -> [..., A]
        means, _, logits = self._split(params)
        best = logits.argmax(dim=-1)  # [...]
        index = best[..., None, None].expand(*best.shape, 1, self.act_dim)  # [..., 1, A]
        return means.gather(-2, index).squeeze(-2)


HEADS: dict[str, type[nn.Module]] = {
    "gmm": GMMHead,
    "gaussian": GaussianHead,
    "deterministic": DeterministicHead,
}
