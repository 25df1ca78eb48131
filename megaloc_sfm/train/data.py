"""Sub-batch loading: one reproducible draw of quadruplets per (iteration, source, rank).

:class:`SubBatches` is a map-style dataset indexed by iteration, so a
``DataLoader`` can decode images in worker processes while every draw stays
a pure function of ``(seed, iteration, source index, rank)``: a resumed or
repeated run sees the same images.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import numpy as np
import torch

from .augment import resize_square
from .datasets.base import TrainSource


class SubBatches(torch.utils.data.Dataset):
    """``dataset[it]`` -> uint8 images ``[places * per_place, 3, size, size]``, place by place."""

    def __init__(
        self,
        source: TrainSource,
        index: int,
        places: int,
        per_place: int,
        size: int,
        seed: int = 0,
        rank: int = 0,
        iterations: int = 1,
    ) -> None:
        self.source, self.index = source, index
        self.places, self.per_place, self.size = places, per_place, size
        self.seed, self.rank, self.iterations = seed, rank, iterations

    def __len__(self) -> int:
        return self.iterations

    def draw(self, it: int) -> list[list]:
        """The quadruplets of iteration ``it`` (image references, no decoding)."""
        rng = np.random.default_rng([self.seed, it, self.index, self.rank])
        return self.source.sample(rng, self.places, self.per_place)

    def __getitem__(self, it: int) -> torch.Tensor:
        groups = self.draw(it)
        images = [resize_square(self.source.load(ref), self.size) for g in groups for ref in g]
        return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()


DEFAULT_MAX_WORKERS = 4


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def resolve_workers(requested: int | None, cap: int = DEFAULT_MAX_WORKERS) -> int:
    """Loader processes: an explicit ``requested`` value as given; ``None`` (the default)
    gives one per available CPU, at most ``cap``."""
    if requested is None:
        return min(cap, available_cpus())
    return int(requested)


def loader(data: SubBatches, start: int, workers: int) -> Iterator[torch.Tensor]:
    """Iterate ``data`` from iteration ``start`` on, decoding in ``workers`` processes."""
    dl = torch.utils.data.DataLoader(
        data,
        batch_size=None,
        sampler=range(start, len(data)),
        num_workers=workers,
        persistent_workers=workers > 0,
        prefetch_factor=2 if workers > 0 else None,
    )
    return iter(dl)
