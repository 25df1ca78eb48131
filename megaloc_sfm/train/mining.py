"""MSLS hard-place mining with descriptors refreshed by the model being trained.

CliqueMining (Izquierdo & Civera 2024), which the paper samples MSLS with,
mines with the network it trains: the places are described anew now and then,
so that the sub-batches stay hard as the model learns. An ``msls`` entry with
``refresh_every: N`` does that here (see :mod:`.datasets.msls` for the
options): at every refresh iteration :class:`Mining` draws ``refresh_places``
usable places (a pure function of ``(seed, iteration, source index)``),
describes each with the current weights (its first ``refresh_images`` images,
resized square as the training input is, normalised as
:class:`.augment.TrainTransform` does without RandAugment, the model in eval
mode under ``torch.no_grad``, averaged and L2-normalised) and hands them to the
source (:meth:`.datasets.msls.MSLSSource.set_mining`). The descriptors in force
are rounded to float16, so that the checkpoint holds them exactly.

Refresh iterations: ``0, N, 2N, ...``; with a ``descriptors`` file, that file is
in force until ``N`` and the first refresh is at ``N``. A refresh at iteration
``r`` runs before the sub-batches of iteration ``r`` are drawn, with the weights
after ``r`` optimizer steps; its descriptors are in force for iterations ``r``
to the next refresh.

Loader workers: the sub-batches are drawn in DataLoader worker processes
(:mod:`.data`), which prefetch and hold their own copy of the source. Rather
than sending new descriptors to running workers (whose prefetched sub-batches
would then depend on timing), the loader of a mined source is made for one
segment between two refreshes (``loader(..., stop=next refresh)``): it never
prefetches past the segment's end, and the next segment's loader starts its
workers after the refresh, from the source holding the new descriptors. So the
draws of iteration ``it`` depend only on ``(seed, it, descriptors in force at
it)``; restarting the workers costs a second or so per refresh.

torchrun: each rank describes its contiguous share of the drawn places
(:func:`share`) and ``all_gather`` joins the shares in place order, so every
rank mines with the same descriptors.

Resume: each checkpoint carries the descriptors in force (:meth:`Mining.state`,
inside ``training_state.pt``, so that they are saved atomically with the model
and optimizer); a resumed run restores them (:meth:`Mining.restore`), or, when
it resumes at a refresh iteration, refreshes with the checkpoint's weights as
the uninterrupted run did.
"""

from __future__ import annotations

import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .checkpoint import RunFolderError
from .datasets.base import ImageRef, TrainSource
from .datasets.msls import MSLSSource
from .distributed import DistInfo

logger = logging.getLogger(__name__)

MINING_KEY = 1853  # part of the seed of the places drawn for a refresh (apart from the draws)


def refresh_at(step: int, every: int | None, from_file: bool) -> bool:
    """Whether the descriptors are refreshed before the sub-batches of iteration ``step``."""
    if not every:
        return False
    return step % every == 0 and not (from_file and step == 0)


def last_refresh(step: int, every: int | None, from_file: bool) -> int | None:
    """The refresh whose descriptors are in force at iteration ``step`` (None: none yet)."""
    if not every:
        return None
    last = step // every * every
    return None if from_file and last == 0 else last


def next_refresh(step: int, every: int | None) -> int | None:
    """The first refresh iteration after ``step`` (None: never)."""
    return (step // every + 1) * every if every else None


def pick_places(source: MSLSSource, seed: int, step: int, index: int, per_place: int):
    """The places (``[M]`` indices, ascending) that the refresh of iteration ``step`` describes:
    ``refresh_places`` drawn among the usable ones (all when null or not fewer)."""
    usable = source.usable(per_place)
    count = source.conf["refresh_places"]
    if count is None or count >= len(usable):
        return usable.astype(np.int64)
    rng = np.random.default_rng([seed, step, index, MINING_KEY])
    return np.sort(rng.choice(usable, size=count, replace=False)).astype(np.int64)


def share(total: int, rank: int, world: int) -> slice:
    """The contiguous part of ``total`` places that ``rank`` of ``world`` describes."""
    size = math.ceil(total / world)
    return slice(min(rank * size, total), min((rank + 1) * size, total))


class _PlaceImages(torch.utils.data.Dataset):
    """``dataset[i]`` -> (uint8 images ``[k, 3, size, size]`` of place i, errors)."""

    def __init__(self, source: TrainSource, refs: list[list[ImageRef]], size: int) -> None:
        self.source, self.refs, self.size = source, refs, size

    def __len__(self) -> int:
        return len(self.refs)

    def __getitem__(self, i: int) -> tuple[torch.Tensor, list[str]]:
        from ..io.images import ImageReadError
        from .augment import resize_square

        images, errors = [], []
        for ref in self.refs[i]:
            try:
                images.append(resize_square(self.source.load(ref), self.size))
            except ImageReadError as err:
                errors.append(str(err))
        if not images:
            return torch.zeros((0, 3, self.size, self.size), dtype=torch.uint8), errors
        return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).contiguous(), errors


@torch.no_grad()
def describe_places(
    model: torch.nn.Module,
    source: TrainSource,
    refs: list[list[ImageRef]],
    size: int,
    device: torch.device,
    *,
    batch: int = 32,
    workers: int = 0,
    amp: bool = False,
    progress: bool = False,
) -> torch.Tensor:
    """Unit-norm descriptors ``[len(refs), D]`` (float32, on ``device``) of places given by
    their images ``refs``: the mean of the images' descriptors, L2-normalised (a zero row
    for a place none of whose images can be read). Runs ``model`` in eval mode and puts
    it back in the mode it was in."""
    from ..progress import Progress
    from .augment import TrainTransform

    normalise = TrainTransform(enabled=False).to(device)
    per_batch = max(1, batch // max(1, max((len(r) for r in refs), default=1)))
    data = torch.utils.data.DataLoader(
        _PlaceImages(source, refs, size),
        batch_size=per_batch,
        num_workers=workers,
        collate_fn=list,
        generator=torch.Generator().manual_seed(0),  # torch's global random state untouched
    )
    out, unreadable = [], 0
    was_training = model.training
    model.eval()
    bar = Progress(len(refs), f"{source.name} descriptors", "place", progress, log=logger)
    try:
        for items in data:
            images = torch.cat([im for im, _ in items]).to(device)
            unreadable += sum(len(e) for _, e in items)
            x = normalise(images)
            with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
                desc = model(x).float() if len(x) else x.new_zeros((0, 1))
            start = 0
            for im, _ in items:
                mean = desc[start : start + len(im)].mean(0) if len(im) else None
                start += len(im)
                out.append(mean)
            bar.update(len(items))
    finally:
        bar.close()
        model.train(was_training)
    if unreadable:
        logger.warning(
            "%s: %d unreadable image(s) left out of the descriptors", source.name, unreadable
        )
    dim = next((v.numel() for v in out if v is not None), 1)
    rows = [v if v is not None else torch.zeros(dim, device=device) for v in out]
    stacked = torch.stack(rows) if rows else torch.zeros((0, dim), device=device)
    return torch.nn.functional.normalize(stacked, dim=-1)


def gather_shares(local: torch.Tensor, total: int) -> torch.Tensor:
    """Every rank's ``local`` rows (its :func:`share` of ``total``) joined in order
    ``[total, D]`` on every rank; ``local`` itself without a process group."""
    import torch.distributed as dist

    if not (dist.is_available() and dist.is_initialized()) or dist.get_world_size() == 1:
        return local
    world = dist.get_world_size()
    size = math.ceil(total / world)
    dim = torch.tensor([local.shape[1] if len(local) else 0], device=local.device)
    dist.all_reduce(dim, op=dist.ReduceOp.MAX)  # a rank without places knows no D
    padded = local.new_zeros((size, int(dim)))
    padded[: len(local)] = local
    parts = [torch.empty_like(padded) for _ in range(world)]
    dist.all_gather(parts, padded)
    counts = [len(range(total)[share(total, r, world)]) for r in range(world)]
    return torch.cat([part[:n] for part, n in zip(parts, counts, strict=True)])


class Mining:
    """The MSLS sources of a run whose descriptors the model refreshes, and their refreshes."""

    def __init__(
        self, sources: list[TrainSource], conf: dict[str, Any], info: DistInfo, device: torch.device
    ) -> None:
        self.targets = {
            i: s
            for i, s in enumerate(sources)
            if isinstance(s, MSLSSource) and s.conf.get("refresh_every")
        }
        self.conf, self.info, self.device = conf, info, device
        # per source, the refresh in force: (its iteration, pool [M], float16 [M, D])
        self.in_force: dict[int, tuple[int, np.ndarray, np.ndarray]] = {}

    def _every(self, index: int) -> tuple[int | None, bool]:
        source = self.targets.get(index)
        if source is None:
            return None, False
        return source.conf["refresh_every"], source.descriptors is not None

    def stop(self, index: int, step: int) -> int | None:
        """The iteration where the loader of source ``index`` started at ``step`` must end."""
        return next_refresh(step, self._every(index)[0])

    def refresh(self, step: int, model: torch.nn.Module) -> list[int]:
        """Describe the places of the sources due at iteration ``step`` with ``model``;
        returns their indices (their loaders must start again)."""
        done = []
        for i, source in self.targets.items():
            if refresh_at(step, *self._every(i)):
                self._refresh(i, source, step, model)
                done.append(i)
        return done

    def _refresh(self, index: int, source: MSLSSource, step: int, model: torch.nn.Module) -> None:
        from .data import resolve_workers

        tc, info = self.conf["train"], self.info
        t0 = time.perf_counter()
        pool = pick_places(source, self.conf["seed"], step, index, tc["images_per_place"])
        mine = pool[share(len(pool), info.rank, info.world_size)]
        k = source.conf["refresh_images"]
        refs = [source.mining_images(int(p), k) for p in mine]
        local = describe_places(
            model, source, refs, tc["image_size"], self.device,
            batch=tc["places_per_batch"] * tc["images_per_place"],
            workers=resolve_workers(tc["num_workers"]),
            amp=self.device.type == "cuda" and tc["precision"] == "bf16",
            progress=info.is_main,
        )  # fmt: skip
        desc = gather_shares(local, len(pool)).cpu().to(torch.float16).numpy()
        self._set(index, step, pool, desc)
        if info.is_main:
            logger.info(
                "%s: described %d places with the current weights in %.1f s (hard-place "
                "mining from iteration %d)", source.name, len(pool),
                time.perf_counter() - t0, step + 1,
            )  # fmt: skip

    def _set(self, index: int, step: int, pool: np.ndarray, desc16: np.ndarray) -> None:
        self.in_force[index] = (step, pool, desc16)
        self.targets[index].set_mining(pool, desc16.astype(np.float32))

    def state(self) -> dict[int, dict[str, Any]]:
        """The descriptors in force, for the checkpoint: ``{source index: {at, pool [M]
        int64, descriptors [M, D] float16}}``."""
        return {
            i: {"at": at, "pool": torch.from_numpy(pool), "descriptors": torch.from_numpy(desc)}
            for i, (at, pool, desc) in self.in_force.items()
        }  # fmt: skip

    def restore(
        self, saved: dict[int, dict[str, Any]] | None, step: int, where: str | Path
    ) -> None:
        """Put back the descriptors in force at iteration ``step`` from a checkpoint's
        :meth:`state` (``where`` names it); none are needed at a refresh iteration (the
        loop refreshes there) or before the first refresh."""
        for i in self.targets:
            every, from_file = self._every(i)
            last = last_refresh(step, every, from_file)
            if last is None or last == step:
                continue
            entry = (saved or {}).get(i)
            if entry is None or entry.get("at") != last:
                raise RunFolderError(
                    f"{where} holds no {self.targets[i].name} descriptors of the refresh at "
                    f"iteration {last}, which iteration {step} mines with; resume from a "
                    "checkpoint saved with them, or start a new run"
                )
            pool = entry["pool"].numpy().astype(np.int64)
            self._set(i, last, pool, entry["descriptors"].numpy().astype(np.float16))
