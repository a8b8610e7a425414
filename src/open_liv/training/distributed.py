"""Distributed plumbing: torchrun process groups, the all-gather with gradient, agreeing across ranks.

The InfoNCE negatives and the VIP log-mean-exp run over the global batch: embeddings are gathered
across ranks with gradient, every rank computes the same global loss, and DDP's gradient average
then equals the gradient of one process on the whole batch.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch
import torch.distributed as dist


@dataclass
class Dist:
    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0


def setup_distributed() -> Dist:
    """Join the torchrun process group when launched by torchrun (gloo on CPU, nccl on CUDA)."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ:
        return Dist()
    if not dist.is_initialized():
        dist.init_process_group(backend="nccl" if torch.cuda.is_available() else "gloo")
    return Dist(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))


def gather(x: torch.Tensor) -> torch.Tensor:
    """Concatenate a tensor over all ranks along dim 0 (equal sizes), keeping the gradient to the local
    part: the backward of `torch.distributed.nn.functional.all_gather` sums every rank's gradient of
    this rank's slice, so each rank's parameters get the gradient of the global loss."""
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return x
    if x.requires_grad:
        from torch.distributed.nn.functional import all_gather

        return torch.cat(all_gather(x.contiguous()), dim=0)
    parts = [torch.empty_like(x) for _ in range(dist.get_world_size())]
    dist.all_gather(parts, x.contiguous())
    return torch.cat(parts, dim=0)


def any_rank(flag: bool, d: Dist) -> bool:
    """True on every rank when it is true on one (ranks must stop at the same step)."""
    if d.world == 1:
        return flag
    t = torch.tensor([float(flag)])
    dist.all_reduce(t, op=dist.ReduceOp.MAX)
    return bool(t.item())
