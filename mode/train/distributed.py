"""Data-parallel training under torchrun: rank, world size, and the collectives the trainer needs.

`torchrun --nproc_per_node N $(which mode) train ...` (CPU: gloo; CUDA: NCCL, one GPU per
process). Each step's global batch (TrainConfig.batch_size, divisible by the world size) is cut
into equal shards; sigma, noise and expert draws are made per sample of the global batch
(mode.utils.draws), the masked loss is normalised by the global number of real steps and the
load-balancing fractions are averaged over shards, so N processes compute the gradient one
process would at the same global batch (exactly, up to float reduction order, with dropout off:
dropout masks come from each process's own RNG).
"""

from __future__ import annotations

import os
from typing import Any

import torch
import torch.distributed as dist
from torch import Tensor, nn


def local_rank() -> int:
    """This process's rank on its machine under torchrun (0 otherwise)."""
    return int(os.environ.get("LOCAL_RANK", "0"))


class DataParallel:
    """`device`: where this process trains; NCCL when it is a CUDA device, gloo otherwise."""

    def __init__(self, device: torch.device = torch.device("cpu")) -> None:
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.rank = int(os.environ.get("RANK", "0"))
        self.local_rank = local_rank()
        if self.world > 1 and not dist.is_initialized():
            cuda = device.type == "cuda"
            if cuda:
                torch.cuda.set_device(device)
            dist.init_process_group(backend="nccl" if cuda else "gloo")

    @property
    def active(self) -> bool:
        return self.world > 1

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    def shard(self, global_batch: int) -> tuple[int, int]:
        if global_batch % self.world:
            raise ValueError(f"batch_size={global_batch} is not divisible by the {self.world} "
                             "data-parallel processes")
        size = global_batch // self.world
        return self.rank * size, (self.rank + 1) * size

    def mean(self, t: Tensor) -> Tensor:
        if not self.active:
            return t
        t = t.detach().clone()
        dist.all_reduce(t)
        return t / self.world

    def sum(self, t: Tensor) -> Tensor:
        if not self.active:
            return t
        t = t.detach().clone()
        dist.all_reduce(t)
        return t

    def barrier(self) -> None:
        if self.active:
            dist.barrier()

    def wrap(self, module: nn.Module, device: torch.device = torch.device("cpu")) -> Any:
        """DDP over the policy, which must already be on `device` (unused experts in a step
        get no gradient: find_unused)."""
        if not self.active:
            return module
        from torch.nn.parallel import DistributedDataParallel
        ids = [device] if device.type == "cuda" else None
        return DistributedDataParallel(module, device_ids=ids, find_unused_parameters=True)
