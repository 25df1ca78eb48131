"""The two MegaLoc stages of megaloc-sfm, as calls into megaloc_sfm.extract and .pairs."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..config import merge_conf
from ..errors import UserError

logger = logging.getLogger(__name__)


def descriptor_conf(desc: Mapping[str, Any]) -> dict[str, Any]:
    """The extract preset ``desc["preset"]`` with ``desc["conf"]`` merged on top."""
    from .. import extract

    base = extract.get_conf(str(desc.get("preset", "megaloc")))
    return merge_conf(base, desc.get("conf") or {}, "descriptors.conf")


def check_retrieval_conf(
    desc: Mapping[str, Any], pairs_overrides: Mapping[str, Any] | None = None
) -> None:
    """The descriptor (and pairs) settings, devices included, checked before any work."""
    from .. import extract, pairs
    from ..devices import pick_device

    pick_device(extract.get_conf(descriptor_conf(desc))["device"])
    if pairs_overrides is not None:
        pconf = pairs.get_conf(dict(pairs_overrides))
        if pconf["index"] == "torch":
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
) -> dict[str, Any]:
    """MegaLoc global descriptors of ``names`` into ``output`` (hloc layout).

    An existing ``output`` is completed (images already in it are skipped)
    unless ``overwrite`` starts it anew.
    """
    from .. import extract

    conf = descriptor_conf(desc)
    report = extract.run(
        conf,
        images,
        output,
        image_list=list(names),
        weights=weights,
        model=model,
        overwrite=overwrite,
    )
    failed = dict(getattr(report, "failed", {}) or {})
    if failed:
        shown = "; ".join(f"{k}: {v}" for k, v in list(failed.items())[:3])
        raise UserError(f"MegaLoc could not describe {len(failed)} image(s): {shown}")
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
