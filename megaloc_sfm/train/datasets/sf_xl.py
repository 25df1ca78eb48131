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

- ``panoramas: true`` (SF-XL's processed 360 panoramas, as EigenPlaces uses):
  every image of the cell is cropped towards the focal point;
- ``panoramas: false`` (already cropped views): only images whose heading is
  within ``heading_tolerance`` degrees of the bearing to the focal point.

:func:`build` returns two sources, ``sf_xl_frontal`` and ``sf_xl_lateral``,
i.e. two sub-batches per iteration as in the paper.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from .base import DatasetError, ImageRef, TrainSource, choose, require_dir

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
    """``(utm_east, utm_north, heading)`` from an SF-XL file name; ValueError if it is not one."""
    fields = Path(name).name.split("@")
    if len(fields) < 10:
        raise ValueError(f"not an SF-XL name (need 10+ '@' fields): {name}")
    return float(fields[1]), float(fields[2]), float(fields[9])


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


def build(conf: dict[str, Any]) -> list[TrainSource]:
    from ...io.images import list_images

    root = require_dir(conf["root"], "SF-XL dataset")
    names = [n for n in list_images(root) if n.rsplit("/", 1)[-1].count("@") >= 9]
    if not names:
        raise DatasetError(f"no SF-XL images (@UTM_east@UTM_north@...@heading@... names) in {root}")
    paths = [root / n for n in names]
    sources: list[TrainSource] = []
    for view in conf["views"]:
        if view not in ("frontal", "lateral"):
            raise DatasetError(f"sf_xl.views: unknown view '{view}' (frontal or lateral)")
        classes, groups = build_classes(paths, conf, view)
        sources.append(SFXLSource(classes, groups, view))
    return sources


__all__ = ["SFXLSource", "angle_diff", "bearing", "build", "parse_name", "principal_axis"]
