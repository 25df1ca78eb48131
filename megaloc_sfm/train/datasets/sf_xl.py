"""``sf_xl``: San Francisco eXtra Large with EigenPlaces classes (two sub-batches).

Images are found recursively under ``root``; their names follow the SF-XL
convention ``@UTM_east@UTM_north@zone@letter@lat@lon@panoid@tile@heading@...``
(``@``-separated fields; field 9 is the heading in degrees).

EigenPlaces classes (Berton et al. 2023): the map is cut into square cells of
``cell_size`` metres; a cell with at least ``min_images`` images is a class.
Cells whose indices agree modulo ``group_stride`` form a *group*; classes of
one group are at least ``cell_size * (group_stride - 1)`` metres apart, so a
sub-batch draws all its classes from one group. For each class, the principal
axis of its image positions (the street direction) gives two focal points
``focal_distance`` metres from the centre: *frontal* along the street and
*lateral* across it. Each class then shows its focal point:

- ``panoramas: true``: ``root`` is SF-XL's ``raw/train/panoramas`` (whole 360
  panoramas, 3328 x 512), as EigenPlaces trains; every image of the cell is
  cropped towards the focal point. An image whose width is less than
  :data:`MIN_PANORAMA_RATIO` times its height is not a panorama (e.g. the
  512 x 512 crops of ``processed/train``): build (for a few images) and
  loading (for every image) refuse it with a DatasetError naming the file;
- ``panoramas: false`` (already cropped views, e.g. ``processed/train``): only
  images whose heading is within ``heading_tolerance`` degrees of the bearing
  to the focal point.

Names with 10 or more ``@`` fields whose east, north or heading field is
empty or not a number (e.g. SF-XL's query names, which have no heading) are
skipped with one warning that counts them.

:func:`build` returns two sources, ``sf_xl_frontal`` and ``sf_xl_lateral``,
i.e. two sub-batches per iteration as in the paper.
"""

from __future__ import annotations

import logging
import math
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from .base import (
    DatasetError,
    ImageRef,
    TrainSource,
    choose,
    crop_panorama,
    need_bool,
    need_int,
    need_number,
    require_dir,
)

logger = logging.getLogger(__name__)

MIN_PANORAMA_RATIO = 2.0
"""Width / height below which an image is not an equirectangular panorama (SF-XL's: 6.5)."""

default_conf: dict[str, Any] = {
    "root": None,
    "cell_size": 15.0,
    "group_stride": 3,
    "focal_distance": 10.0,
    "min_images": 4,
    "panoramas": True,
    "heading_tolerance": 30.0,
    "views": ["frontal", "lateral"],
}


def parse_name(name: str) -> tuple[float, float, float]:
    """``(utm_east, utm_north, heading)`` from an SF-XL file name.

    Raises ValueError if it is not one, or if one of these fields is empty,
    not a number or not finite.
    """
    fields = Path(name).name.split("@")
    if len(fields) < 10:
        raise ValueError(f"not an SF-XL name (need 10+ '@' fields): {name}")
    try:
        values = float(fields[1]), float(fields[2]), float(fields[9])
    except ValueError:
        raise ValueError(f"SF-XL name without numeric east, north and heading: {name}") from None
    if not all(math.isfinite(v) for v in values):
        raise ValueError(f"SF-XL name with a non-finite east, north or heading: {name}")
    return values


def usable_names(names: list[str], root: Path) -> list[str]:
    """The SF-XL-style names (9+ ``@``) among ``names`` whose east, north and heading parse.

    Other SF-XL-style names are skipped with one warning counting them; DatasetError
    naming ``root`` when none is left.
    """
    candidates = [n for n in names if n.rsplit("/", 1)[-1].count("@") >= 9]
    if not candidates:
        raise DatasetError(f"no SF-XL images (@UTM_east@UTM_north@...@heading@... names) in {root}")
    kept, bad = [], []
    for n in candidates:
        try:
            parse_name(n)
        except ValueError:
            bad.append(n)
        else:
            kept.append(n)
    if bad:
        logger.warning(
            "sf_xl: skipped %d image(s) under %s whose name has an empty or non-numeric east, "
            "north or heading field (field 1, 2 or 9), e.g. %s",
            len(bad),
            root,
            bad[0],
        )
    if not kept:
        raise DatasetError(
            f"no usable SF-XL image in {root}: all {len(bad)} SF-XL-style names lack a numeric "
            f"east, north or heading field (field 1, 2 or 9), e.g. {bad[0]}"
        )
    return kept


def not_a_panorama(path: Path, width: int, height: int) -> DatasetError:
    """The error for an image too narrow to be a 360 panorama while ``panoramas: true``."""
    return DatasetError(
        f"sf_xl.panoramas is true but {path} is {width}x{height}, not a 360 panorama "
        f"(width < {MIN_PANORAMA_RATIO:g} x height): point sf_xl.root at SF-XL's "
        "raw/train/panoramas, or set sf_xl.panoramas: false for cropped views (processed/train)"
    )


def image_size(path: Path) -> tuple[int, int] | None:
    """``(width, height)`` of an image as read (EXIF orientation applied), from its header;
    None when it cannot be read (training then skips it)."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            width, height = im.size
            if im.getexif().get(0x0112) in (5, 6, 7, 8):  # rotated a quarter turn
                width, height = height, width
    except (OSError, SyntaxError, ValueError, Image.DecompressionBombError):
        return None
    return width, height


def check_panoramas(paths: list[Path]) -> None:
    """DatasetError when the first, middle or last of ``paths`` is not a panorama (a cheap
    header read, catching a root of cropped views before training starts)."""
    for i in sorted({0, len(paths) // 2, len(paths) - 1}):
        size = image_size(paths[i])
        if size is not None and size[0] < MIN_PANORAMA_RATIO * size[1]:
            raise not_a_panorama(paths[i], *size)


def principal_axis(xy: np.ndarray) -> np.ndarray:
    """Unit 2-vector of the first principal direction of points ``[N, 2]``."""
    centred = xy - xy.mean(0)
    if len(xy) < 2 or not np.any(centred):
        return np.array([1.0, 0.0])
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return vt[0] / np.linalg.norm(vt[0])


def bearing(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """Compass bearings in degrees (0 north, 90 east) from points ``[N, 2]`` (east, north)
    to the point ``dst``."""
    d = dst[None] - src
    return np.degrees(np.arctan2(d[:, 0], d[:, 1])) % 360.0


def angle_diff(a: np.ndarray | float, b: np.ndarray | float) -> np.ndarray:
    """Absolute difference of two angles in degrees, in [0, 180]."""
    return np.abs((np.asarray(a) - np.asarray(b) + 180.0) % 360.0 - 180.0)


class SFXLSource(TrainSource):
    """One EigenPlaces view (frontal or lateral) of the SF-XL cells."""

    def __init__(self, classes: dict[tuple[int, int], list[ImageRef]], groups, view: str):
        self.name = f"sf_xl_{view}"
        self.classes = classes
        self.groups = groups  # list[list[class_id]]

    @property
    def num_places(self) -> int:
        return max((len(g) for g in self.groups), default=0)

    def load(self, ref: ImageRef) -> np.ndarray:
        """The image, or for a panorama its crop; DatasetError when a panorama to crop is not
        one (an image narrower than :data:`MIN_PANORAMA_RATIO` times its height)."""
        from ...io.images import read_image

        image = read_image(ref.path)
        if ref.heading is None:
            return image
        height, width = image.shape[:2]
        if width < MIN_PANORAMA_RATIO * height:
            raise not_a_panorama(ref.path, width, height)
        return crop_panorama(image, ref.heading, ref.pano_north)

    def _groups(self, places: int, per_place: int) -> list[list[tuple[int, int]]]:
        groups = [[c for c in g if len(self.classes[c]) >= per_place] for g in self.groups]
        groups = [g for g in groups if len(g) >= places]
        if not groups:
            raise DatasetError(
                f"{self.name}: no group of cells holds {places} classes of {per_place} images "
                "(a sub-batch takes its classes from one group); lower "
                "train.places_per_batch or train.images_per_place, or add data"
            )
        return groups

    def check(self, places: int, per_place: int) -> None:
        self._groups(places, per_place)

    def sample(self, rng: np.random.Generator, places: int, per_place: int) -> list[list[ImageRef]]:
        groups = self._groups(places, per_place)
        group = groups[rng.integers(len(groups))]
        return [choose(rng, self.classes[c], per_place) for c in choose(rng, group, places)]


def build_classes(
    paths: list[Path], conf: dict[str, Any], view: str
) -> tuple[dict[tuple[int, int], list[ImageRef]], list[list[tuple[int, int]]]]:
    """EigenPlaces classes and groups for one view ("frontal" or "lateral")."""
    m, stride = float(conf["cell_size"]), int(conf["group_stride"])
    cells: dict[tuple[int, int], list[tuple[Path, float, float, float]]] = defaultdict(list)
    for p in paths:
        e, n, h = parse_name(p.name)
        cells[(int(e // m), int(n // m))].append((p, e, n, h))
    classes: dict[tuple[int, int], list[ImageRef]] = {}
    for cid, items in sorted(cells.items()):
        if len(items) < conf["min_images"]:
            continue
        xy = np.array([[e, n] for _, e, n, _ in items])
        axis = principal_axis(xy)
        if view == "lateral":
            axis = np.array([-axis[1], axis[0]])
        focal = xy.mean(0) + conf["focal_distance"] * axis
        bearings = bearing(xy, focal)
        refs = []
        for (p, _, _, heading), b in zip(items, bearings, strict=True):
            if conf["panoramas"]:
                refs.append(
                    ImageRef(p, heading=float(b), pano_north=((180.0 - heading) % 360) / 360)
                )
            elif angle_diff(heading, b) <= conf["heading_tolerance"]:
                refs.append(ImageRef(p))
        if len(refs) >= conf["min_images"]:
            classes[cid] = refs
    groups: dict[tuple[int, int], list[tuple[int, int]]] = defaultdict(list)
    for cid in classes:
        groups[(cid[0] % stride, cid[1] % stride)].append(cid)
    return classes, [groups[k] for k in sorted(groups)]


VIEWS = ("frontal", "lateral")


def check_conf(conf: dict[str, Any], where: str) -> None:
    """Raise DatasetError naming ``where.key`` for an unusable option (before any scan)."""
    need_number(conf, "cell_size", where, "a number of metres above 0", lambda v: v > 0)
    need_int(conf, "group_stride", where)
    need_number(conf, "focal_distance", where, "a number of metres >= 0", lambda v: v >= 0)
    need_int(conf, "min_images", where)
    need_bool(conf, "panoramas", where)
    need_number(conf, "heading_tolerance", where, "a number of degrees from 0 to 180", _degrees)
    views = conf["views"]
    if not (isinstance(views, list) and views and all(v in VIEWS for v in views)):
        raise DatasetError(
            f"{where}.views must be a non-empty list of {' and '.join(VIEWS)}, got {views!r}"
        )


def _degrees(value: float) -> bool:
    return 0 <= value <= 180


def build(conf: dict[str, Any]) -> list[TrainSource]:
    from ...io.images import list_images

    root = require_dir(conf["root"], "SF-XL dataset")
    paths = [root / n for n in usable_names(list_images(root), root)]
    if conf["panoramas"]:
        check_panoramas(paths)
    sources: list[TrainSource] = []
    for view in conf["views"]:
        if view not in ("frontal", "lateral"):
            raise DatasetError(f"sf_xl.views: unknown view '{view}' (frontal or lateral)")
        classes, groups = build_classes(paths, conf, view)
        sources.append(SFXLSource(classes, groups, view))
    return sources


__all__ = [
    "MIN_PANORAMA_RATIO",
    "SFXLSource",
    "angle_diff",
    "bearing",
    "build",
    "check_panoramas",
    "parse_name",
    "principal_axis",
    "usable_names",
]
