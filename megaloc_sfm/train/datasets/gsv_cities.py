"""``gsv_cities``: the GSV-Cities layout (Ali-bey et al. 2022).

Layout::

    root/Dataframes/{city}.csv   columns place_id, year, month, northdeg, city_id, lat, lon, panoid
    root/Images/{city}/{city}_{place_id:07d}_{year:04d}_{month:02d}_{northdeg:03d}_{lat}_{lon}_{panoid}.jpg

Places are already separated by at least 100 m, so a sub-batch is ``places``
random places with at least ``min_images`` images each, and ``per_place``
random images of each. As in the GSV-Cities recipe (its loader shuffles the
places within each city and does not shuffle across cities), the places of a
sub-batch come from one city, which gives harder negatives: the city is drawn
with a probability proportional to its places. ``same_city: false`` draws from
all cities at once.
"""

from __future__ import annotations

import csv
import logging
from pathlib import Path
from typing import Any

import numpy as np

from .base import (
    DatasetError,
    GroupSource,
    ImageRef,
    TrainSource,
    need_bool,
    need_int,
    need_names,
    require_dir,
    sample_groups,
)

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {"root": None, "cities": None, "min_images": 4, "same_city": True}

COLUMNS = ("place_id", "year", "month", "northdeg", "city_id", "lat", "lon", "panoid")
INT_COLUMNS = ("place_id", "year", "month", "northdeg")  # formatted as integers in file names


def image_name(row: dict[str, str]) -> str:
    """The GSV-Cities file name of one dataframe row (values as written in the csv)."""
    return (
        f"{row['city_id']}_{int(row['place_id']):07d}_{int(row['year']):04d}_"
        f"{int(row['month']):02d}_{int(row['northdeg']):03d}_{row['lat']}_{row['lon']}_"
        f"{row['panoid']}.jpg"
    )


def read_city(root: Path, city: str) -> dict[int, list[ImageRef]]:
    """Images per place_id of one city, from ``Dataframes/{city}.csv``."""
    path = root / "Dataframes" / f"{city}.csv"
    if not path.is_file():
        raise DatasetError(f"GSV-Cities dataframe not found: {path}")
    with path.open(newline="", encoding="utf-8-sig") as f:  # a BOM is no column name
        reader = csv.DictReader(f)
        missing = [c for c in COLUMNS if c not in (reader.fieldnames or [])]
        if missing:
            raise DatasetError(f"{path} lacks the column(s) {', '.join(missing)}")
        places: dict[int, list[ImageRef]] = {}
        for row in reader:
            if any(row.get(c) is None for c in COLUMNS):
                raise DatasetError(f"{path}:{reader.line_num}: the row has too few columns")
            bad = [c for c in INT_COLUMNS if not _is_int_text(row[c])]
            if bad:
                raise DatasetError(
                    f"{path}:{reader.line_num}: {bad[0]} must be an integer, got {row[bad[0]]!r}"
                )
            ref = ImageRef(root / "Images" / row["city_id"] / image_name(row))
            places.setdefault(int(row["place_id"]), []).append(ref)
    return places


def _is_int_text(text: str) -> bool:
    try:
        int(text)
    except ValueError:
        return False
    return True


class GSVCitiesSource(GroupSource):
    """Places of the GSV-Cities dataframes (ids are per city)."""

    name = "gsv_cities"

    def __init__(
        self,
        root: str | Path,
        cities: list[str] | None = None,
        min_images: int = 4,
        same_city: bool = True,
    ) -> None:
        self.root = require_dir(root, "GSV-Cities dataset")
        if not cities:
            cities = sorted(p.stem for p in (self.root / "Dataframes").glob("[!.]*.csv"))
        if not cities:
            raise DatasetError(f"no Dataframes/*.csv under {self.root}")
        self.groups: list[list[ImageRef]] = []
        self.by_city: list[list[list[ImageRef]]] = []  # the groups of each city
        for city in cities:
            places = sorted(read_city(self.root, city).items())
            kept = [g for _, g in places if len(g) >= min_images]
            self.groups.extend(kept)
            self.by_city.append(kept)
        self.same_city = same_city
        self._mixed_warned = False
        self._fits: dict[tuple[int, int], list[list[list[ImageRef]]]] = {}  # (places, per_place)
        missing = [r.path for g in self.groups[:50] for r in g if not r.path.is_file()]
        if missing:
            raise DatasetError(f"GSV-Cities image not found: {missing[0]} (wrong root?)")

    def sample(self, rng: np.random.Generator, places: int, per_place: int) -> list[list[ImageRef]]:
        """``places`` places of one city (drawn in proportion to its usable places), or of all
        cities with ``same_city: false`` or when no city has ``places`` usable places."""
        if not self.same_city:
            return sample_groups(rng, self.groups, places, per_place)
        fits = self._fits.get((places, per_place))
        if fits is None:  # the same shape every iteration: filter the cities once
            usable = [[g for g in groups if len(g) >= per_place] for groups in self.by_city]
            fits = self._fits[places, per_place] = [u for u in usable if len(u) >= places]
        if not fits:
            if not self._mixed_warned:
                logger.warning(
                    "gsv_cities: no city has %d places with at least %d images; sub-batches mix "
                    "cities",
                    places,
                    per_place,
                )
                self._mixed_warned = True
            return sample_groups(rng, self.groups, places, per_place)
        sizes = np.array([len(u) for u in fits], dtype=float)
        city = int(rng.choice(len(fits), p=sizes / sizes.sum()))
        return sample_groups(rng, fits[city], places, per_place)


def check_conf(conf: dict[str, Any], where: str) -> None:
    """Raise DatasetError naming ``where.key`` for an unusable option (before any scan)."""
    need_names(conf, "cities", where, "city names (Dataframes/CITY.csv)")
    need_int(conf, "min_images", where)
    need_bool(conf, "same_city", where)


def build(conf: dict[str, Any]) -> list[TrainSource]:
    return [GSVCitiesSource(conf["root"], conf["cities"], conf["min_images"], conf["same_city"])]
