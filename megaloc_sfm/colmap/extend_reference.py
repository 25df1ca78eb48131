"""megaloc-extend's reference: a megaloc-sfm outputs folder, read only, and its settings.

The new photos are described, and their SIFT extracted, as the reference's photos were
(its ``config.yaml``), so that they match the reference's own; the user may change only
what decides which pairs are matched and how the model is continued (:data:`OPEN_KEYS`).
"""

from __future__ import annotations

import logging
import os
import sqlite3
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pycolmap

from ..config import ConfigError, deep_update, load_yaml, merge_conf
from ..errors import UserError
from .checks import read_only_database
from .reconstruction import read_model, registered_names
from .sfm_conf import check_conf, default_conf
from .sfm_summary import DATABASE_NAME, SFM_NAME
from .state import file_signature

logger = logging.getLogger(__name__)

CONFIG_NAME = "config.yaml"

#: the settings megaloc-extend takes on top of the reference's (a key, or a group of them)
OPEN_KEYS = (
    "num_pairs",
    "pairs",
    "matching",
    "mapping.incremental",
    "mapping.seed",
    "mapping.num_threads",
    "features.num_threads",
    "features.device",
    "descriptors.conf.batch_size",
    "descriptors.conf.num_workers",
    "descriptors.conf.device",
    "descriptors.conf.fold_every",
    "check_disk_space",
)


class ExtendError(UserError):
    """A reference, images or settings megaloc-extend cannot extend."""


@dataclass
class Reference:
    """A megaloc-sfm outputs folder: its model, database and settings."""

    folder: Path
    model: Path  # folder/sfm: the model that is continued
    database: Path
    conf: dict[str, Any]  # its config.yaml over megaloc-sfm's defaults
    names: list[str]  # every image of its database
    registered: list[str]  # the images of its model
    rec: pycolmap.Reconstruction  # the model
    signature: list[Any]  # of its database and model files, when read (see :func:`signature`)


def reference_folder(path: Path) -> Path:
    """The outputs folder of ``path``: the folder itself, or the parent of its ``sfm/``."""
    path = Path(path)
    if not path.is_dir():
        raise ExtendError(
            f"--reference {path} is not a folder; give the --outputs folder of the megaloc-sfm "
            "run that built the model"
        )
    if path.name == SFM_NAME and (path.parent / DATABASE_NAME).is_file():
        return path.parent
    return path


def read_reference(path: Path) -> Reference:
    """The reference at ``path`` (a megaloc-sfm outputs folder or its ``sfm/``), checked.

    Nothing is written there: its database is opened read-only.
    """
    folder = reference_folder(path)
    seen = signature(folder)
    advice = "give the --outputs folder of the megaloc-sfm run that built the model"
    for name in (DATABASE_NAME, CONFIG_NAME):
        if not (folder / name).is_file():
            raise ExtendError(
                f"--reference {folder} is not a megaloc-sfm outputs folder: "
                f"{folder / name} not found; {advice}"
            )
    try:
        rec = read_model(folder / SFM_NAME)
    except UserError as err:
        raise ExtendError(f"--reference {folder}: {err}; {advice}") from None
    registered = registered_names(rec)
    ids = database_ids(folder / DATABASE_NAME)
    names = sorted(ids)
    # the model's images are the database's, by name and id (pycolmap goes by the ids)
    missing = sorted(im.name for im in rec.images.values() if ids.get(im.name) != im.image_id)
    if missing:
        raise ExtendError(
            f"the model {folder / SFM_NAME} has {len(missing)} image(s) that its database "
            f"{folder / DATABASE_NAME} lacks or numbers otherwise ({', '.join(missing[:5])}): "
            "they were not built together; run megaloc-sfm there again"
        )
    conf = reference_conf(folder / CONFIG_NAME)
    return Reference(
        folder,
        folder / SFM_NAME,
        folder / DATABASE_NAME,
        conf,
        names,
        registered,
        rec,
        seen,
    )


def signature(folder: Path) -> list[Any]:
    """The size and mtime of a reference's database, settings and model files."""
    files = [folder / DATABASE_NAME, folder / CONFIG_NAME, *sorted((folder / SFM_NAME).glob("*"))]
    return [[f.name, *file_signature(f)] for f in files]


def database_ids(path: Path) -> dict[str, int]:
    """Image name -> id in the COLMAP database ``path`` (read-only)."""
    try:
        with read_only_database(path) as con:
            rows = con.execute("SELECT name, image_id FROM images").fetchall()
            con.execute("SELECT image_id FROM keypoints LIMIT 1").fetchall()
    except sqlite3.Error as err:
        raise ExtendError(f"{path} is not a COLMAP database ({err})") from None
    return {str(name): int(i) for name, i in rows}


def reference_conf(path: Path) -> dict[str, Any]:
    """The reference run's settings (its ``config.yaml``), over megaloc-sfm's defaults."""
    try:
        data = load_yaml(path)
        if not data:
            raise ConfigError("it holds no settings (megaloc-sfm writes every one there)")
        return _merged(default_conf, data)
    except (ConfigError, OSError) as err:
        raise ExtendError(f"cannot use the reference's settings {path}: {err}") from None


def _merged(base: Mapping[str, Any], over: Mapping[str, Any], source: str = "") -> dict[str, Any]:
    """``merge_conf`` (strict) whose errors name top-level keys without a leading dot."""
    try:
        return merge_conf(base, over, "")
    except ConfigError as err:
        msg = str(err).replace("unknown option '.", "unknown option '", 1)
        raise ConfigError(f"{msg} {source}".rstrip()) from None


def _leaves(conf: Mapping[str, Any], prefix: str = "") -> Iterator[str]:
    """The dotted keys of the values in a nested ``conf``."""
    for key, value in conf.items():
        path = f"{prefix}{key}"
        if isinstance(value, Mapping) and value:
            yield from _leaves(value, path + ".")
        else:
            yield path


def extend_conf(ref: Reference, overrides: Mapping[str, Any] | None) -> dict[str, Any]:
    """The settings of the extension: the reference's, with ``overrides`` (:data:`OPEN_KEYS`
    only) on top, every value checked.

    MegaLoc retrieval and the incremental mapper (the one that continues a model) are
    used whatever the reference used.
    """
    overrides = dict(overrides or {})
    takes = f"megaloc-extend takes {', '.join(OPEN_KEYS)}"
    for key in _leaves(overrides):
        if any(key == k or key.startswith(k + ".") for k in OPEN_KEYS):
            continue
        if key.split(".")[0] not in default_conf:
            raise ConfigError(f"unknown option '{key}' (from --set); {takes}")
        raise ConfigError(
            f"option '{key}' is the reference's ({ref.folder / CONFIG_NAME}): the new photos "
            f"are described and their SIFT extracted as the reference's were, so that they "
            f"match its own; {takes}"
        )
    _merged(default_conf, overrides, "(from --set)")  # unknown keys in the groups, named
    base = _merged(ref.conf, {})
    inc = base["mapping"].get("incremental")
    if isinstance(inc, dict) and inc.pop("image_names", None):  # the reference's own images
        logger.info("leaving out the reference's mapping.incremental.image_names")
    # merged key by key over the reference's: its open groups (pycolmap options) take more
    conf = deep_update(base, overrides)
    if conf["mapping"]["mapper"] != "incremental":
        logger.info(
            "the reference was mapped by the %s mapper: the incremental mapper continues it",
            conf["mapping"]["mapper"],
        )
    conf["mapping"]["mapper"] = "incremental"
    conf["retrieval"], conf["pairs_file"] = "megaloc", None
    try:
        check_conf(conf)
    except ConfigError as err:
        raise ConfigError(
            f"{err} (the reference's {ref.folder / CONFIG_NAME}, or --num, --sequential, --set)"
        ) from None
    return conf


def inside(path: Path, folder: Path) -> bool:
    """Whether ``path`` is ``folder`` or lies in it (through links, whichever exists)."""
    return Path(os.path.realpath(path)).is_relative_to(os.path.realpath(folder))


def check_images_present(ref: Reference, images: Path) -> None:
    """Refuse ``images`` that lacks photos of the reference (its descriptors and colours)."""
    missing = [n for n in ref.names if not (images / n).is_file()]
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise ExtendError(
            f"{len(missing)} image(s) of the reference are not in --images {images}: "
            f"{', '.join(missing[:5])}{more}; give the folder the reference was built from, "
            "with the new photos in it"
        )


def _centers(rec: pycolmap.Reconstruction) -> dict[str, Any]:
    """Image name -> camera centre ``[3]`` of the posed images of ``rec``."""
    return {im.name: im.projection_center() for im in rec.images.values() if im.has_pose}


def _shared_centers(ref: Reference, rec: pycolmap.Reconstruction) -> tuple[Any, Any]:
    """The camera centres ``(in rec [M, 3], in the reference [M, 3])`` of the reference
    images both register."""
    import numpy as np

    now, before = _centers(rec), _centers(ref.rec)
    shared = [n for n in before if n in now]
    if not shared:
        return np.zeros((0, 3)), np.zeros((0, 3))
    return np.stack([now[n] for n in shared]), np.stack([before[n] for n in shared])


def align_to_reference(ref: Reference, rec: pycolmap.Reconstruction) -> str | None:
    """Move ``rec`` (the continued model, its reference poses refined) into the reference's
    frame.

    Bundle adjustment has no fixed frame, so a model whose reference poses it refined
    drifts as a whole (by 12% of the scene on the bundled photos). This takes it back with
    the similarity transform that pycolmap finds through the reprojections of the
    reference's points in both models, else (too few agree) the one that puts the centres
    of the reference cameras nearest (least squares) to where they were. Returns how it
    was aligned, or None when it could not be (fewer than three reference cameras left).
    """
    sim, how = None, None
    # pycolmap aborts the process on an image id of the source the target lacks: the copied
    # database keeps the reference's ids, checked here all the same
    same_ids = all(
        i in rec.images and rec.images[i].name == im.name and rec.images[i].has_pose
        for i, im in ref.rec.images.items()
        if im.has_pose
    )
    if same_ids:
        found = pycolmap.align_reconstructions_via_reprojections(ref.rec, rec, 0.3, 8.0)
        sim, how = (found.inverse(), "reprojections") if found is not None else (None, None)
    if sim is None:
        after, before = _shared_centers(ref, rec)
        if len(after) >= 3:
            sim, how = pycolmap.estimate_sim3d(after, before), "camera centres"
    if sim is None:
        return None
    rec.transform(sim)
    return how


def reference_shift(ref: Reference, rec: pycolmap.Reconstruction) -> dict[str, Any]:
    """How far the reference's cameras are in ``rec`` from where they were: the largest and
    median distance of a camera centre to its place in the reference, as shares of the
    reference's extent (the largest distance of a centre to their median)."""
    import numpy as np

    after, before = _shared_centers(ref, rec)
    if not len(after):
        return {"cameras": 0}
    extent = float(np.linalg.norm(before - np.median(before, axis=0), axis=1).max()) or 1.0
    moved = np.linalg.norm(after - before, axis=1)
    return {
        "cameras": len(after),
        "max": round(float(moved.max()) / extent, 6),
        "median": round(float(np.median(moved)) / extent, 6),
    }
