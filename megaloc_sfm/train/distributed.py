"""torch.distributed helpers: one process per GPU (torchrun), gradients averaged by hand.

Each rank draws its own sub-batches (its seed includes the rank), runs the
per-sub-batch backward passes locally, then :func:`average_gradients`
all-reduces the accumulated gradients once per iteration, so every rank makes
the same optimizer step. The environment is read only when :func:`setup` is
called.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass

import torch
import torch.distributed as dist

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return dist.is_available() and dist.is_initialized()


def setup(device_type: str) -> DistInfo:
    """Join the process group when launched by torchrun (WORLD_SIZE set), else single process."""
    if "WORLD_SIZE" not in os.environ or dist.is_initialized():
        if dist.is_initialized():
            return DistInfo(
                dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0))
            )
        return DistInfo()
    backend = "nccl" if device_type == "cuda" else "gloo"
    dist.init_process_group(backend)
    info = DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", 0)))
    logger.info("rank %d of %d (%s)", info.rank, info.world_size, backend)
    return info


def teardown() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.destroy_process_group()


def broadcast_parameters(params: list[torch.nn.Parameter]) -> None:
    """Give every rank rank 0's values (no-op without a process group)."""
    if dist.is_available() and dist.is_initialized():
        for p in params:
            dist.broadcast(p.data, src=0)


def average_gradients(params: list[torch.nn.Parameter], bucket: int = 1 << 24) -> None:
    """All-reduce and average ``.grad`` of ``params`` over ranks, in flat buckets.

    ``bucket`` is the number of values per all-reduce (a tensor larger than
    that goes alone), which bounds the extra memory.
    """
    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return
    grads = [p.grad for p in params if p.grad is not None]
    world = dist.get_world_size()
    group: list[torch.Tensor] = []
    size = 0
    for g in [*grads, None]:
        if g is not None and (not group or size + g.numel() <= bucket):
            group.append(g)
            size += g.numel()
            continue
        if group:
            flat = torch.cat([x.reshape(-1) for x in group])
            dist.all_reduce(flat)
            flat /= world
            offset = 0
            for x in group:
                x.copy_(flat[offset : offset + x.numel()].view_as(x))
                offset += x.numel()
        group, size = ([g], g.numel()) if g is not None else ([], 0)


def reduce_mean(value: float, device: torch.device) -> float:
    """Mean of a scalar over ranks (for logs)."""
    return reduce_means([value], device)[0]


def reduce_means(values: list[float], device: torch.device) -> list[float]:
    """Means of several scalars over ranks, in one all-reduce (for logs)."""
    if not (dist.is_available() and dist.is_initialized()):
        return list(values)
    t = torch.tensor(values, device=device, dtype=torch.float64)
    dist.all_reduce(t)
    return [float(v) / dist.get_world_size() for v in t.tolist()]


def barrier() -> None:
    if dist.is_available() and dist.is_initialized():
        dist.barrier()
