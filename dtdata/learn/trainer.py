"""The training loop: TrainConfig, `train` (windows -> AdamW steps -> checkpoint.pt and metrics.parquet) and
`load_policy` (checkpoint -> the same policy and what evaluation needs to drive it).

Schedule: linear warm-up over `warmup_steps`, then constant (as the DT reference implementation). AdamW with
weight decay on matrices and embeddings only (nanoGPT's grouping), gradient norm clipping. Runs are seeded:
on CPU two runs with one config give identical losses. Files are written beside their target under a
temporary name and renamed into place when complete.

Under torchrun (learn/distributed.py) the same call trains data-parallel: the model is wrapped in
DistributedDataParallel, each rank samples its own windows (seed + rank, batch_size windows per rank), the
logged loss is the mean over ranks, and only rank 0 writes checkpoint.pt and metrics.parquet. The checkpoint
holds the unwrapped Policy's weights, so it loads exactly like a single-process one.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import torch

from dtdata.errors import OptionError
from dtdata.io.atomic import atomic_path
from dtdata.io.runs import CHECKPOINT, METRICS
from dtdata.learn import distributed
from dtdata.learn.mixing import MixedWindowSampler, WindowMix
from dtdata.learn.model import ModelConfig, Policy
from dtdata.learn.prompts import PromptedSampler, PromptSource
from dtdata.learn.windows import EpisodeArrays, Normalizer, WindowSampler, episode_returns, make_dataloader

log = logging.getLogger(__name__)

CHECKPOINT_FORMAT = 1
METRICS_SCHEMA = pa.schema(
    [("step", pa.int64()), ("loss", pa.float64()), ("lr", pa.float64()), ("elapsed_s", pa.float64())]
)


@dataclass(frozen=True)
class TrainConfig:
    steps: int
    batch_size: int = 64
    lr: float = 1e-4
    weight_decay: float = 0.1
    warmup_steps: int = 100
    grad_clip: float = 0.25
    seed: int = 0
    device: str = "auto"  # "auto" = cuda if available, else cpu; or any torch device string
    log_every: int = 100

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "log_every"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise OptionError(f"{name} must be a positive integer, got {getattr(self, name)!r}", field=name)
        if not isinstance(self.warmup_steps, int) or self.warmup_steps < 0:
            raise OptionError(f"warmup_steps must be an integer >= 0, got {self.warmup_steps!r}", field="warmup_steps")
        if not (math.isfinite(self.lr) and self.lr > 0):
            raise OptionError(f"lr must be > 0, got {self.lr}", field="lr")
        if not (math.isfinite(self.weight_decay) and self.weight_decay >= 0):
            raise ValueError(f"weight_decay must be >= 0, got {self.weight_decay}")
        if not (math.isfinite(self.grad_clip) and self.grad_clip > 0):
            raise ValueError(f"grad_clip must be > 0, got {self.grad_clip}")
        if self.device != "auto":
            try:
                torch.device(self.device)
            except RuntimeError as e:
                raise OptionError(
                    f"device must be 'auto' or a torch device such as 'cpu' or 'cuda:0', got {self.device!r}",
                    field="device") from e


@dataclass(frozen=True)
class TrainResult:
    checkpoint_path: Path
    metrics_path: Path
    steps: int
    final_loss: float  # mean loss over the last logging interval
    elapsed_s: float
    device: str
    n_params: int
    target_return: dict[str, float]
    policy: Policy = field(repr=False, compare=False)  # the trained model, in eval mode


@dataclass(frozen=True)
class PolicyMetadata:
    """What a checkpoint holds besides the weights: everything needed to feed the policy as in training."""

    model_config: ModelConfig
    normalizer: Normalizer
    rtg_scale: float
    target_return: dict[str, float]  # training episodes' returns (unscaled): p10, p25, p50, p90, p95, max, mean
    train_config: dict[str, Any]


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def target_return_stats(data: EpisodeArrays) -> dict[str, float]:
    returns = episode_returns(data.rewards, data.offsets)  # [n_episodes]
    p10, p25, p50, p90, p95 = np.percentile(returns, [10, 25, 50, 90, 95])
    return {
        "p10": float(p10),
        "p25": float(p25),
        "p50": float(p50),
        "p90": float(p90),
        "p95": float(p95),
        "max": float(returns.max()),
        "mean": float(returns.mean()),
    }


@contextmanager
def _reproducible(seed: int, device: torch.device) -> Iterator[None]:
    """Seed torch without disturbing the caller's RNG state; deterministic kernels on CPU."""
    devices = (
        []
        if device.type != "cuda"
        else [device.index if device.index is not None else torch.cuda.current_device()]
    )
    was_deterministic = torch.are_deterministic_algorithms_enabled()
    was_warn_only = torch.is_deterministic_algorithms_warn_only_enabled()
    with torch.random.fork_rng(devices=devices):
        torch.manual_seed(seed)
        # On CUDA deterministic mode needs CUBLAS_WORKSPACE_CONFIG set before start-up; there it is left alone.
        if device.type == "cpu":
            torch.use_deterministic_algorithms(True)
        try:
            yield
        finally:
            torch.use_deterministic_algorithms(was_deterministic, warn_only=was_warn_only)


def _optimizer(policy: Policy, cfg: TrainConfig) -> torch.optim.AdamW:
    decay = [p for p in policy.parameters() if p.dim() >= 2]  # Linear weights and embeddings
    no_decay = [p for p in policy.parameters() if p.dim() < 2]  # biases and LayerNorm gains
    groups = [{"params": decay, "weight_decay": cfg.weight_decay}, {"params": no_decay, "weight_decay": 0.0}]
    return torch.optim.AdamW(groups, lr=cfg.lr)


def _write_metrics(path: Path, steps: np.ndarray, curve: _Curve) -> None:
    columns = [pa.array(steps), pa.array(curve.loss), pa.array(curve.lr), pa.array(curve.elapsed_s)]
    table = pa.Table.from_arrays(columns, schema=METRICS_SCHEMA)
    with atomic_path(path) as tmp:
        pq.write_table(table, tmp)


def _save_checkpoint(path: Path, payload: dict[str, Any]) -> None:
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


class _Loss(torch.nn.Module):
    """The policy's training loss as a module's forward, which DistributedDataParallel needs to sync gradients."""

    def __init__(self, policy: Policy) -> None:
        super().__init__()
        self.policy = policy

    def forward(self, batch: dict[str, torch.Tensor]) -> torch.Tensor:
        return self.policy.loss(batch)


@dataclass
class _Curve:
    """Per-step training record, written to metrics.parquet."""

    loss: np.ndarray  # [steps] float64
    lr: np.ndarray  # [steps] float64
    elapsed_s: np.ndarray  # [steps] float64
    last_mean: float = math.nan  # mean loss of the last logging interval


def _fit(
    policy: Policy,
    sampler: WindowSampler | MixedWindowSampler | PromptedSampler,
    cfg: TrainConfig,
    device: torch.device,
    progress: Callable[[int, float], None] | None,
) -> _Curve:
    optimizer = _optimizer(policy, cfg)
    warmup = max(cfg.warmup_steps, 1)
    schedule = torch.optim.lr_scheduler.LambdaLR(optimizer, lambda s: min((s + 1) / warmup, 1.0))
    curve = _Curve(np.zeros(cfg.steps), np.zeros(cfg.steps), np.zeros(cfg.steps))
    pending: list[torch.Tensor] = []  # losses not yet read back, so a GPU is not synced every step
    start = time.perf_counter()
    step_loss = distributed.wrap(_Loss(policy), device)  # DDP under torchrun, else the plain loss
    main = distributed.is_main()
    policy.train()
    for i, batch in enumerate(make_dataloader(sampler, cfg.batch_size, cfg.steps, device)):
        loss = step_loss(batch)
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), cfg.grad_clip)
        curve.lr[i] = schedule.get_last_lr()[0]  # the rate this step used
        optimizer.step()
        schedule.step()
        pending.append(loss.detach())
        curve.elapsed_s[i] = time.perf_counter() - start
        step = i + 1
        if step % cfg.log_every == 0 or step == cfg.steps:
            values = distributed.mean_over_ranks(torch.stack(pending)).cpu().numpy().astype(np.float64)
            curve.loss[step - len(values) : step] = values
            pending.clear()
            curve.last_mean = float(values.mean())
            if not math.isfinite(curve.last_mean):
                raise FloatingPointError(f"training loss is {curve.last_mean} at step {step}; try a lower lr")
            if main:
                log.info("step %d/%d loss %.4f lr %.2e", step, cfg.steps, curve.last_mean, curve.lr[i])
            if progress is not None and main:
                progress(step, curve.last_mean)
    policy.eval()
    return curve


def train(
    model_config: ModelConfig,
    train_config: TrainConfig,
    data: EpisodeArrays,
    rtg_scale: float,
    out_dir: Path,
    progress: Callable[[int, float], None] | None = None,
    mix: WindowMix | None = None,
    prompts: PromptSource | None = None,
) -> TrainResult:
    """Train a Policy on windows of `data`; `progress(step, mean loss since last call)` every log_every steps.

    With `mix` (learn/mixing.py) the windows are drawn from its sources at its ratios; `data` is then its
    `combined()` steps, which the normaliser and the target returns are computed over. A prompted model
    (`model_config.prompt` > 0) needs `prompts` (learn/prompts.py): each window gets a prompt from its pool."""
    if bool(model_config.prompt) != (prompts is not None):
        raise ValueError(f"prompt {model_config.prompt}: a prompted model needs prompts, and only it takes them")
    if prompts is not None and mix is not None:
        raise ValueError("prompt and mix cannot be combined yet: give one")
    if data.states.shape[1] != model_config.state_dim or data.actions.shape[1] != model_config.act_dim:
        raise ValueError(
            f"data has state_dim {data.states.shape[1]}, act_dim {data.actions.shape[1]}; "
            f"the model expects {model_config.state_dim}, {model_config.act_dim}"
        )
    cfg = train_config
    device = distributed.rank_device(resolve_device(cfg.device), distributed.world_from_env())
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    normalizer = Normalizer.from_data(data.states)
    target = target_return_stats(data)
    checkpoint_path, metrics_path = out_dir / CHECKPOINT, out_dir / METRICS
    with distributed.process_group(device) as world, _reproducible(cfg.seed, device):
        seed = cfg.seed + world.rank
        sampler = WindowSampler(data, model_config.context, rtg_scale, normalizer, seed=seed) if mix is None \
            else mix.sampler(model_config.context, rtg_scale, normalizer, seed)
        if prompts is not None:
            sampler = prompts.sampler(sampler, model_config.prompt, normalizer, rtg_scale, seed)
        policy = Policy(model_config).to(device)  # the same initial weights on every rank
        if world.distributed:
            torch.manual_seed(cfg.seed + world.rank)  # dropout masks differ by rank, like the windows
        if world.is_main:
            log.info("training %s params on %s for %d steps (%d ranks)", f"{policy.n_params():,}", device,
                     cfg.steps, world.world_size)
        curve = _fit(policy, sampler, cfg, device, progress)
        if world.is_main:
            payload = _checkpoint(policy, model_config, normalizer, rtg_scale, target, cfg)
            _save_checkpoint(checkpoint_path, payload)
            _write_metrics(metrics_path, np.arange(1, cfg.steps + 1), curve)
        distributed.barrier()  # no rank returns before the files are there
    return TrainResult(
        checkpoint_path=checkpoint_path,
        metrics_path=metrics_path,
        steps=cfg.steps,
        final_loss=curve.last_mean,
        elapsed_s=float(curve.elapsed_s[-1]),
        device=str(device),
        n_params=policy.n_params(),
        target_return=target,
        policy=policy,
    )


def _checkpoint(policy: Policy, model_config: ModelConfig, normalizer: Normalizer, rtg_scale: float,
                target: dict[str, float], cfg: TrainConfig) -> dict[str, Any]:
    return {
        "format": CHECKPOINT_FORMAT,
        "model": policy.state_dict(),  # the bare Policy's, never the DDP wrapper's
        "model_config": asdict(model_config),
        "normalizer": normalizer.to_dict(),
        "rtg_scale": float(rtg_scale),
        "target_return": target,
        "train_config": asdict(cfg),
    }


def load_policy(checkpoint_path: Path, device: str = "cpu") -> tuple[Policy, PolicyMetadata]:
    """Rebuild the trained Policy (in eval mode, on `device`) and its metadata from a checkpoint."""
    payload = torch.load(Path(checkpoint_path), map_location=resolve_device(device), weights_only=True)
    if payload.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{checkpoint_path}: checkpoint format {payload.get('format')!r}, expected {CHECKPOINT_FORMAT}"
        )
    model_config = ModelConfig(**payload["model_config"])
    policy = Policy(model_config).to(resolve_device(device))
    policy.load_state_dict(payload["model"])
    policy.eval()
    meta = PolicyMetadata(
        model_config=model_config,
        normalizer=Normalizer.from_dict(payload["normalizer"]),
        rtg_scale=float(payload["rtg_scale"]),
        target_return=dict(payload["target_return"]),
        train_config=dict(payload["train_config"]),
    )
    return policy, meta
