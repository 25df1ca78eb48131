"""MegaLoc descriptors of megaloc-localize's reference and query images, cached and kept current.

Both caches are completed by megaloc_sfm.extract's own resume logic: an image
whose file changed (size or mtime) since it was described is described again,
and a file made with another preset or other weights is never added to. The
query cache (beside ``--output``) and a reference cache in the model folder are
this command's own: one made with other settings is started anew. megaloc-sfm's
``global-feats-megaloc.h5`` beside the model is used only when it matches the
preset and the weights; otherwise the reference images are described into the
model folder instead, leaving megaloc-sfm's file as it is.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError
from .retrieval_stages import descriptor_conf
from .weights_id import recorded_weights, weights_identity

logger = logging.getLogger(__name__)

REF_DESCRIPTORS = "global-feats-megaloc.h5"


class DescriptorMismatchError(UserError):
    """Reference and query descriptors that cannot be compared (other weights)."""


class LazyModel:
    """MegaLoc loaded on first use only (nothing is loaded when every descriptor is cached)."""

    def __init__(
        self, desc: Mapping[str, Any], weights: str | Path | None, model: Any | None
    ) -> None:
        self.desc, self.weights, self.model = desc, weights, model
        self.info = getattr(model, "weights_info", None) if model is not None else None

    def get(self) -> tuple[Any, Any]:
        if self.model is None:
            from .. import extract
            from ..weights import load_megaloc

            device = extract.pick_device(descriptor_conf(self.desc)["device"])
            self.model, self.info = load_megaloc(self.weights, device=device)
        return self.model, self.info


@dataclass
class Cache:
    """One descriptor file: the images it holds and whether it is this command's own."""

    path: Path
    image_dir: Path
    names: list[str]
    own: bool


def _fits(path: Path, conf: Mapping[str, Any], ident: str | None) -> bool:
    """Whether ``path`` (if it exists) was made with ``conf``'s preprocessing and these weights."""
    if not path.exists():
        return True
    from ..extract_env import file_attrs
    from ..extract_io import differences
    from ..io.h5 import DescriptorFileError, read_attrs

    try:
        attrs = read_attrs(path)
    except DescriptorFileError:
        return False
    recorded = str(attrs.get("weights_sha256") or "")
    if ident and recorded and ident != recorded:
        return False
    return not differences(attrs, file_attrs(conf, None))


def _complete(cache: Cache) -> bool:
    """Every name is in the file, recorded with its image file's current size and mtime."""
    from ..extract import pending

    return not pending(cache.path, cache.image_dir, cache.names)


def reference_cache(
    reference: Path,
    conf: Mapping[str, Any],
    ident: str | None,
    ref_images: Path,
    db_names: Sequence[str],
) -> Path:
    """megaloc-sfm's descriptor file beside the model if it fits and is current, else one in
    the model folder (megaloc-sfm's file is never written here: it stays in step with its run).
    """
    beside = reference.parent / REF_DESCRIPTORS
    own = reference / REF_DESCRIPTORS
    if beside.is_file():
        if not _fits(beside, conf, ident):
            why = "was made with another preset or other weights"
        elif not _complete(Cache(beside, Path(ref_images), list(db_names), own=False)):
            why = "lacks some reference images or describes other versions of them"
        else:
            return beside
        logger.info("%s %s: the reference images are described into %s", beside, why, own)
    return own


def describe_both(
    desc: Mapping[str, Any],
    reference: Path,
    ref_images: Path,
    db_names: Sequence[str],
    query_dir: Path,
    query_names: Sequence[str],
    query_cache: Path,
    *,
    weights: str | Path | None = None,
    model: Any | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(reference descriptors [Nd, D], query descriptors [Nq, D])``, from current caches.

    The model is loaded once, and only when a cache lacks an image or holds a
    stale one.
    """
    from ..io.h5 import read_descriptors

    conf = descriptor_conf(desc)
    ident, _ = weights_identity(weights, model)
    ref_path = reference_cache(reference, conf, ident, ref_images, db_names)
    caches = [
        Cache(ref_path, Path(ref_images), list(db_names), own=ref_path.parent == reference),
        Cache(Path(query_cache), Path(query_dir), list(query_names), own=True),
    ]
    net = LazyModel(desc, weights, model)
    for cache in caches:
        _update(cache, conf, ident, net)
    got = [recorded_weights(c.path) for c in caches]
    if got[0] and got[1] and got[0] != got[1]:
        raise DescriptorMismatchError(
            f"{caches[0].path} and {caches[1].path} hold descriptors of different MegaLoc "
            f"weights (sha256 {got[0][:12]}... and {got[1][:12]}...); pass the --weights the "
            "reference was described with"
        )
    _, db = read_descriptors(caches[0].path, caches[0].names)
    _, q = read_descriptors(caches[1].path, caches[1].names)
    return db, q


def _update(cache: Cache, conf: Mapping[str, Any], ident: str | None, net: LazyModel) -> None:
    """Bring one cache up to date (its own cache is started anew when made otherwise)."""
    from .. import extract
    from ..extract_io import IncompatibleFileError

    fresh = cache.own and not _fits(cache.path, conf, ident)
    if fresh:
        logger.info("%s was made with other settings or weights: started anew", cache.path)
    elif _complete(cache):
        return
    model, info = net.get()

    def run(overwrite: bool) -> Any:
        return extract.run(
            conf,
            cache.image_dir,
            cache.path,
            image_list=cache.names,
            model=model,
            weights_info=info,
            overwrite=overwrite,
        )

    try:
        report = run(fresh)
    except IncompatibleFileError:
        if not cache.own or fresh:
            raise
        logger.info("%s was made with other weights: started anew", cache.path)
        report = run(True)
    if report.failed:
        shown = "; ".join(f"{k}: {v}" for k, v in list(report.failed.items())[:3])
        raise UserError(
            f"MegaLoc could not describe {len(report.failed)} image(s) of {cache.image_dir}: "
            f"{shown}"
        )
