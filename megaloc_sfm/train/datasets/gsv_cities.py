"""``gsv_cities``: the GSV-Cities layout (Ali-bey et al. 2022).

Layout::

    root/Dataframes/{city}.csv   columns place_id, year, month, northdeg, city_id, lat, lon, panoid
    root/Images/{city}/{city}_{place_id:07d}_{year:04d}_{month:02d}_{northdeg:03d}_{lat}_{lon}_{panoid}.jpg

Places are already separated by at least 100 m, so a sub-batch is simply
``places`` random places with at least ``min_images`` images each, and
``per_place`` random images of each, as in the GSV-Cities recipe.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

from .base import DatasetError, GroupSource, ImageRef, TrainSource, require_dir

default_conf: dict[str, Any] = {"root": None, "cities": None, "min_images": 4}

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
    with path.open(newline="") as f:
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

    def __init__(self, root: str | Path, cities: list[str] | None = None, min_images: int = 4):
        self.root = require_dir(root, "GSV-Cities dataset")
        if not cities:
            cities = sorted(p.stem for p in (self.root / "Dataframes").glob("*.csv"))
        if not cities:
            raise DatasetError(f"no Dataframes/*.csv under {self.root}")
        self.groups: list[list[ImageRef]] = []
        for city in cities:
            for _, refs in sorted(read_city(self.root, city).items()):
                if len(refs) >= min_images:
                    self.groups.append(refs)
        missing = [r.path for g in self.groups[:50] for r in g if not r.path.is_file()]
        if missing:
            raise DatasetError(f"GSV-Cities image not found: {missing[0]} (wrong root?)")


def build(conf: dict[str, Any]) -> list[TrainSource]:
    return [GSVCitiesSource(conf["root"], conf["cities"], conf["min_images"])]
