"""Stage: images -> MegaLoc global descriptors in hloc's HDF5 layout.

Presets (hloc style, each carrying its output name):

- ``megaloc`` (default): every image resized to 322x322, the paper's inference size.
- ``megaloc-<N>``: square N x N (N a multiple of 14, e.g. ``megaloc-224``).
- ``megaloc-max<N>``: aspect ratio kept, long side N (hloc's ``resize_max``;
  images are only shrunk unless ``resize_force``), both sides rounded to
  multiples of 14.
- ``<preset>-fast`` (e.g. ``megaloc-fast``): the same sizes, faster for large photos
  (``preprocessing.resize_uint8`` and ``jpeg_draft``; not bit-identical).

Resizing is bilinear and antialiased on the RGB image in float [0, 1] (on the
8-bit image with ``resize_uint8``), then ImageNet normalisation. The file layout,
attributes and crash-safety: :mod:`megaloc_sfm.io.h5`, :mod:`megaloc_sfm.extract_io`.

Several processes (``torchrun``): with ``RANK``/``WORLD_SIZE`` set (or
``shard=(rank, world_size)``), a process takes ``images[rank::world_size]`` of
the sorted names and writes ``FILE.rank{rank}-of-{world_size}.h5`` next to
``FILE.h5`` (join them with ``megaloc-merge``); it uses ``cuda:LOCAL_RANK``.
"""

from __future__ import annotations

import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F
from torch.utils.data import DataLoader

from .config import ConfigError
from .devices import available_cpus
from .extract_conf import (
    confs,
    default_conf,
    get_conf,
    load_image,
    preprocess,
    target_size,
)
from .extract_env import (
    PRECISIONS,
    ExtractError,
    autocast_for,
    cast_for_autocast,
    check_output,
    eval_mode,
    file_attrs,
    fingerprint,
    pick_device,
    shard_from_env,
)
from .extract_io import (
    HINT,
    DescriptorWriter,
    check_compatible,
    journal_dir,
    precheck,
    release_inherited_locks,
    shard_path,
)
from .extract_plan import fold_left_journal, foreign_entries, pending, plan
from .io.h5 import list_names, read_attrs, read_fingerprints
from .io.images import ImageReadError, list_images
from .io.pixels import max_pixels
from .progress import Progress

__all__ = [
    "PRECISIONS",
    "ExtractError",
    "ExtractReport",
    "confs",
    "default_conf",
    "get_conf",
    "load_image",
    "main",
    "pending",
    "preprocess",
    "run",
    "target_size",
]

logger = logging.getLogger(__name__)


@dataclass
class ExtractReport:
    """What one run did. ``extracted``/``skipped`` are names; ``failed`` maps name -> reason.

    ``changed``: names that were in the file but whose image file changed since
    (size or modification time); they are extracted again (and in ``extracted``).
    """

    output: Path
    extracted: list[str] = field(default_factory=list)
    skipped: list[str] = field(default_factory=list)
    failed: dict[str, str] = field(default_factory=dict)
    changed: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.failed


class ImageDataset(torch.utils.data.Dataset):
    """Reads and preprocesses images; a failure becomes an item with its reason.

    Items: ``(name, tensor [3, H, W] or None, (w, h) of the original, error or "")``.
    """

    def __init__(self, root: Path, names: Sequence[str], conf: Mapping[str, Any]) -> None:
        self.root, self.names, self.prep = Path(root), list(names), dict(conf["preprocessing"])

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, i: int) -> tuple[str, torch.Tensor | None, tuple[int, int], str]:
        name = self.names[i]
        try:
            tensor, size = load_image(self.root / name, self.prep)
        except ImageReadError as err:
            return name, None, (0, 0), str(err)
        return name, tensor, size, ""


def _worker_init(_: int) -> None:
    torch.set_num_threads(1)
    # A forked worker shares the writer's lock; drop it so that a killed run's orphaned
    # workers cannot keep the next run out.
    release_inherited_locks()


def run(
    conf: str | Mapping[str, Any] | None,
    image_dir: str | Path,
    output: str | Path,
    *,
    image_list: str | Path | Sequence[str] | None = None,
    weights: str | Path | None = None,
    model: torch.nn.Module | None = None,
    weights_info: Any = None,
    overwrite: bool = False,
    shard: tuple[int, int] | None = None,
) -> ExtractReport:
    """Extract the descriptors of every image not yet in ``output``.

    Args:
        conf: a preset name or a conf dict (see ``default_conf``).
        image_dir: the image folder; ``image_list`` restricts it.
        output: the HDF5 file (created, or completed when it exists).
        weights: checkpoint path (else ``$MEGALOC_WEIGHTS``, then the hub).
        model: an already loaded MegaLoc (used on its own device); then
            ``weights_info`` (a WeightsInfo), or ``model.weights_info``, says
            which weights it holds. Without either, weights are not checked.
        overwrite: start the file anew instead of completing it.
        shard: ``(rank, world_size)``; None reads torchrun's ``RANK``/``WORLD_SIZE``.
    Returns:
        an ExtractReport; failures (unreadable images) are listed, not raised.
    """
    conf = get_conf(conf)
    check_output(output)
    max_pixels()  # a bad $MEGALOC_SFM_MAX_PIXELS is refused here, not in a worker
    image_dir, output = Path(image_dir), Path(output)
    names = list_images(image_dir, image_list)  # refuses whitespace names before any work
    rank, world, local = shard_from_env() if shard is None else (shard[0], shard[1], shard[0])
    out = shard_path(output, rank, world) if world > 1 else output
    check_output(out)
    if out.is_symlink():  # update the file the link points to, keep the link
        out = out.resolve()
        check_output(out)
    names = names[rank::world]
    if world > 1:
        logger.info("rank %d of %d (LOCAL_RANK %d): %d image(s) -> %s", rank, world, local,
                    len(names), out)  # fmt: skip
    device = (
        next(model.parameters()).device if model is not None else pick_device(conf["device"], local)
    )
    autocast_for(conf["precision"], device)  # unsupported precision: refused before any work
    current = {n: fingerprint(image_dir / n) for n in names}
    if not overwrite:  # other preprocessing/model: refused before the weights are loaded
        cheap = file_attrs(conf, None)
        precheck(out, cheap)
        if world > 1:
            precheck(output, cheap)
        merged = output if world > 1 else None
        if model is None and journal_dir(out).exists():  # a killed run: no model needed to fold
            fold_left_journal(out)
        if model is None and not pending(out, image_dir, names, merged, current):
            return _nothing_to_do(conf, out if out.is_file() else output, names, weights)
    if model is None:
        from .weights import load_megaloc

        model, weights_info = load_megaloc(weights, device=device)
        cast_for_autocast(model, conf["precision"])  # our own copy: cast once, not per batch
    elif weights_info is None:
        weights_info = getattr(model, "weights_info", None)
        if weights_info is None:
            logger.warning("model passed without weights_info: weights are not recorded/checked")
    attrs = file_attrs(conf, weights_info)
    attrs["image_root"] = str(image_dir.resolve())
    if world > 1:
        attrs["shard"] = f"{rank}/{world}"
    writer = DescriptorWriter(out, attrs, fold_every=conf["fold_every"], overwrite=overwrite)
    done = writer.open()
    try:
        recorded = read_fingerprints(out) if done else {}
        if world > 1 and output.exists() and not overwrite:
            # names of an earlier merged file count as done
            check_compatible(output, read_attrs(output), attrs, HINT)
            done |= set(list_names(output))
            recorded = {**read_fingerprints(output), **recorded}
    except BaseException:
        writer.close()
        raise
    report = ExtractReport(output=out)
    foreign = foreign_entries(out, done, recorded)
    report.changed, report.skipped, todo = plan(names, done, recorded, current, foreign)
    if report.skipped:
        logger.info("%d image(s) already in %s are skipped", len(report.skipped), out)
    if report.changed:
        logger.info(
            "%d image(s) in %s changed since extracted (size or modification time): extracted "
            "again, their descriptors replaced",
            len(report.changed),
            out,
        )
    try:
        if todo:
            _extract(conf, model, device, image_dir, todo, current, writer, report)
    finally:
        writer.close()
    _summary(report, len(names))
    return report


def _nothing_to_do(
    conf: Mapping[str, Any], out: Path, names: Sequence[str], weights: str | Path | None
) -> ExtractReport:
    """Every image is in ``out``: report it without loading the model.

    Weights given explicitly (``weights`` or ``$MEGALOC_WEIGHTS``) are still compared
    with the file's (by SHA-256); weights from the hub are not looked up.
    """
    from .weights import ENV_VAR, resolve_weights

    if weights or os.environ.get(ENV_VAR):
        check_compatible(out, read_attrs(out), file_attrs(conf, resolve_weights(weights)), HINT)
    logger.info("every image is already in %s: nothing to extract, model not loaded", out)
    report = ExtractReport(output=out, skipped=list(names))
    _summary(report, len(names))
    return report


NON_FINITE = (
    "the model gave NaN or infinite values (not stored): check the weights file, or extract "
    "with --precision fp32 (this run: {precision})"
)


def _extract(
    conf: Mapping[str, Any],
    model: torch.nn.Module,
    device: torch.device,
    image_dir: Path,
    todo: list[str],
    fingerprints: Mapping[str, tuple[int, int]],
    writer: DescriptorWriter,
    report: ExtractReport,
) -> None:
    """Read, batch by network input size, describe and journal ``todo``.

    ``fingerprints``: name -> ``(size, mtime_ns)`` of its file, recorded with the descriptor.
    """
    workers = min(int(conf["num_workers"]), len(todo))
    cpus = available_cpus()
    if workers > cpus:  # torch warns (twice) and the extra workers only compete for the cores
        logger.info("num_workers %d > the %d CPU(s) this process may use: %d", workers, cpus, cpus)
        workers = cpus
    logger.info("Describing %d image(s) on %s (%s)", len(todo), device, conf["precision"])
    loader = DataLoader(
        ImageDataset(image_dir, todo, conf),
        batch_size=None,  # one image per item; batches are formed by size below
        shuffle=False,
        num_workers=workers,
        worker_init_fn=_worker_init if workers else None,
        pin_memory=device.type == "cuda",
        persistent_workers=False,
    )
    bs = int(conf["batch_size"])
    buckets: dict[tuple[int, int], list[tuple[str, torch.Tensor, tuple[int, int]]]] = {}

    def flush(key: tuple[int, int]) -> None:
        items = buckets.pop(key)
        x = torch.stack([t for _, t, _ in items]).to(device, non_blocking=True)
        with torch.inference_mode(), autocast_for(conf["precision"], device):
            y = model(x)
        y = y.float()
        if conf["precision"] != "fp32":
            y = F.normalize(y, dim=-1)
        desc = y.cpu().numpy().astype(np.float16 if conf["as_half"] else np.float32)
        ok = np.isfinite(desc).all(axis=1)  # NaN/inf: damaged weights or a precision overflow
        for (name, _, _), good in zip(items, ok, strict=True):
            if not good:
                why = NON_FINITE.format(precision=conf["precision"])
                logger.warning("%s: %s", name, why)
                report.failed[name] = why
        kept = [it for it, good in zip(items, ok, strict=True) if good]
        batch = [n for n, _, _ in kept]
        fps = np.array([fingerprints[n] for n in batch], dtype=np.int64).reshape(-1, 2)
        writer.add(batch, desc[ok], np.array([s for _, _, s in kept]).reshape(-1, 2), fps)
        report.extracted.extend(batch)
        bar.update(len(items))

    bar = Progress(len(todo), "megaloc-extract", "img", log=logger)
    with bar, eval_mode(model):  # a model given in training mode: its dropout would noise them
        for name, tensor, size, error in loader:
            if tensor is None:
                logger.warning("%s: no descriptor", error)
                report.failed[name] = error
                bar.update(1)
                continue
            key = (int(tensor.shape[-2]), int(tensor.shape[-1]))
            buckets.setdefault(key, []).append((name, tensor, (int(size[0]), int(size[1]))))
            if len(buckets[key]) >= bs:
                flush(key)
            elif sum(map(len, buckets.values())) >= 4 * bs:  # many sizes: bound the memory
                flush(max(buckets, key=lambda k: len(buckets[k])))
        for key in list(buckets):
            flush(key)


def _summary(report: ExtractReport, total: int) -> None:
    changed = f" ({len(report.changed)} changed since extracted)" if report.changed else ""
    logger.info(
        "%s: %d extracted%s, %d already there, %d failed (of %d)",
        report.output,
        len(report.extracted),
        changed,
        len(report.skipped),
        len(report.failed),
        total,
    )
    if report.failed:
        logger.error(
            "%d image(s) could not be read and have no descriptor:\n  %s",
            len(report.failed),
            "\n  ".join(r for _, r in sorted(report.failed.items())),  # r names the file
        )


def main(
    conf: str | Mapping[str, Any] | None,
    image_dir: str | Path,
    output: str | Path | None = None,
    *,
    export_dir: str | Path | None = None,
    feature_path: str | Path | None = None,
    as_half: bool | None = None,
    **kwargs: Any,
) -> Path:
    """hloc's ``main(conf, image_dir, export_dir)``: :func:`run`, returning the file written.

    ``output`` is the descriptor file (a name ending with ``.h5``/``.hdf5``), or else
    a folder, made if missing, as hloc's ``export_dir``: the file is then
    ``output / (conf["output"] + ".h5")``, e.g. ``global-feats-megaloc.h5``, as hloc
    names its exports. hloc's keywords work too: ``export_dir`` (that folder),
    ``feature_path`` (that file; it wins over ``export_dir``, as in hloc) and ``as_half``
    (the conf's ``as_half``: float16 descriptors; hloc's default is True, this conf's
    False). Other keyword arguments are :func:`run`'s.
    """
    conf = get_conf(conf)
    if as_half is not None:
        conf = get_conf({**conf, "as_half": as_half})
    if output is not None and (export_dir is not None or feature_path is not None):
        raise ConfigError("extract.main: give output, or hloc's export_dir or feature_path")
    if feature_path is not None:
        check_output(feature_path, "feature_path")
        return run(conf, image_dir, feature_path, **kwargs).output
    if export_dir is not None:
        output = Path(export_dir) / f"{conf['output']}.h5"
    if output is None:
        raise ConfigError(
            "extract.main needs output: the descriptor file (.h5) or a folder for it "
            "(or hloc's export_dir / feature_path)"
        )
    raw = os.fspath(output)
    path = Path(raw)
    named_file = path.suffix.lower() in (".h5", ".hdf5") or (path.exists() and not path.is_dir())
    if raw.endswith(("/", os.sep)) or path.is_dir() or not named_file:
        output = Path(raw) / f"{conf['output']}.h5"
        logger.info("output %s is a folder: writing %s", raw, output)
    check_output(output, "output")
    return run(conf, image_dir, output, **kwargs).output
