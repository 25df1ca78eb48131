"""``msls``: Mapillary Street-Level Sequences, with hard-place batches from cached descriptors.

Layout (the MSLS release)::

    root/train_val/{city}/{query,database}/images/{key}.jpg
    root/train_val/{city}/{query,database}/postprocessed.csv   key, easting, northing, ...
    root/train_val/{city}/{query,database}/seq_info.csv        key, sequence_key, frame_number
    root/train_val/{city}/{query,database}/raw.csv             key, lon, lat, ca, captured_at, pano
                                                                (optional; pano optional)

Cities: ``cities: null`` (the default) takes every city folder under
``train_val/`` except MSLS's validation cities ``cph`` and ``sf``
(:data:`MSLS_VAL_CITIES`, the ``val`` split of mapillary_sls), which the
release ships in the same folder: training on them would leak MSLS val, the
benchmark the paper reports. An explicit ``cities:`` list is used as given (a
warning names any validation city in it).

Panoramas: rows of ``raw.csv`` with ``pano`` True (360 panoramas) are left out,
as mapillary_sls does (``exclude_panos``), and counted in the log;
``exclude_panoramas: false`` keeps them. A ``raw.csv`` without the column (or
no ``raw.csv``) means no panoramas.

Places: per city, images are visited in a fixed random order; an image at
least ``place_spacing`` metres from every earlier centre becomes a centre, and
its place holds the images within ``radius`` (25 m) of it, facing within
``max_angle`` degrees of it when ``raw.csv`` gives compass angles (``ca``),
from at least ``min_sequences`` sequences. A quadruplet takes its images from
as many different sequences as possible.

Batches: a sub-batch gathers similar-looking places at least
``place_spacing`` apart (CliqueMining-style hard places, see
``sampler.hard_place_batch``) when place descriptors are in force, else
random places. Descriptors come from two options, alone or together:

- ``descriptors``: an hloc-style global-descriptor .h5 whose names are image
  paths relative to ``root`` (e.g. written by ``megaloc-extract root``),
  extracted before training; a place's descriptor is the L2-normalised mean
  of its images'. Alone, it is in force for the whole run.
- ``refresh_every: N`` (iterations): as CliqueMining trains, the model being
  trained describes the places anew at iterations 0, N, 2N, ... (with a
  ``descriptors`` file, that file is in force until iteration N, and the first
  refresh is at N). A refresh describes ``refresh_places`` places drawn at
  random (seeded by the run's seed and the iteration) among those with at
  least ``train.images_per_place`` images (null: all of them), each by its
  first ``refresh_images`` images (averaged, L2-normalised), and the sub-batches
  until the next refresh are mined among those places only (see
  :mod:`megaloc_sfm.train.mining`, which runs it in the training loop).
  ``refresh_every: null`` (the default) never refreshes.
"""

from __future__ import annotations

import csv
import logging
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np

from ..sampler import hard_place_batch
from .base import (
    DatasetError,
    ImageRef,
    TrainSource,
    need_bool,
    need_int,
    need_names,
    need_number,
    need_path,
    require_dir,
)

logger = logging.getLogger(__name__)

MSLS_VAL_CITIES: tuple[str, ...] = ("cph", "sf")
"""The validation cities of MSLS (mapillary_sls ``default_cities['val']``)."""

_TRUE, _FALSE = ("true", "1"), ("false", "0", "")

default_conf: dict[str, Any] = {
    "root": None,
    "cities": None,
    "exclude_panoramas": True,
    "radius": 25.0,
    "place_spacing": 100.0,
    "max_angle": 45.0,
    "min_images": 4,
    "min_sequences": 2,
    "descriptors": None,
    "hard_pool": 4,
    # hard-place mining with the model being trained (None: never; see the module doc)
    "refresh_every": None,
    "refresh_places": 10000,
    "refresh_images": 1,
}


def _read_csv(path: Path) -> dict[str, dict[str, str]]:
    with path.open(newline="", encoding="utf-8-sig") as f:  # a BOM is no column name
        return {row["key"]: row for row in csv.DictReader(f)}


def _is_pano(value: str | None, raw_csv: Path, key: str) -> bool:
    """The ``pano`` field of a ``raw.csv`` row (True/False as pandas writes it; empty: False)."""
    text = (value or "").strip().lower()
    if text in _TRUE:
        return True
    if text in _FALSE:
        return False
    raise DatasetError(f"{raw_csv}: row {key}: pano must be True or False, got {value!r}")


def _compass(value: str | None, raw_csv: Path, key: str) -> float | None:
    """The ``ca`` (compass angle) field of a ``raw.csv`` row, None when absent or empty."""
    if value in (None, ""):
        return None
    try:
        return float(value)
    except ValueError:
        raise DatasetError(
            f"{raw_csv}: row {key}: ca (compass angle) must be a number, got {value!r}"
        ) from None


def read_city(city_dir: Path) -> list[dict[str, Any]]:
    """All images of one city: dicts with path, xy (easting, northing), seq, ca (or None)
    and pano (``raw.csv``'s ``pano`` column; False when the file or column is absent)."""
    images = []
    for sub in ("database", "query"):
        d = city_dir / sub
        post = d / "postprocessed.csv"
        if not post.is_file():
            continue
        rows = _read_csv(post)
        seqs = _read_csv(d / "seq_info.csv") if (d / "seq_info.csv").is_file() else {}
        raw_csv = d / "raw.csv"
        raw = _read_csv(raw_csv) if raw_csv.is_file() else {}
        for key, row in rows.items():
            try:
                xy = (float(row["easting"]), float(row["northing"]))
            except (KeyError, ValueError) as err:
                raise DatasetError(f"{post}: row {key} lacks easting/northing") from err
            raw_row = raw.get(key, {})
            images.append(
                {
                    "path": d / "images" / f"{key}.jpg",
                    "xy": xy,
                    "seq": seqs.get(key, {}).get("sequence_key", f"{sub}:{key}"),
                    "ca": _compass(raw_row.get("ca"), raw_csv, key),
                    "pano": _is_pano(raw_row.get("pano"), raw_csv, key),
                }
            )
    return images


def drop_panoramas(images: list[dict[str, Any]]) -> tuple[list[dict[str, Any]], int]:
    """``images`` without the 360 panoramas (``pano`` True), and how many were left out."""
    kept = [im for im in images if not im.get("pano")]
    return kept, len(images) - len(kept)


def make_places(images: list[dict[str, Any]], conf: dict[str, Any], seed: int = 0):
    """Places of one city: list of (centre xy, list of (ImageRef, sequence))."""
    from scipy.spatial import cKDTree

    if not images:
        return []
    xy = np.array([im["xy"] for im in images])
    tree = cKDTree(xy)
    order = np.random.default_rng(seed).permutation(len(images))
    centres: list[int] = []
    places = []
    for i in order.tolist():
        if centres and np.min(np.linalg.norm(xy[centres] - xy[i], axis=1)) < conf["place_spacing"]:
            continue
        centres.append(i)
        members = []
        for j in tree.query_ball_point(xy[i], conf["radius"]):
            ca_i, ca_j = images[i]["ca"], images[j]["ca"]
            facing_away = (
                ca_i is not None
                and ca_j is not None
                and abs((ca_i - ca_j + 180) % 360 - 180) > conf["max_angle"]
            )
            if facing_away:
                continue
            members.append((ImageRef(images[j]["path"]), images[j]["seq"]))
        if (
            len(members) >= conf["min_images"]
            and len({s for _, s in members}) >= conf["min_sequences"]
        ):
            places.append((xy[i], members))
    return places


def spread_sequences(rng: np.random.Generator, members: list[tuple[ImageRef, str]], k: int):
    """``k`` images of a place, taking one per sequence in turn (random order).

    Raises DatasetError when the place has fewer than ``k`` images.
    """
    if len(members) < k:
        raise DatasetError(f"an MSLS place has {len(members)} images, {k} are needed")
    by_seq: dict[str, list[ImageRef]] = defaultdict(list)
    for ref, seq in members:
        by_seq[seq].append(ref)
    pools = [by_seq[s] for s in sorted(by_seq)]
    pools = [[p[i] for i in rng.permutation(len(p))] for p in pools]
    pools = [pools[i] for i in rng.permutation(len(pools))]
    out: list[ImageRef] = []
    while len(out) < k:  # ends: every pass takes at least one image while any is left
        for pool in pools:
            if pool and len(out) < k:
                out.append(pool.pop())
    return out


class MSLSSource(TrainSource):
    """Places from nearby images of several sequences; hard-place batches when descriptors exist."""

    name = "msls"

    def __init__(self, places, city_of, conf: dict[str, Any], root: Path) -> None:
        self.places = places
        self.conf = conf
        # cities far apart: offset each city's positions so they never collide
        self.positions = np.array([c for c, _ in places]) + np.array(city_of)[:, None] * 1e7
        self.descriptors = None
        if conf["descriptors"]:
            self.descriptors = self._place_descriptors(Path(conf["descriptors"]), root)
        # descriptors of a refresh (train.mining): places[pool] described by the model
        self.pool: np.ndarray | None = None
        self.pool_descriptors: np.ndarray | None = None

    def set_mining(self, pool: np.ndarray, descriptors: np.ndarray) -> None:
        """Mine the next sub-batches among ``places[pool]`` (``pool`` ``[M]`` indices of
        usable places), described by ``descriptors`` ``[M, D]`` (unit-norm rows, or zero
        for a place none of whose images could be read)."""
        if len(pool) != len(descriptors):
            raise ValueError(f"{len(pool)} places and {len(descriptors)} descriptors")
        self.pool = np.asarray(pool, np.int64)
        self.pool_descriptors = np.asarray(descriptors, np.float32)

    def mining_images(self, place: int, count: int) -> list[ImageRef]:
        """The images that describe place ``place`` in a refresh: its first ``count``."""
        return [ref for ref, _ in self.places[place][1][:count]]

    def _place_descriptors(self, path: Path, root: Path) -> np.ndarray:
        from ...io.h5 import read_descriptors

        names, desc = read_descriptors(path)
        index = {n: i for i, n in enumerate(names)}
        out = np.zeros((len(self.places), desc.shape[1]), np.float32)
        missing = 0
        for p, (_, members) in enumerate(self.places):
            found = [index.get(ref.path.relative_to(root).as_posix()) for ref, _ in members]
            rows = [r for r in found if r is not None]
            missing += len(members) - len(rows)
            if rows:
                v = desc[rows].mean(0)
                out[p] = v / max(np.linalg.norm(v), 1e-12)
        if missing:
            logger.warning("%d MSLS images have no descriptor in %s", missing, path)
        return out

    @property
    def num_places(self) -> int:
        return len(self.places)

    def usable(self, per_place: int) -> np.ndarray:
        """Indices of the places with at least ``per_place`` images."""
        return np.flatnonzero([len(m) >= per_place for _, m in self.places])

    def check(self, places: int, per_place: int) -> None:
        usable = len(self.usable(per_place))
        if usable < places:
            raise DatasetError(
                f"dataset 'msls' has {usable} places with at least {per_place} images "
                f"(train.images_per_place), fewer than the {places} places per sub-batch; "
                "lower train.places_per_batch or train.images_per_place, or add cities"
            )

    def sample(self, rng: np.random.Generator, places: int, per_place: int) -> list[list[ImageRef]]:
        self.check(places, per_place)
        if self.pool is not None:  # a refresh's places and descriptors (train.mining)
            candidates, descriptors = self.pool, self.pool_descriptors
        else:
            candidates = self.usable(per_place)
            descriptors = None if self.descriptors is None else self.descriptors[candidates]
        if descriptors is not None:
            picked = hard_place_batch(
                rng,
                descriptors,
                self.positions[candidates],
                places,
                self.conf["place_spacing"],
                self.conf["hard_pool"],
            )
        else:
            picked = rng.choice(len(candidates), size=places, replace=False).tolist()
        return [spread_sequences(rng, self.places[candidates[i]][1], per_place) for i in picked]


def select_cities(base: Path, cities: list[str] | None) -> list[str]:
    """The city folders to train on: ``cities`` as given, or by default every city folder
    under ``base`` except MSLS's validation cities (:data:`MSLS_VAL_CITIES`)."""
    if cities:
        val = [c for c in cities if c in MSLS_VAL_CITIES]
        if val:
            logger.warning(
                "msls.cities names %s, MSLS's validation cities: do not report MSLS val "
                "results for weights trained on them",
                ", ".join(val),
            )
        return list(cities)
    present = sorted(d.name for d in base.iterdir() if d.is_dir() and d.name[0] != ".")
    chosen = [c for c in present if c not in MSLS_VAL_CITIES]
    left_out = [c for c in present if c in MSLS_VAL_CITIES]
    if left_out:
        logger.info(
            "msls: leaving out %s, MSLS's validation cities (list them in msls.cities to "
            "train on them)",
            ", ".join(left_out),
        )
    if not chosen:
        why = (
            f": only the validation cities {', '.join(left_out)}, left out by default "
            "(list them in msls.cities to train on them)"
            if left_out
            else ""
        )
        raise DatasetError(f"no MSLS training city folder under {base}{why}")
    return chosen


def check_conf(conf: dict[str, Any], where: str) -> None:
    """Raise DatasetError naming ``where.key`` for an unusable option (before any scan)."""
    need_names(conf, "cities", where, "city folder names")
    need_bool(conf, "exclude_panoramas", where)
    for key in ("radius", "place_spacing"):
        need_number(conf, key, where, "a number of metres above 0", lambda v: v > 0)
    need_number(conf, "max_angle", where, "a number of degrees from 0 to 180", _degrees)
    for key in ("min_images", "min_sequences", "hard_pool"):
        need_int(conf, key, where)
    need_path(conf, "descriptors", where, "a descriptor file (.h5), or null", optional=True)
    need_int(conf, "refresh_every", where, optional=True, what="iterations")
    need_int(conf, "refresh_places", where, optional=True, what="places")
    need_int(conf, "refresh_images", where)


def _degrees(value: float) -> bool:
    return 0 <= value <= 180


def build(conf: dict[str, Any]) -> list[TrainSource]:
    root = require_dir(conf["root"], "MSLS dataset")
    base = root / "train_val" if (root / "train_val").is_dir() else root
    cities = select_cities(base, conf["cities"])
    places, city_of = [], []
    panoramas = 0
    for c, city in enumerate(cities):
        if not (base / city).is_dir():
            raise DatasetError(f"MSLS city folder not found: {base / city}")
        images = read_city(base / city)
        if conf["exclude_panoramas"]:
            images, dropped = drop_panoramas(images)
            panoramas += dropped
        city_places = make_places(images, conf)
        places += city_places
        city_of += [c] * len(city_places)
    if panoramas:
        logger.info(
            "msls: left out %d panoramas (raw.csv pano=True); exclude_panoramas: false keeps them",
            panoramas,
        )
    if not places:
        raise DatasetError(f"no MSLS place with {conf['min_images']} images found under {base}")
    return [MSLSSource(places, city_of, conf, root)]
