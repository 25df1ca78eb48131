"""Camera mode ``exif``: the photos one camera took at one zoom share one COLMAP camera.

pycolmap's ``auto`` gives every photo a camera of its own, whose focal length bundle
adjustment refines alone. Along a walk, where the camera looks the way it moves, a focal
length and the depth of what is seen trade off: each photo's drifts a little from the
last, and the scale of the model with it (the bundled Lund walk's focal lengths grow from
616 to 887 px over 14 photos, and an extension past its end doubles its steps). Photos
that share a camera share one focal length, which holds the scale.

Photos share a camera when their EXIF names the same make, model, lens, focal length
(and its 35 mm equivalent) and digital zoom, and their pixels have the same size (as
pycolmap reads them: the stored size, the orientation tag ignored). A photo whose EXIF
gives no focal length gets a camera of its own, as in ``auto``.
"""

from __future__ import annotations

import logging
from collections import Counter
from collections.abc import Callable, Sequence
from itertools import groupby
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

# EXIF tags: in the main directory, then in the Exif sub-directory
MAKE, MODEL, EXIF_IFD = 0x010F, 0x0110, 0x8769
FOCAL, FOCAL_35MM, DIGITAL_ZOOM, LENS_MODEL = 0x920A, 0xA405, 0xA404, 0xA434


def _text(value: Any) -> str:
    return str(value).strip("\x00 ").strip() if value is not None else ""


def _number(value: Any) -> float | None:
    try:
        return round(float(value), 4) if value is not None else None
    except (TypeError, ValueError, ZeroDivisionError):
        return None


def exif_key(path: Path) -> tuple[Any, ...] | None:
    """What the photos that share a camera in mode ``exif`` have in common: ``(make,
    model, lens, focal length, 35 mm focal length, digital zoom, width, height)`` of the
    image ``path``; None when its EXIF gives no focal length (or cannot be read)."""
    from PIL import UnidentifiedImageError

    from ..io.pixels import open_header

    try:
        with open_header(path) as im:
            size = im.size
            exif = im.getexif()
            sub = exif.get_ifd(EXIF_IFD)
    except (UnidentifiedImageError, OSError, SyntaxError, ValueError):
        return None
    focal, focal_35 = _number(sub.get(FOCAL)), _number(sub.get(FOCAL_35MM))
    if not focal and not focal_35:
        return None
    zoom = _number(sub.get(DIGITAL_ZOOM)) or 1.0  # 0 means "not used"
    names = (_text(exif.get(MAKE)), _text(exif.get(MODEL)), _text(sub.get(LENS_MODEL)))
    return (*names, focal, focal_35, zoom, *size)


def largest_exif_group(image_dir: Path, names: Sequence[str]) -> int:
    """How many of the photos ``names`` (relative to ``image_dir``; missing files left out)
    come from the EXIF camera most of them come from (0: none has an EXIF focal length)."""
    keys = Counter(exif_key(image_dir / n) for n in names if (image_dir / n).is_file())
    keys.pop(None, None)
    return max(keys.values(), default=0)


def import_by_exif(
    database: Path,
    image_dir: Path,
    names: Sequence[str],
    reader: Callable[[int | None], Any],
) -> int:
    """Import the images ``names`` (relative to ``image_dir``) into ``database`` in name
    order (so their ids follow the names), those of one EXIF camera (:func:`exif_key`)
    with one COLMAP camera, the others with one each; ``reader(camera_id)`` gives
    pycolmap's ImageReaderOptions that add images to that camera (None: a new one).
    Images already in the database keep theirs, and a camera of theirs is shared on (an
    interrupted import resumes). The number of cameras given to several images."""
    import pycolmap

    from .checks import read_only_database

    keys = {n: exif_key(image_dir / n) for n in names}
    counts = Counter(k for k in keys.values() if k is not None)
    with read_only_database(database) as con:
        have = {str(n): int(c) for n, c in con.execute("SELECT name, camera_id FROM images")}
    camera: dict[tuple[Any, ...], int] = {}
    for n in sorted(names):
        key = keys[n]
        if key is not None and n in have:
            camera.setdefault(key, have[n])

    def shared(n: str) -> tuple[Any, ...] | None:
        key = keys[n]
        return key if key is not None and counts[key] > 1 else None

    for key, run in groupby(sorted(names), key=shared):
        batch = list(run)
        if key is None:  # a camera each
            mode, options = pycolmap.CameraMode.PER_IMAGE, reader(None)
        else:
            mode, options = pycolmap.CameraMode.SINGLE, reader(camera.get(key))
        pycolmap.import_images(database, image_dir, mode, image_names=batch, options=options)
        if key is not None and key not in camera:
            with read_only_database(database) as con:
                row = con.execute("SELECT camera_id FROM images WHERE name = ?", (batch[0],))
                camera[key] = int(row.fetchone()[0])
    many = sum(1 for k in camera if counts[k] > 1)
    logger.info("camera mode exif: %d camera(s) shared by photos of one EXIF camera", many)
    return many
