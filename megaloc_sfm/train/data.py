"""Sub-batch loading: one reproducible draw of quadruplets per (iteration, source, rank).

:class:`SubBatches` is a map-style dataset indexed by iteration, so a
``DataLoader`` can decode images in worker processes while every draw stays
a pure function of ``(seed, iteration, source index, rank)``: a resumed or
repeated run sees the same images.

An image that cannot be read is skipped: the iteration's sub-batch is drawn
again (draw ``attempt`` 1, 2, ... of the same iteration, still reproducible)
and a warning names the file; after :data:`MAX_DRAWS` draws with unreadable
images the run stops with an error naming them. Errors raised in loader
processes come back as data and are raised in the main process as one-line
:class:`DatasetError` messages, without the worker's traceback.
"""

from __future__ import annotations

import logging
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch

from ..devices import available_cpus as available_cpus  # re-exported: data.available_cpus
from ..errors import UserError
from .augment import resize_square
from .datasets.base import DatasetError, TrainSource

logger = logging.getLogger(__name__)

MAX_DRAWS = 20  # draws of one sub-batch before unreadable images stop the run


@dataclass
class Fetched:
    """One sub-batch as loaded in a worker: the images, or the error that stopped it."""

    images: torch.Tensor | None
    skipped: list[str] = field(default_factory=list)  # why images were skipped
    error: str | None = None

    def unwrap(self, reported: set[str] | None = None) -> torch.Tensor:
        """The images (warning once per message in ``reported``), or DatasetError."""
        for why in self.skipped:
            if reported is None or why not in reported:
                logger.warning("%s; skipped (drew another sub-batch)", why)
                if reported is not None:
                    reported.add(why)
        if self.error is not None or self.images is None:
            raise DatasetError(self.error or "no images loaded")
        return self.images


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
        self.unreadable: set[Path] = set()  # files this process could not read

    def __len__(self) -> int:
        return self.iterations

    def draw(self, it: int, attempt: int = 0) -> list[list]:
        """The quadruplets of iteration ``it`` (image references, no decoding); ``attempt``
        > 0 draws again after an unreadable image."""
        key = [self.seed, it, self.index, self.rank] + ([attempt] if attempt else [])
        return self.source.sample(np.random.default_rng(key), self.places, self.per_place)

    def fetch(self, it: int) -> Fetched:
        """The decoded sub-batch of iteration ``it``, redrawn past unreadable images.

        Every draw holding an unreadable image counts towards :data:`MAX_DRAWS`, whether
        the file was found unreadable now or before (then it is not read again), so the
        outcome does not depend on what this process loaded earlier.
        """
        from ..io.images import ImageReadError

        skipped: list[str] = []
        try:
            for attempt in range(MAX_DRAWS):
                refs = [ref for g in self.draw(it, attempt) for ref in g]
                if any(ref.path in self.unreadable for ref in refs):
                    continue
                images = []
                for ref in refs:
                    try:
                        images.append(resize_square(self.source.load(ref), self.size))
                    except ImageReadError as err:  # names the file
                        self.unreadable.add(ref.path)
                        skipped.append(str(err))
                        break
                else:
                    tensor = torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous()
                    return Fetched(tensor, skipped)
        except UserError as err:
            return Fetched(None, skipped, f"{self.source.name}: {err}")
        known = sorted(str(p) for p in self.unreadable)
        listed = ", ".join(known[:3]) + (f" and {len(known) - 3} more" if len(known) > 3 else "")
        return Fetched(
            None,
            skipped,
            f"{self.source.name}: {MAX_DRAWS} draws of the sub-batch of iteration {it + 1} all "
            f"held unreadable images (cannot read image {listed}); remove or replace them",
        )

    def __getitem__(self, it: int) -> torch.Tensor:
        return self.fetch(it).unwrap()


class _Fetching(torch.utils.data.Dataset):
    """``SubBatches.fetch`` as a dataset, so that worker errors come back as data."""

    def __init__(self, data: SubBatches) -> None:
        self.data = data

    def __len__(self) -> int:
        return len(self.data)

    def __getitem__(self, it: int) -> Fetched:
        return self.data.fetch(it)


DEFAULT_MAX_WORKERS = 4


def resolve_workers(requested: int | None, cap: int = DEFAULT_MAX_WORKERS) -> int:
    """Loader processes: an explicit ``requested`` value as given; ``None`` (the default)
    gives one per available CPU, at most ``cap``."""
    if requested is None:
        return min(cap, available_cpus())
    return int(requested)


def loader(
    data: SubBatches | torch.utils.data.Dataset,
    start: int,
    workers: int,
    stop: int | None = None,
) -> Iterator[torch.Tensor]:
    """Iterate ``data`` from iteration ``start`` on, decoding in ``workers`` processes.

    ``stop``: the iteration before which it ends (None: the last), so that nothing after
    it is prefetched (a sub-batch drawn after a refresh of the mining descriptors must be
    drawn by a new loader, see :mod:`.mining`). Raises DatasetError (one line) for a
    sub-batch that could not be loaded. The loader has its own generator, so starting it
    leaves torch's global random state alone.
    """
    total = len(data)  # type: ignore[arg-type]  # torch's Dataset declares no __len__
    end = total if stop is None else min(stop, total)
    dl = torch.utils.data.DataLoader(
        _Fetching(data) if isinstance(data, SubBatches) else data,
        batch_size=None,
        sampler=range(start, end),
        num_workers=workers,
        persistent_workers=workers > 0,
        prefetch_factor=2 if workers > 0 else None,
        collate_fn=_keep,
        generator=torch.Generator().manual_seed(data.seed if isinstance(data, SubBatches) else 0),
    )
    reported: set[str] = set()
    for item in dl:
        yield item.unwrap(reported) if isinstance(item, Fetched) else item


def _keep(item: object) -> object:
    """The loader's collate function: sub-batches arrive whole (``batch_size=None``)."""
    return item
