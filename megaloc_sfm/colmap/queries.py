"""Query intrinsics: from an hloc query list, EXIF, or the reference camera of the same size."""

from __future__ import annotations

import logging
from dataclasses import dataclass
from pathlib import Path

import pycolmap

from ..errors import UserError

logger = logging.getLogger(__name__)

DEFAULT_FOCAL_FACTOR = 1.2  # COLMAP's guess: focal = 1.2 x the long side


class QueryListError(UserError, ValueError):
    """A malformed hloc query list."""


@dataclass
class ListedCamera:
    """One line of an hloc query list: ``name MODEL W H params...``."""

    model: str
    width: int
    height: int
    params: list[float]


@dataclass
class QueryCamera:
    """The camera a query is localized with, and where its intrinsics came from."""

    camera: pycolmap.Camera
    source: str  # "list", "exif", "reference camera N" or "default"
    estimate_focal: bool  # let RANSAC estimate the focal length (no prior at all)
    refine_focal: bool  # a guess: refine focal (and with refine_extra_params distortion)


def read_query_list(path: Path) -> dict[str, ListedCamera]:
    """Read ``name MODEL W H params...`` lines (hloc's query list with intrinsics)."""
    out: dict[str, ListedCamera] = {}
    for i, line in enumerate(Path(path).read_text().splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        where = f"{path}:{i}"
        if len(parts) < 5:
            raise QueryListError(
                f"{where}: expected 'name MODEL WIDTH HEIGHT params...', got {line!r}"
            )
        name, model = parts[0], parts[1]
        try:
            width, height = int(parts[2]), int(parts[3])
            params = [float(v) for v in parts[4:]]
        except ValueError as err:
            raise QueryListError(
                f"{where}: width, height and params must be numbers ({err})"
            ) from None
        cam = _make_camera(model, width, height, params, where)
        if not cam.verify_params():
            raise QueryListError(
                f"{where}: camera model {model} takes {len(cam.params_info.split(','))} params "
                f"({cam.params_info}); got {len(params)}"
            )
        out[name] = ListedCamera(model, width, height, params)
    if not out:
        raise QueryListError(f"the query list {path} names no query")
    return out


def _make_camera(model: str, width: int, height: int, params: list[float], where: str):
    try:
        return pycolmap.Camera(model=model, width=width, height=height, params=params)
    except Exception as err:  # unknown model names raise plain exceptions in pycolmap
        raise QueryListError(f"{where}: cannot make a {model} camera: {err}") from None


def camera_for_query(
    path: Path,
    width: int,
    height: int,
    listed: ListedCamera | None,
    reference: pycolmap.Reconstruction,
) -> QueryCamera:
    """Intrinsics for one query image of ``width`` x ``height`` pixels.

    In order: the query list (used as given); the EXIF focal length (a
    SIMPLE_RADIAL camera, principal point at the centre); a reference camera of
    the same size; COLMAP's default focal (1.2 x long side). Except for the
    list, the focal length is refined with the pose.
    """
    if listed is not None:
        if (listed.width, listed.height) != (width, height):
            raise QueryListError(
                f"query {path.name}: the list says {listed.width}x{listed.height} but the image "
                f"is {width}x{height}"
            )
        cam = _make_camera(listed.model, width, height, listed.params, str(path))
        return QueryCamera(cam, "list", estimate_focal=False, refine_focal=False)
    cx, cy = width / 2.0, height / 2.0
    focal = None
    try:
        from ..io.exif import read_focal_px

        focal = read_focal_px(path, width, height)
    except ImportError:  # the EXIF reader is optional here
        focal = None
    except Exception as err:  # unreadable EXIF is no reason to skip the query
        logger.debug("no EXIF focal for %s: %s", path, err)
    if focal:
        cam = pycolmap.Camera(
            model="SIMPLE_RADIAL", width=width, height=height, params=[float(focal), cx, cy, 0.0]
        )
        return QueryCamera(cam, "exif", estimate_focal=False, refine_focal=True)
    for cid, ref in sorted(reference.cameras.items()):
        if (ref.width, ref.height) == (width, height):
            cam = pycolmap.Camera(
                model=ref.model_name, width=width, height=height, params=list(ref.params)
            )
            return QueryCamera(
                cam, f"reference camera {cid}", estimate_focal=False, refine_focal=True
            )
    f = DEFAULT_FOCAL_FACTOR * max(width, height)
    cam = pycolmap.Camera(
        model="SIMPLE_RADIAL", width=width, height=height, params=[f, cx, cy, 0.0]
    )
    return QueryCamera(cam, "default", estimate_focal=True, refine_focal=True)
