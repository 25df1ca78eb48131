"""The two MegaLoc stages of megaloc-sfm, as calls into megaloc_sfm.extract and .pairs."""

from __future__ import annotations

import logging
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

from ..config import ConfigError, merge_conf
from ..errors import UserError
from .checks import boolean, integer, number

logger = logging.getLogger(__name__)


def descriptor_conf(desc: Mapping[str, Any]) -> dict[str, Any]:
    """The extract preset ``desc["preset"]`` with ``desc["conf"]`` merged on top."""
    from .. import extract

    base = extract.get_conf(str(desc.get("preset", "megaloc")))
    return merge_conf(base, desc.get("conf") or {}, "descriptors.conf")


def checked_descriptor_conf(desc: Mapping[str, Any]) -> dict[str, Any]:
    """The extract conf of ``desc``, every value checked; errors name ``descriptors.*``."""
    from .. import extract

    preset = desc.get("preset", "megaloc")
    if not isinstance(preset, str):
        raise ConfigError(f"option 'descriptors.preset' must be a preset name; got {preset!r}")
    try:
        base = extract.get_conf(preset)
    except ConfigError as err:
        raise ConfigError(f"option 'descriptors.preset': {err}") from None
    overrides = desc.get("conf") or {}
    if isinstance(overrides, Mapping) and "output" in overrides:
        raise ConfigError(
            "option 'descriptors.conf.output' is not read: the descriptor file's name is set "
            "by the pipeline (global-feats-*.h5 in the outputs folder); leave it out"
        )
    conf = merge_conf(base, overrides, "descriptors.conf")
    for key, low in (("batch_size", 1), ("num_workers", 0), ("fold_every", 1)):
        integer(conf[key], f"descriptors.conf.{key}", low)
    boolean(conf["as_half"], "descriptors.conf.as_half")
    return _named(extract.get_conf, conf, "descriptors.conf")


def checked_pairs_conf(overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """megaloc_sfm.pairs' conf with ``overrides``, every value checked; errors name ``pairs.*``."""
    from .. import pairs

    conf = merge_conf(pairs.default_conf, overrides or {}, "pairs")
    if conf["min_score"] is not None:
        number(conf["min_score"], "pairs.min_score")
    for key, low in (("num", 0), ("sequential", 0), ("nprobe", 1)):
        integer(conf[key], f"pairs.{key}", low)
    number(conf["memory_budget_mb"], "pairs.memory_budget_mb", above=0)
    if conf["unique"] is not None:
        boolean(conf["unique"], "pairs.unique")
    return _named(pairs.get_conf, conf, "pairs")


def _named(get_conf: Callable[[dict[str, Any]], dict[str, Any]], conf: dict, where: str) -> dict:
    """``get_conf(conf)`` whose errors name ``where`` (its own say ``conf.``)."""
    try:
        return get_conf(conf)
    except ConfigError as err:
        msg = str(err)
        if where == "pairs":  # megaloc_sfm.pairs names its keys conf.KEY
            msg = msg.replace("conf.", "pairs.")
        raise ConfigError(msg if where in msg else f"{where}: {msg}") from None
    except (TypeError, ValueError) as err:  # a value of the wrong type that get_conf trips on
        raise ConfigError(f"option '{where}' holds a value of the wrong type: {err}") from None


def check_retrieval_conf(
    desc: Mapping[str, Any],
    pairs_overrides: Mapping[str, Any] | None = None,
    devices: bool = True,
) -> None:
    """The descriptor (and pairs) settings checked before any work.

    ``devices``: also refuse a device this machine lacks (when the stages will run).
    """
    from ..devices import pick_device

    dconf = checked_descriptor_conf(desc)
    if devices:
        pick_device(dconf["device"])
    if pairs_overrides is not None:
        pconf = checked_pairs_conf(pairs_overrides)
        if devices and pconf["index"] == "torch":
            pick_device(pconf["device"])


def megaloc_descriptors(
    desc: Mapping[str, Any],
    images: Path,
    names: Sequence[str],
    output: Path,
    *,
    weights: str | Path | None = None,
    model: Any | None = None,
    overwrite: bool = False,
    own: bool = False,
) -> dict[str, Any]:
    """MegaLoc global descriptors of ``names`` into ``output`` (hloc layout).

    An existing ``output`` is completed (images already in it are skipped, changed
    ones redone) unless ``overwrite`` starts it anew. ``own``: the file is the
    pipeline's own, so one made with other settings or weights is started anew
    instead of refused.
    """
    from .. import extract
    from ..extract_io import IncompatibleFileError

    conf = descriptor_conf(desc)

    def run(fresh: bool) -> Any:
        return extract.run(
            conf,
            images,
            output,
            image_list=list(names),
            weights=weights,
            model=model,
            overwrite=fresh,
        )

    try:
        report = run(overwrite)
    except IncompatibleFileError:
        if overwrite or not own:
            raise
        logger.warning(
            "%s was made with other descriptor settings or weights by an earlier run of this "
            "pipeline: starting it anew",
            output,
        )
        report = run(True)
    failed = dict(getattr(report, "failed", {}) or {})
    if failed:
        shown = "; ".join(f"{k}: {v}" for k, v in list(failed.items())[:3])
        more = f" (and {len(failed) - 3} more)" if len(failed) > 3 else ""
        raise UserError(
            f"MegaLoc could not describe {len(failed)} image(s) of {images}: {shown}{more}. "
            "Replace or remove these files, or leave them out with --image-list (the images "
            "to use, one name per line)"
        )
    return {"extracted": len(report.extracted), "skipped": len(report.skipped)}


def megaloc_pairs(
    overrides: Mapping[str, Any], descriptors: Path, names: Sequence[str], num: int, output: Path
) -> Path:
    """Top-``num`` MegaLoc neighbours of every image among ``names`` (self excluded)."""
    from .. import pairs

    conf = merge_conf(pairs.default_conf, {"num": int(num), "unique": True}, "pairs")
    conf = merge_conf(conf, overrides or {}, "pairs")
    if len(names) < 2:
        raise UserError("megaloc retrieval needs at least two images")
    return pairs.main(
        conf, descriptors, output, overwrite=True, query_list=list(names), db_list=list(names)
    )


def file_pairs(path: Path, names: Sequence[str]) -> list[tuple[str, str]]:
    """The pairs of a user's pairs file among ``names``, self pairs and repeats dropped.

    Raises:
        UserError: the file cannot be read, names an image not among ``names``, or holds no
            pair of two images.
    """
    from ..io.pairs import PairsFileError, read_pairs
    from .matching import unique_pairs

    try:
        pairs = [(str(a), str(b)) for a, b in read_pairs(Path(path))]
    except (OSError, UnicodeDecodeError, PairsFileError) as err:
        raise UserError(f"cannot read the pairs file {path} (pairs_file): {err}") from None
    known = set(names)
    unknown = sorted({n for pair in pairs for n in pair if n not in known})
    if unknown:
        more = f" and {len(unknown) - 5} more" if len(unknown) > 5 else ""
        raise UserError(
            f"the pairs file {path} names {len(unknown)} image(s) not among the images "
            f"(--images / --image-list): {', '.join(unknown[:5])}{more}; its names must be "
            "paths relative to the image folder, as megaloc-pairs and hloc write them"
        )
    kept = unique_pairs(pairs)
    if not kept:
        raise UserError(f"the pairs file {path} holds no pair of two different images")
    return kept
