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

from ..io.exif import ExifReadError, read_camera_key

logger = logging.getLogger(__name__)


def exif_key(path: Path) -> tuple[Any, ...] | None:
    """What the photos that share a camera in mode ``exif`` have in common (see
    :func:`..io.exif.read_camera_key`) for the image ``path``; None when its EXIF gives no
    focal length, or it cannot be read or is missing (pycolmap then reports it, or gives it
    a camera)."""
    try:
        return read_camera_key(path)
    except (ExifReadError, ValueError, SyntaxError):  # (Pillow's, for a broken header)
        return None


def largest_exif_group(image_dir: Path, names: Sequence[str]) -> int:
    """How many of the photos ``names`` (relative to ``image_dir``; missing files left out)
    come from the EXIF camera most of them come from (0: none has an EXIF focal length)."""
    keys = Counter(exif_key(image_dir / n) for n in names)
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
        if key is not None and key not in camera:  # the camera pycolmap gave them, if any
            with read_only_database(database) as con:  # (a photo it cannot read has none)
                for n in batch:
                    row = con.execute("SELECT camera_id FROM images WHERE name = ?", (n,))
                    found = row.fetchone()
                    if found is not None:
                        camera[key] = int(found[0])
                        break
    many = sum(1 for k in camera if counts[k] > 1)
    if many:
        logger.info("camera mode exif: %d camera(s) shared by photos of one EXIF camera", many)
    return many
