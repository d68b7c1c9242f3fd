"""Data-parallel training under torchrun: the process group, ranks, and the DDP wrapper the trainer uses.

`torchrun --nproc_per_node N -m dtdata.cli train ...` starts N processes with RANK, WORLD_SIZE, LOCAL_RANK,
MASTER_ADDR and MASTER_PORT set. `process_group` initialises torch.distributed from them (gloo on CPU, nccl
on CUDA, one GPU per local rank) and tears it down afterwards; without them it is a no-op and training runs
as a single process. Each rank samples its own windows (seed + rank) with the configured batch size, so the
effective batch is batch_size x world size; DistributedDataParallel averages the gradients, so every rank
holds the same weights after every step, and only rank 0 writes files.

`rank()` and `is_main()` read the environment when no group is up, so code before or after training (data
preparation, evaluation) can leave work to rank 0.

torch is imported inside the functions.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

log = logging.getLogger(__name__)

ENV_VARS = ("RANK", "WORLD_SIZE", "LOCAL_RANK", "MASTER_ADDR", "MASTER_PORT")


@dataclass(frozen=True)
class World:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def world_from_env() -> World:
    """This process's place in a torchrun launch; a single process when the variables are not set."""
    env = os.environ
    return World(int(env.get("RANK", 0)), int(env.get("WORLD_SIZE", 1)), int(env.get("LOCAL_RANK", 0)))


def _initialised() -> bool:
    import torch.distributed as dist

    return dist.is_available() and dist.is_initialized()


def current_world() -> World:
    """The initialised process group's ranks, else the environment's."""
    if _initialised():
        import torch.distributed as dist

        return World(dist.get_rank(), dist.get_world_size(), world_from_env().local_rank)
    return world_from_env()


def rank() -> int:
    return current_world().rank


def is_main() -> bool:
    """True on rank 0 and in a single process."""
    return current_world().is_main


def rank_device(device: torch.device, world: World) -> torch.device:
    """One GPU per local rank: `cuda` becomes `cuda:LOCAL_RANK` when distributed."""
    import torch

    if device.type == "cuda" and device.index is None and world.distributed:
        return torch.device("cuda", world.local_rank)
    return device


@contextmanager
def process_group(device: torch.device) -> Iterator[World]:
    """Join the torchrun process group for the duration (gloo on CPU, nccl on CUDA); a no-op for one process
    or when the caller already initialised a group."""
    import torch
    import torch.distributed as dist

    world = world_from_env()
    if _initialised() or not world.distributed:
        yield current_world()
        return
    missing = [v for v in ENV_VARS if v not in os.environ]
    if missing:
        raise RuntimeError(f"WORLD_SIZE={world.world_size} but {', '.join(missing)} not set: launch with torchrun")
    backend = "nccl" if device.type == "cuda" else "gloo"
    if device.type == "cuda":
        torch.cuda.set_device(device)
    dist.init_process_group(backend, init_method="env://", rank=world.rank, world_size=world.world_size)
    log.info("rank %d of %d joined the %s process group", world.rank, world.world_size, backend)
    try:
        yield world
    finally:
        dist.destroy_process_group()


def wrap(module: torch.nn.Module, device: torch.device) -> torch.nn.Module:
    """`module` in DistributedDataParallel when a process group is up, else `module` itself."""
    if not _initialised() or current_world().world_size == 1:
        return module
    from torch.nn.parallel import DistributedDataParallel

    return DistributedDataParallel(module, device_ids=[device.index] if device.type == "cuda" else None)


def mean_over_ranks(values: torch.Tensor) -> torch.Tensor:
    """The element-wise mean of `values` across ranks (itself in a single process)."""
    if not _initialised() or current_world().world_size == 1:
        return values
    import torch.distributed as dist

    out = values.clone()
    dist.all_reduce(out, op=dist.ReduceOp.SUM)
    return out / dist.get_world_size()


def barrier() -> None:
    if _initialised():
        import torch.distributed as dist

        dist.barrier()

