"""The Decision Transformer policy: config, token embedding, pre-norm GPT blocks and the action head.

torch only, no I/O. Shapes: B batch, K steps per window, n tokens per step, T = K * n tokens, C = d_model,
S state_dim, A act_dim, H heads.

Token layouts:
- "stacked": one token per step, Linear([s_t, a_{t-1}, R̂_t]) (a_{t-1} and R̂_t only when enabled).
- "interleaved": per step the tokens a_{t-1}, R̂_t, s_t (each only when enabled; s_t always, last); a_t is
  predicted from the s_t token. Departure from the DT paper, whose window reads R̂_1, s_1, a_1, R̂_2, ...: our
  groups start with the previous action, so the window's first group also carries a_{t0-1} (zero at an
  episode's start) and every step has the same tokens; the paper's final a_K token, never used for a
  prediction, is not built.

Prompts (Prompt-DT, learn/prompts.py): with `prompt` = P > 0 the window's tokens are preceded by P prompt
tokens, one per prompt step, Linear([s, a, R̂]) plus a learned prompt-position embedding. Departure from
Prompt-DT, which embeds the prompt's R̂, s, a as separate tokens with the DT's own layout and timesteps: one
token per step, in either layout, and its position in the prompt instead of its timestep. Window tokens
attend to every real prompt token (the prompt comes first, so the causal mask allows it); actions are read
at the window's state tokens only.

Padding: real steps attend only to real steps at or before them (causal mask AND key mask), and each token
may always attend to itself, so rows of padded queries are never empty (an all-masked SDPA row is NaN on some
backends and versions).
Padded inputs are also replaced by zeros before embedding, so garbage there cannot reach any output.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import nn

from dtdata.errors import OptionError
from dtdata.learn.heads import HEADS

TOKEN_LAYOUTS = ("stacked", "interleaved")
INPUT_KEYS = ("states", "prev_actions", "rtg", "timesteps", "mask")  # Policy.forward's batch keys
PROMPT_KEYS = ("prompt_states", "prompt_actions", "prompt_rtg", "prompt_mask")  # ... and a prompted one's
SIZES = {
    "small": dict(d_model=200, d_ff=800, n_layer=3),
    "large": dict(d_model=512, d_ff=2048, n_layer=4),
}


@dataclass(frozen=True)
class ModelConfig:
    state_dim: int
    act_dim: int
    context: int  # K, steps per window
    d_model: int = 200
    n_layer: int = 3
    n_head: int = 4
    d_ff: int = 800
    dropout: float = 0.1
    tokens: str = "stacked"
    use_rtg: bool = True
    use_prev_action: bool = False
    # Learned embedding of the step within the episode (DT); when False a position-in-window embedding
    # gives the order instead, so the policy does not see absolute time (naive BC is state only).
    use_timestep: bool = True
    head: str = "gmm"
    max_timestep: int = 1000  # steps >= this share the last timestep embedding
    prompt: int = 0  # P, prompt steps before the window (Prompt-DT); 0: none

    def __post_init__(self) -> None:
        for name in (
            "state_dim",
            "act_dim",
            "context",
            "d_model",
            "n_layer",
            "n_head",
            "d_ff",
            "max_timestep",
        ):
            value = getattr(self, name)
            if not isinstance(value, int) or value < 1:
                raise OptionError(f"{name} must be a positive integer, got {value!r}", field=name)
        if isinstance(self.prompt, bool) or not isinstance(self.prompt, int) or self.prompt < 0:
            raise OptionError(f"prompt must be an integer >= 0, got {self.prompt!r}", field="prompt")
        if self.d_model % self.n_head:
            raise ValueError(f"n_head must divide d_model, got d_model={self.d_model}, n_head={self.n_head}")
        if not 0.0 <= self.dropout < 1.0:
            raise OptionError(f"dropout must be in [0, 1), got {self.dropout}", field="dropout")
        if self.tokens not in TOKEN_LAYOUTS:
            raise OptionError(f"tokens must be one of {', '.join(TOKEN_LAYOUTS)}, got {self.tokens!r}", field="tokens")
        if self.head not in HEADS:
            raise OptionError(f"head must be one of {', '.join(HEADS)}, got {self.head!r}", field="head")

    @property
    def tokens_per_step(self) -> int:
        return 1 if self.tokens == "stacked" else 1 + int(self.use_rtg) + int(self.use_prev_action)

    @property
    def input_keys(self) -> tuple[str, ...]:
        """The batch keys Policy.forward takes."""
        return INPUT_KEYS + (PROMPT_KEYS if self.prompt else ())


class PromptEmbedding(nn.Module):
    """(prompt_states, prompt_actions, prompt_rtg, prompt_mask) -> tokens [B, P, C], one per prompt step."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.step = nn.Linear(cfg.state_dim + cfg.act_dim + 1, cfg.d_model)
        self.position = nn.Embedding(cfg.prompt, cfg.d_model)

    def forward(
        self,
        prompt_states: torch.Tensor,  # [B, P, S]
        prompt_actions: torch.Tensor,  # [B, P, A]
        prompt_rtg: torch.Tensor,  # [B, P, 1]
        prompt_mask: torch.Tensor,  # [B, P] bool
    ) -> torch.Tensor:
        m = prompt_mask[..., None]  # [B, P, 1]
        parts = [torch.where(m, x, 0.0) for x in (prompt_states, prompt_actions, prompt_rtg)]
        x = self.step(torch.cat(parts, dim=-1))  # [B, P, C]
        return x + self.position(torch.arange(x.shape[1], device=x.device))  # [B, P, C]


class StepEmbedding(nn.Module):
    """(states, prev_actions, rtg, timesteps, mask) -> tokens x [B, T, C] and token mask [B, T]."""

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        c = cfg.d_model
        if cfg.tokens == "stacked":
            width = cfg.state_dim + cfg.act_dim * cfg.use_prev_action + cfg.use_rtg
            self.step = nn.Linear(width, c)
        else:
            self.state = nn.Linear(cfg.state_dim, c)
            self.prev_action = nn.Linear(cfg.act_dim, c) if cfg.use_prev_action else None
            self.rtg = nn.Linear(1, c) if cfg.use_rtg else None
        if cfg.use_timestep:
            self.time = nn.Embedding(cfg.max_timestep, c)
        else:
            self.position = nn.Embedding(cfg.context * cfg.tokens_per_step, c)
        self.ln = nn.LayerNorm(c)  # as the DT reference implementation's embed_ln

    def forward(
        self,
        states: torch.Tensor,  # [B, K, S]
        prev_actions: torch.Tensor,  # [B, K, A]
        rtg: torch.Tensor,  # [B, K, 1]
        timesteps: torch.Tensor,  # [B, K] int64
        mask: torch.Tensor,  # [B, K] bool
    ) -> tuple[torch.Tensor, torch.Tensor]:
        cfg = self.cfg
        m = mask[..., None]  # [B, K, 1]
        states = torch.where(m, states, 0.0)
        prev_actions = torch.where(m, prev_actions, 0.0)
        rtg = torch.where(m, rtg, 0.0)
        if cfg.tokens == "stacked":
            parts = [states] + [prev_actions] * cfg.use_prev_action + [rtg] * cfg.use_rtg
            x = self.step(torch.cat(parts, dim=-1))[:, :, None]  # [B, K, 1, C]
        else:
            parts = []
            if self.prev_action is not None:
                parts.append(self.prev_action(prev_actions))
            if self.rtg is not None:
                parts.append(self.rtg(rtg))
            parts.append(self.state(states))
            x = torch.stack(parts, dim=2)  # [B, K, n, C]
        if cfg.use_timestep:
            t = torch.where(mask, timesteps, 0).clamp(0, cfg.max_timestep - 1)  # [B, K]
            x = x + self.time(t)[:, :, None]  # [B, K, n, C], one timestep embedding for all tokens of a step
        B, K, n, C = x.shape
        x = x.reshape(B, K * n, C)  # [B, T, C]
        if not cfg.use_timestep:
            x = x + self.position(torch.arange(K * n, device=x.device))  # [B, T, C]
        token_mask = mask.repeat_interleave(n, dim=1)  # [B, T]
        return self.ln(x), token_mask


def attention_mask(token_mask: torch.Tensor) -> torch.Tensor | None:
    """token_mask [B, T] -> boolean SDPA mask [B, 1, T, T] (True = may attend), or None if nothing is padded."""
    if bool(token_mask.all()):
        return None  # plain causal attention, SDPA's is_causal path
    T = token_mask.shape[1]
    causal = torch.ones(T, T, dtype=torch.bool, device=token_mask.device).tril()  # [T, T]
    self_only = torch.eye(T, dtype=torch.bool, device=token_mask.device)  # [T, T]
    return causal & (token_mask[:, None, None, :] | self_only)  # [B, 1, T, T]


class SelfAttention(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.n_head, self.dropout = cfg.n_head, cfg.dropout
        self.qkv = nn.Linear(cfg.d_model, 3 * cfg.d_model)
        self.proj = nn.Linear(cfg.d_model, cfg.d_model)
        self.resid_drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None) -> torch.Tensor:
        B, T, C = x.size()
        q, k, v = self.qkv(x).split(C, dim=2)  # [B, T, C] each
        q = q.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)  # [B, H, T, C/H]
        k = k.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)  # [B, H, T, C/H]
        v = v.view(B, T, self.n_head, C // self.n_head).transpose(1, 2)  # [B, H, T, C/H]
        y = F.scaled_dot_product_attention(
            q,
            k,
            v,
            attn_mask=attn_mask,
            dropout_p=self.dropout if self.training else 0.0,
            is_causal=attn_mask is None,
        )  # [B, H, T, C/H]
        y = y.transpose(1, 2).contiguous().view(B, T, C)  # [B, T, C]
        return self.resid_drop(self.proj(y))


class MLP(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.fc = nn.Linear(cfg.d_model, cfg.d_ff)
        self.proj = nn.Linear(cfg.d_ff, cfg.d_model)
        self.drop = nn.Dropout(cfg.dropout)

    def forward(self, x: torch.Tensor) -> torch.Tensor:  # [B, T, C] -> [B, T, C]
        return self.drop(self.proj(F.gelu(self.fc(x))))


class Block(nn.Module):
    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.ln_1 = nn.LayerNorm(cfg.d_model)
        self.attn = SelfAttention(cfg)
        self.ln_2 = nn.LayerNorm(cfg.d_model)
        self.mlp = MLP(cfg)

    def forward(self, x: torch.Tensor, attn_mask: torch.Tensor | None) -> torch.Tensor:  # [B, T, C]
        x = x + self.attn(self.ln_1(x), attn_mask)
        return x + self.mlp(self.ln_2(x))


class Policy(nn.Module):
    def __init__(self, config: ModelConfig) -> None:
        super().__init__()
        self.config = config
        self.embed = StepEmbedding(config)
        self.prompt = PromptEmbedding(config) if config.prompt else None
        self.drop = nn.Dropout(config.dropout)
        self.blocks = nn.ModuleList(Block(config) for _ in range(config.n_layer))
        self.ln_f = nn.LayerNorm(config.d_model)
        self.head = HEADS[config.head](config.d_model, config.act_dim)
        self.apply(_init_weights)
        for name, p in self.named_parameters():  # GPT-2's scaled init of the residual projections
            if name.endswith("attn.proj.weight") or name.endswith("mlp.proj.weight"):
                nn.init.normal_(p, mean=0.0, std=0.02 / math.sqrt(2 * config.n_layer))

    def n_params(self) -> int:
        return sum(p.numel() for p in self.parameters())

    def forward(
        self,
        states: torch.Tensor,  # [B, K, S] normalised
        prev_actions: torch.Tensor,  # [B, K, A]
        rtg: torch.Tensor,  # [B, K, 1] scaled
        timesteps: torch.Tensor,  # [B, K] int64
        mask: torch.Tensor,  # [B, K] bool
        prompt_states: torch.Tensor | None = None,  # [B, P, S] normalised
        prompt_actions: torch.Tensor | None = None,  # [B, P, A]
        prompt_rtg: torch.Tensor | None = None,  # [B, P, 1] scaled
        prompt_mask: torch.Tensor | None = None,  # [B, P] bool
    ) -> torch.Tensor:
        """Head parameters for a_t at every step: [B, K, P]."""
        x, token_mask = self.embed(states, prev_actions, rtg, timesteps, mask)  # [B, T, C], [B, T]
        n_prompt = 0
        if self.prompt is not None:
            if prompt_states is None or prompt_actions is None or prompt_rtg is None or prompt_mask is None:
                raise ValueError(f"this policy takes a {self.config.prompt}-step prompt: give prompt_states, "
                                 "prompt_actions, prompt_rtg and prompt_mask")
            p = self.embed.ln(self.prompt(prompt_states, prompt_actions, prompt_rtg, prompt_mask))  # [B, P, C]
            n_prompt = p.shape[1]
            x, token_mask = torch.cat([p, x], dim=1), torch.cat([prompt_mask, token_mask], dim=1)
        attn_mask = attention_mask(token_mask)  # [B, 1, P+T, P+T] or None
        x = self.drop(x)
        for block in self.blocks:
            x = block(x, attn_mask)  # [B, P+T, C]
        x = self.ln_f(x)[:, n_prompt:]  # [B, T, C], the window's tokens
        n = self.config.tokens_per_step
        h = x[:, n - 1 :: n]  # [B, K, C], the output at each step's state token (its last token)
        return self.head(h)  # [B, K, P]

    def loss(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        """Mean head loss over real positions (NLL for gmm/gaussian, MSE for deterministic)."""
        params = self(**{k: batch[k] for k in self.config.input_keys})  # [B, K, P]
        mask = batch["mask"]  # [B, K]
        target = torch.where(mask[..., None], batch["actions"], 0.0)  # [B, K, A], no garbage into the head
        per_step = torch.where(mask, self.head.loss(params, target), 0.0)  # [B, K]
        return per_step.sum() / mask.sum().clamp(min=1)

    @torch.no_grad()
    def act(
        self,
        states: torch.Tensor,  # [B, K, S]
        prev_actions: torch.Tensor,  # [B, K, A]
        rtg: torch.Tensor,  # [B, K, 1]
        timesteps: torch.Tensor,  # [B, K]
        mask: torch.Tensor,  # [B, K]
        **prompt: torch.Tensor,  # prompt_states, prompt_actions, prompt_rtg, prompt_mask of a prompted policy
    ) -> torch.Tensor:
        """Deterministic action for the last position of each window: [B, A] in [-1, 1]. Runs in eval mode."""
        was_training = self.training
        self.eval()
        try:
            params = self(states, prev_actions, rtg, timesteps, mask, **prompt)[:, -1]  # [B, P]
            return self.head.act(params)
        finally:
            self.train(was_training)


def _init_weights(module: nn.Module) -> None:
    if isinstance(module, nn.Linear):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
        if module.bias is not None:
            nn.init.zeros_(module.bias)
    elif isinstance(module, nn.Embedding):
        nn.init.normal_(module.weight, mean=0.0, std=0.02)
