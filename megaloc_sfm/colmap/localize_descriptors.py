"""MegaLoc descriptors of megaloc-localize's reference and query images, cached and kept current.

Both caches are completed by megaloc_sfm.extract's own resume logic: an image
whose file changed (size or mtime) since it was described is described again,
and a file made with another preset or other weights is never added to. The
query cache (beside ``--output``) and a reference cache in the model folder are
kept where this command keeps its own; a file there that it created (its
``created_for`` attribute says ``megaloc-localize``) is started anew when made
with other settings. One that it did not create (the user's own) is replaced
only with ``--overwrite``; without, the run is refused, naming what differs.
megaloc-sfm's ``global-feats-megaloc.h5`` beside the model is used only when it
matches the preset and the weights; otherwise the reference images are described
into the model folder instead, leaving megaloc-sfm's file as it is.

A cache is marked as this command's once it exists; until then a small
``FILE.megaloc-localize-creating`` file beside it says so (a run killed while
creating the cache leaves it, and the next run completes and marks the cache).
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
OWNER_ATTR = "created_for"  # the attribute of the caches this command created...
OWNER = "megaloc-localize"  # ... and its value
CREATING_SUFFIX = ".megaloc-localize-creating"  # beside a cache being created


class DescriptorMismatchError(UserError):
    """Reference and query descriptors that cannot be compared (other weights)."""


class ForeignCacheError(UserError):
    """A descriptor file where a cache is kept that this command did not create."""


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


def _differences(path: Path, conf: Mapping[str, Any], ident: str | None) -> list[str]:
    """How ``path`` differs from a file of ``conf``'s preprocessing and the weights ``ident``
    (SHA-256, None: unknown), described; [] when it fits or is missing."""
    if not path.exists():
        return []
    from ..extract_env import file_attrs
    from ..extract_io import differences
    from ..io.h5 import DescriptorFileError, read_attrs

    try:
        attrs = read_attrs(path)
    except DescriptorFileError as err:
        return [f"not a readable HDF5 file ({err.__cause__ or err})"]
    why = differences(attrs, file_attrs(conf, None))
    recorded = str(attrs.get("weights_sha256") or "")
    if ident and recorded and ident != recorded:
        why.append(f"weights: sha256 {recorded[:12]}... in the file, {ident[:12]}... now")
    return why


def _fits(path: Path, conf: Mapping[str, Any], ident: str | None) -> bool:
    """Whether ``path`` (if it exists) was made with ``conf``'s preprocessing and these weights."""
    return not _differences(path, conf, ident)


def _creating(path: Path) -> Path:
    """The mark of a cache being created: ``FILE.megaloc-localize-creating``."""
    return path.with_name(path.name + CREATING_SUFFIX)


def created_here(path: Path) -> bool:
    """Whether this command created the cache ``path`` (its attribute, or the mark of a
    creation that was cut short)."""
    from ..io.h5 import DescriptorFileError, read_attrs

    if _creating(path).exists():
        return True
    try:
        return read_attrs(path).get(OWNER_ATTR) == OWNER
    except DescriptorFileError:
        return False


def _settle(path: Path) -> None:
    """Once ``path`` exists: mark it as this command's cache and drop its creation mark.

    A mark without its file stays (a creation cut short before the file was first
    written: the journal it left is folded into the file by the next run).
    """
    import h5py

    if not (_creating(path).exists() and path.is_file()):
        return
    with h5py.File(path, "a") as fd:
        fd.attrs[OWNER_ATTR] = OWNER
    _creating(path).unlink(missing_ok=True)


def _may_replace(path: Path, why: str, overwrite: bool) -> None:
    """Refuse (one line) to start anew a file this command did not create, unless ``overwrite``."""
    if overwrite or created_here(path):
        return
    raise ForeignCacheError(
        f"{path} was not written by megaloc-localize and differs from what this run would "
        f"write ({why}); pass --overwrite to replace it, or move it away"
    )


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
    overwrite: bool = False,
    query_failures: dict[str, str] | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``(reference descriptors [Nd, D], query descriptors [Nq, D])``, from current caches.

    The model is loaded once, and only when a cache lacks an image or holds a
    stale one. ``overwrite``: replace a file that this command did not create
    where it keeps a cache, when made with other settings (else ForeignCacheError).

    A reference image MegaLoc cannot describe (unreadable, damaged) is an error (UserError
    naming it): the reference is the map. So is a query's, unless ``query_failures`` is
    given: then each such query goes into it (name -> reason, the reason naming the file)
    and the query descriptors are the others', in ``query_names``' order.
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
        failed = _update(cache, conf, ident, net, overwrite)
        if failed and cache is caches[1] and query_failures is not None:
            query_failures.update(failed)  # each fails alone: localize logs it
            cache.names = [n for n in cache.names if n not in failed]
        elif failed:
            raise UserError(_not_described(cache, failed, reference=cache is caches[0]))
    got = [recorded_weights(c.path) for c in caches]
    if got[0] and got[1] and got[0] != got[1]:
        raise DescriptorMismatchError(
            f"{caches[0].path} and {caches[1].path} hold descriptors of different MegaLoc "
            f"weights (sha256 {got[0][:12]}... and {got[1][:12]}...); pass the --weights the "
            "reference was described with"
        )
    _, db = read_descriptors(caches[0].path, caches[0].names)
    if not caches[1].names:  # every query failed: none was described
        return db, np.zeros((0, db.shape[1]), np.float32)
    _, q = read_descriptors(caches[1].path, caches[1].names)
    return db, q


def _not_described(cache: Cache, failed: Mapping[str, str], reference: bool) -> str:
    """The one line saying which images of ``cache`` MegaLoc could not describe, and why."""
    shown = "; ".join(f"{k}: {v}" for k, v in list(failed.items())[:3])
    advice = (
        "give --reference-images the folder the model was built from, with these files readable"
        if reference
        else "replace or remove these files, or pass a query list that names only the readable ones"
    )
    return (
        f"MegaLoc could not describe {len(failed)} {'reference ' if reference else ''}image(s) "
        f"of {cache.image_dir}: {shown}{' ...' if len(failed) > 3 else ''}; {advice}"
    )


def _update(
    cache: Cache, conf: Mapping[str, Any], ident: str | None, net: LazyModel, overwrite: bool
) -> dict[str, str]:
    """Bring one cache up to date (started anew when made otherwise: see the module notes).

    Returns the images MegaLoc could not describe (name -> reason), left out of the cache.
    """
    from .. import extract
    from ..extract_io import IncompatibleFileError

    if cache.own:
        _settle(cache.path)
    why = _differences(cache.path, conf, ident) if cache.own else []
    if why:
        _may_replace(cache.path, "; ".join(why), overwrite)
        logger.info("%s was made with other settings or weights: started anew", cache.path)
    elif _complete(cache):
        return {}
    model, info = net.get()

    def run(fresh: bool) -> Any:
        new = fresh or not cache.path.exists()
        if new and cache.own:
            _creating(cache.path).write_text(f"{OWNER} is creating {cache.path.name}\n")
        try:
            return extract.run(
                conf,
                cache.image_dir,
                cache.path,
                image_list=cache.names,
                model=model,
                weights_info=info,
                overwrite=fresh,
            )
        finally:
            _settle(cache.path)

    try:
        report = run(bool(why))
    except IncompatibleFileError:
        if not cache.own or why:
            raise
        _may_replace(cache.path, "it holds descriptors of other weights", overwrite)
        logger.info("%s was made with other weights: started anew", cache.path)
        report = run(True)
    return dict(report.failed)
