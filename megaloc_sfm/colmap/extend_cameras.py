"""megaloc-extend's cameras: the new photos share the reference's cameras as its camera
mode has its own photos share them.

- ``single``: the photos of the size of the reference's camera share it; the others get a
  camera each.
- ``per_folder``: the photos of a sub-folder the reference has share that sub-folder's
  camera (of their size); the photos of new sub-folders get a camera per sub-folder.
- ``exif``: the photos of an EXIF camera (focal length and size) the reference has share
  its camera; the others share new ones by EXIF camera, or get one each without EXIF.
- ``per_image`` and ``auto``: every new photo gets a camera of its own, as pycolmap gives.

Photos the reference's database holds already (ones its mapping left out) keep theirs.
"""

from __future__ import annotations

import logging
import sqlite3
from collections import Counter
from collections.abc import Sequence
from pathlib import Path
from typing import Any, NamedTuple

from .checks import read_only_database
from .exif_cameras import exif_key, largest_exif_group
from .extend_reference import ExtendError, Reference

logger = logging.getLogger(__name__)

SHARING_MODES = ("single", "per_folder", "exif")


class CameraPlan(NamedTuple):
    """Which of the reference's cameras the new photos share (camera modes ``single``,
    ``per_folder`` and ``exif``)."""

    mode: str  # the reference's camera mode: single, per_folder or exif
    shared: dict[int, list[str]]  # a camera of the reference -> the new photos that share it
    rest: list[str]  # the new photos that get new cameras (see :attr:`rest_mode`)

    @property
    def rest_mode(self) -> str:
        """How the others get cameras: one each (``single``), one per sub-folder or EXIF
        camera."""
        return "per_image" if self.mode == "single" else self.mode

    def key(self) -> list[Any]:
        """What the features stage is keyed on (in mode ``single`` with one camera, as
        megaloc-extend's first version keyed it)."""
        if self.mode == "single" and len(self.shared) == 1:
            ((camera, same),) = self.shared.items()
            return [camera, same]
        return [self.mode, sorted([c, n] for c, n in self.shared.items()), self.rest]


def database_cameras(path: Path) -> dict[str, tuple[int, int, int]]:
    """Image name -> ``(camera id, width, height)`` in the COLMAP database ``path``
    (read-only)."""
    try:
        with read_only_database(path) as con:
            rows = con.execute(
                "SELECT images.name, images.camera_id, cameras.width, cameras.height "
                "FROM images JOIN cameras ON images.camera_id = cameras.camera_id"
            ).fetchall()
    except sqlite3.Error as err:
        raise ExtendError(f"cannot read the cameras of the database {path} ({err})") from None
    return {str(n): (int(c), int(w), int(h)) for n, c, w, h in rows}


def camera_plan(ref: Reference, images: Path, new: Sequence[str]) -> CameraPlan | None:
    """The cameras of the reference the new photos share, in its camera mode ``single``,
    ``per_folder`` or ``exif``; None for the other modes (pycolmap gives every photo its
    own).

    ``single``: the camera most of the reference's images have, for the photos of its size.
    ``per_folder``: a sub-folder's camera of a size is the one most of the reference's
    images of that sub-folder and size have. ``exif``: an EXIF camera's (with its focal
    length and size) is the one most of the reference's photos of it have. The other
    photos get new cameras, in modes single and per_folder with a warning when their
    sub-folder is the reference's; ExtendError (before anything is written) when those of
    one sub-folder are of several sizes, which pycolmap's ``per_folder`` would give one
    camera.
    """
    mode = str(ref.conf["features"]["camera_mode"]).lower()
    if mode not in SHARING_MODES:
        _warn_unshared(ref, images, mode)
        return None
    counts: dict[tuple[Any, ...], Counter[int]] = {}
    for name, (camera, w, h) in database_cameras(ref.database).items():
        key = _key(images, name, mode, (w, h))
        if key is not None:
            counts.setdefault(key, Counter())[camera] += 1
    cameras = {k: c.most_common(1)[0][0] for k, c in counts.items()}
    if mode == "single" and counts:  # its one camera, not those of odd photos added since
        main = max(counts, key=lambda k: (sum(counts[k].values()), k))
        cameras = {main: cameras[main]}
    groups = {k[0] for k in cameras} if mode != "exif" else set()
    known = set(ref.names)  # the others have their camera
    shared: dict[int, list[str]] = {}
    rest: list[str] = []
    odd: list[str] = []  # of a group of the reference, of another size
    for n in new:
        if n in known:
            continue
        key = _key(images, n, mode)
        found = cameras.get(key) if key is not None else None
        if found is not None:
            shared.setdefault(found, []).append(n)
        else:
            rest.append(n)
            if key is not None and key[0] in groups:
                odd.append(n)
    if mode == "per_folder":
        _check_new_folders(images, rest)
    if odd:
        where = "the reference's camera" if mode == "single" else "their sub-folder's camera"
        gets = "a camera each" if mode == "single" else "a new camera per sub-folder"
        logger.warning(
            "%d new photo(s) are not of the size of %s (e.g. %s): they get %s",
            len(odd),
            where,
            odd[0],
            gets,
        )
    return CameraPlan(mode, shared, rest)


def _key(
    images: Path, name: str, mode: str, size: tuple[int, int] | None = None
) -> tuple[Any, ...] | None:
    """What the photos that share a camera in ``mode`` have in common: ``(group, width,
    height)`` in modes single and per_folder (``size`` if known, else read), the EXIF
    camera in mode exif (None without one; :func:`.exif_cameras.exif_key`)."""
    from .features import camera_group, image_size

    if mode == "exif":
        return exif_key(images / name)
    return (camera_group(name, mode), *(size or image_size(images / name)))


def _warn_unshared(ref: Reference, images: Path, mode: str) -> None:
    """Warn when the reference gives a camera each to photos of one EXIF camera: along a
    walk, their focal lengths drift, and photos added past its end with them."""
    many = largest_exif_group(images, ref.names)
    if many >= 3:
        logger.warning(
            "the reference gives each photo a camera of its own (camera mode %s), though %d "
            "of its photos come from one EXIF camera: photos added past the end of a walk "
            "drift in scale with their focal lengths; a reference built with --camera-mode "
            "exif shares one camera among them",
            mode,
            many,
        )


def _check_new_folders(images: Path, rest: Sequence[str]) -> None:
    """Refuse new photos of several sizes in one sub-folder among ``rest`` (those that
    share no camera of the reference): pycolmap's ``per_folder`` gives them one."""
    from .features import FeatureError, check_shared_sizes

    try:
        check_shared_sizes(images, rest, "per_folder")
    except FeatureError as err:
        raise ExtendError(
            f"{str(err).split('; use --camera-mode')[0]} among the new photos that share "
            "none of the reference's cameras; the reference's camera mode per_folder gives "
            "those of each sub-folder one new camera: put photos of other sizes in "
            "sub-folders of their own"
        ) from None
