"""What every training dataset provides: places made of images, sampled as quadruplets.

A training *source* yields one sub-batch at a time: ``places`` groups of
``per_place`` images, each group showing one place (one class of the
multi-similarity loss) and no two groups showing the same place. How groups
are formed is what differs between datasets (GSV-Cities places, SF-XL cells,
COLMAP covisibility, pose proximity, ...).
"""

from __future__ import annotations

import contextlib
import logging
import math
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from ...errors import UserError

logger = logging.getLogger(__name__)


class DatasetError(UserError, ValueError):
    """A training dataset that cannot be used (missing files, bad layout, too few places)."""


@dataclass(frozen=True)
class ImageRef:
    """One training image: a file, and for 360 panoramas the heading of the crop to take.

    ``heading`` is a compass bearing in degrees (0 = north, 90 = east) or None
    for an ordinary image used whole. ``pano_north`` is the horizontal position
    of north in the panorama, as a fraction of its width.
    """

    path: Path
    heading: float | None = None
    pano_north: float = 0.5


class TrainSource(ABC):
    """A dataset that can draw sub-batches of quadruplets (abstract).

    Subclasses set ``name`` and implement :meth:`sample`.
    """

    name: str = "source"

    @abstractmethod
    def sample(self, rng: np.random.Generator, places: int, per_place: int) -> list[list[ImageRef]]:
        """``places`` lists of ``per_place`` images; list i is class i of the sub-batch."""

    @property
    @abstractmethod
    def num_places(self) -> int:
        """How many places (or candidate groups) the source holds, for logs and checks."""

    def check(self, places: int, per_place: int) -> None:
        """Raise DatasetError when a sub-batch of this size cannot be drawn."""
        if self.num_places < places:
            raise DatasetError(
                f"dataset '{self.name}' has {self.num_places} usable places with at least "
                f"{per_place} images, fewer than the {places} places per sub-batch; lower "
                "train.places_per_batch or add data"
            )

    def load(self, ref: ImageRef) -> np.ndarray:
        """Read one image as uint8 RGB ``[H, W, 3]`` (the crop for panoramas)."""
        from ...io.images import read_image

        image = read_image(ref.path)
        if ref.heading is None:
            return image
        return crop_panorama(image, ref.heading, ref.pano_north)


def crop_panorama(
    pano: np.ndarray, heading: float, pano_north: float = 0.5, fov: float = 360 / 6.5
) -> np.ndarray:
    """A square-ish crop of an equirectangular panorama ``[H, W, 3]`` centred on ``heading``.

    The crop spans ``fov`` degrees horizontally (SF-XL crops: 512 px of a
    3328 px panorama) and the full height, wrapping around the seam.
    """
    w = pano.shape[1]
    centre = (pano_north + heading / 360.0) % 1.0 * w
    width = max(1, round(w * fov / 360.0))
    start = round(centre - width / 2)
    cols = np.arange(start, start + width) % w
    return np.ascontiguousarray(pano[:, cols])


def choose(rng: np.random.Generator, items: list, k: int) -> list:
    """``k`` distinct items drawn uniformly (in random order)."""
    idx = rng.choice(len(items), size=k, replace=False)
    return [items[i] for i in idx]


def sample_groups(
    rng: np.random.Generator, groups: list[list[ImageRef]], places: int, per_place: int
) -> list[list[ImageRef]]:
    """Draw ``places`` distinct groups and ``per_place`` distinct images from each.

    Groups with fewer than ``per_place`` images are never drawn.
    """
    usable = [g for g in groups if len(g) >= per_place]
    if len(usable) < places:
        raise DatasetError(
            f"only {len(usable)} places have at least {per_place} images; {places} are needed"
        )
    return [choose(rng, g, per_place) for g in choose(rng, usable, places)]


class GroupSource(TrainSource):
    """Places given as lists of images (``self.groups``), drawn with :func:`sample_groups`."""

    groups: list[list[ImageRef]]

    @property
    def num_places(self) -> int:
        return len(self.groups)

    def check(self, places: int, per_place: int) -> None:
        """Only groups of at least ``per_place`` images can be drawn: count those."""
        usable = sum(len(g) >= per_place for g in self.groups)
        if usable < places:
            raise DatasetError(
                f"dataset '{self.name}' has {usable} places with at least {per_place} images "
                f"(train.images_per_place), fewer than the {places} places per sub-batch; "
                "lower train.places_per_batch or train.images_per_place, or add data"
            )

    def sample(self, rng: np.random.Generator, places: int, per_place: int) -> list[list[ImageRef]]:
        return sample_groups(rng, self.groups, places, per_place)


def need_int(
    conf: dict[str, Any],
    key: str,
    where: str,
    low: int = 1,
    optional: bool = False,
    what: str = "",
) -> None:
    """``conf[key]`` is an integer of at least ``low`` (a string of digits is converted),
    or null when ``optional``; else DatasetError naming ``where.key`` (and ``what`` the
    integer counts, e.g. iterations)."""
    value = conf[key]
    if value is None and optional:
        return
    if isinstance(value, str):
        with contextlib.suppress(ValueError):
            value = conf[key] = int(value)
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= low):
        kind = f"a number of {what}" if what else "an integer"
        null = ", or null" if optional else ""
        raise DatasetError(f"{where}.{key} must be {kind} >= {low}{null}, got {value!r}")


def need_number(
    conf: dict[str, Any],
    key: str,
    where: str,
    what: str,
    ok: Callable[[float], bool],
) -> None:
    """``conf[key]`` is a finite number that passes ``ok`` (a numeric string such as ``1e-2``,
    which YAML reads as text, is converted); else DatasetError naming ``where.key``."""
    value = conf[key]
    if isinstance(value, str):
        with contextlib.suppress(ValueError):
            value = conf[key] = float(value)
    number = isinstance(value, int | float) and not isinstance(value, bool)
    if not (number and math.isfinite(value) and ok(value)):
        raise DatasetError(f"{where}.{key} must be {what}, got {value!r}")


def need_bool(conf: dict[str, Any], key: str, where: str) -> None:
    """``conf[key]`` is true or false; else DatasetError naming ``where.key``."""
    if not isinstance(conf[key], bool):
        raise DatasetError(f"{where}.{key} must be true or false, got {conf[key]!r}")


def need_names(conf: dict[str, Any], key: str, where: str, what: str) -> None:
    """``conf[key]`` is null or a list of non-empty strings (``what``: e.g. city names)."""
    value = conf[key]
    if value is None:
        return
    if not (isinstance(value, list) and all(isinstance(v, str) and v for v in value)):
        raise DatasetError(f"{where}.{key} must be a list of {what} or null, got {value!r}")


def need_path(conf: dict[str, Any], key: str, where: str, what: str, optional: bool) -> None:
    """``conf[key]`` is a non-empty path (or null when ``optional``); an empty one would
    mean the working directory."""
    value = conf[key]
    if value is None and optional:
        return
    if not isinstance(value, str | Path):
        raise DatasetError(f"{where}.{key} must be the path of {what}, got {value!r}")
    if not str(value).strip():
        raise DatasetError(f"{where}.{key} is empty: give the path of {what}")


def require_dir(path: str | Path, what: str) -> Path:
    """``path`` as a Path, or DatasetError naming ``what`` when it is not a folder."""
    path = Path(path)
    if not path.is_dir():
        raise DatasetError(f"{what} not found: {path} (check the dataset's 'root' option)")
    return path
