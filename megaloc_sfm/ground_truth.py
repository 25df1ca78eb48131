"""Ground truth for place recognition: which database images show each query's place.

Three sources, tried in this order by :func:`load_ground_truth`:

1. a text file, one line per query: ``query_name pos_db_name ...`` (``#`` starts
   a comment), the layout of ``data/corridor/ground_truth.txt``;
2. UTM coordinates in the file names, the VPR-datasets convention
   ``@UTM_east@UTM_north@zone_number@zone_letter@lat@lon@...@.jpg``; positives
   are the database images within ``positive_dist`` metres;
3. GPS positions in EXIF, projected to metres on a local tangent plane.

The coordinate maths (WGS84 to UTM, to a local east/north plane) is written
here so that no projection library is needed.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .errors import UserError

logger = logging.getLogger(__name__)

# WGS84
_A = 6378137.0
_F = 1.0 / 298.257223563
_E2 = _F * (2.0 - _F)
_UTM_K0 = 0.9996
_UTM_LETTERS = "CDEFGHJKLMNPQRSTUVWXX"


class GroundTruthError(UserError, ValueError):
    """Ground truth that is missing, unreadable or does not match the images."""


@dataclass
class GroundTruth:
    """Positives of each query, as indices into the database list.

    ``positives[i]``: int64 array of database indices for query ``i`` (may be
    empty). ``query_xy`` / ``db_xy``: ``[N, 2]`` metres (east, north) when the
    ground truth comes from positions, else None.
    """

    positives: list[np.ndarray]
    source: str
    query_xy: np.ndarray | None = None
    db_xy: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)


# ----------------------------------------------------------------------------- coordinates


def utm_zone(lat: float, lon: float) -> tuple[int, str]:
    """UTM zone number and latitude band letter, with the Norway and Svalbard exceptions."""
    zone = math.floor((lon + 180.0) / 6.0) % 60 + 1
    if 56.0 <= lat < 64.0 and 3.0 <= lon < 12.0:
        zone = 32
    elif 72.0 <= lat < 84.0 and 0.0 <= lon < 42.0:
        zone = 31 if lon < 9.0 else 33 if lon < 21.0 else 35 if lon < 33.0 else 37
    letter = _UTM_LETTERS[min(max(math.floor((lat + 80.0) / 8.0), 0), 20)]
    return zone, letter


def latlon_to_utm(
    lat: float | np.ndarray, lon: float | np.ndarray, zone: int | None = None
) -> tuple[np.ndarray, np.ndarray, int, str]:
    """WGS84 degrees to UTM metres (Krüger series, millimetre accuracy within a zone).

    Args:
        lat, lon: degrees, scalars or arrays of the same shape.
        zone: force a zone (e.g. to put points of two zones on one grid);
            default: the zone of the first point.
    Returns:
        ``(east, north, zone, letter)``; the false northing of 10,000 km is
        added when the first point is south of the equator.
    """
    lat = np.asarray(lat, np.float64)
    lon = np.asarray(lon, np.float64)
    lat0, lon0 = float(lat.flat[0]), float(lon.flat[0])
    z, letter = utm_zone(lat0, lon0)
    zone = z if zone is None else zone
    lon_c = math.radians(-183.0 + 6.0 * zone)
    n = _F / (2.0 - _F)
    big_a = _A / (1.0 + n) * (1.0 + n**2 / 4.0 + n**4 / 64.0)
    alpha = (
        n / 2.0 - 2.0 * n**2 / 3.0 + 5.0 * n**3 / 16.0,
        13.0 * n**2 / 48.0 - 3.0 * n**3 / 5.0,
        61.0 * n**3 / 240.0,
    )
    phi = np.radians(lat)
    dlam = np.radians(lon) - lon_c
    c = 2.0 * math.sqrt(n) / (1.0 + n)
    t = np.sinh(np.arctanh(np.sin(phi)) - c * np.arctanh(c * np.sin(phi)))
    xi = np.arctan2(t, np.cos(dlam))
    eta = np.arctanh(np.sin(dlam) / np.sqrt(1.0 + t**2))
    east = eta.copy()
    north = xi.copy()
    for j, a_j in enumerate(alpha, start=1):
        east += a_j * np.cos(2 * j * xi) * np.sinh(2 * j * eta)
        north += a_j * np.sin(2 * j * xi) * np.cosh(2 * j * eta)
    east = 500000.0 + _UTM_K0 * big_a * east
    north = _UTM_K0 * big_a * north + (10000000.0 if lat0 < 0 else 0.0)
    return east, north, zone, letter


def latlon_to_local(
    lat: float | np.ndarray,
    lon: float | np.ndarray,
    origin: tuple[float, float] | None = None,
) -> np.ndarray:
    """WGS84 degrees to east/north metres on the plane tangent at ``origin``.

    Uses the ellipsoid's radii of curvature at the origin (equirectangular),
    so distances are exact to well under 0.1 % over a few kilometres.
    ``origin`` defaults to the mean position, the longitude averaged on the circle (points
    either side of the antimeridian average near 180, not 0). Returns float64 ``[N, 2]``.
    """
    lat = np.atleast_1d(np.asarray(lat, np.float64))
    lon = np.atleast_1d(np.asarray(lon, np.float64))
    if origin is None:
        rad = np.radians(lon)
        mean_lon = math.degrees(math.atan2(float(np.sin(rad).mean()), float(np.cos(rad).mean())))
        origin = (float(lat.mean()), mean_lon)
    phi0 = math.radians(origin[0])
    s = math.sin(phi0)
    meridian = _A * (1.0 - _E2) / (1.0 - _E2 * s * s) ** 1.5
    normal = _A / math.sqrt(1.0 - _E2 * s * s)
    dlon = (lon - origin[1] + 180.0) % 360.0 - 180.0  # across the antimeridian
    east = np.radians(dlon) * normal * math.cos(phi0)
    north = np.radians(lat - origin[0]) * meridian
    return np.stack([east, north], axis=1)


def parse_utm_name(
    name: str,
) -> tuple[float, float, int | None, str, float | None, float | None] | None:
    """``(east, north, zone, letter, lat, lon)`` from a VPR-style name, or None.

    ``"@0543256.96@4178906.92@10@S@37.75545@-122.49264@...@.jpg"``: the fields
    after the first ``@`` of the file name (a folder part is ignored). lat/lon
    are None when absent; so is the zone when its field is empty (Nordland's
    names, ``@0@north@@@@@index@...``, hold one planar grid).
    """
    base = name.rsplit("/", 1)[-1]
    parts = base.split("@")
    if len(parts) < 5 or parts[0] != "":
        return None
    try:
        east, north = float(parts[1]), float(parts[2])
        zone = int(parts[3]) if parts[3].strip() else None
    except ValueError:
        return None
    letter = parts[4].strip().upper()
    lat = lon = None
    if len(parts) >= 7:
        try:
            lat, lon = float(parts[5]), float(parts[6])
        except ValueError:
            lat = lon = None
    return east, north, zone, letter, lat, lon


# ----------------------------------------------------------------------------- positives


def positives_within(query_xy: np.ndarray, db_xy: np.ndarray, radius: float) -> list[np.ndarray]:
    """Database indices within ``radius`` metres of each query (Euclidean, in the plane).

    Args:
        query_xy: ``[Nq, 2]``; db_xy: ``[Nd, 2]``.
    Returns:
        ``Nq`` int64 arrays, each sorted by distance.
    """
    query_xy = np.asarray(query_xy, np.float64).reshape(-1, 2)
    db_xy = np.asarray(db_xy, np.float64).reshape(-1, 2)
    out: list[np.ndarray] = []
    step = max(1, 2**24 // max(len(db_xy), 1))
    for i in range(0, len(query_xy), step):
        d = np.linalg.norm(query_xy[i : i + step, None, :] - db_xy[None, :, :], axis=-1)
        for row in d:
            idx = np.flatnonzero(row <= radius)
            out.append(idx[np.argsort(row[idx], kind="stable")].astype(np.int64))
    return out


def read_ground_truth_file(
    path: str | Path, query_names: Sequence[str], db_names: Sequence[str]
) -> tuple[list[np.ndarray], list[str]]:
    """Positives from a ``query pos ...`` file (see the module docstring).

    Names in the file that are not among the queries or database images are
    skipped and counted in the returned notes (evaluating a subset is fine);
    a file that matches no query at all is an error. A query listed twice
    gets the union of its lines. Queries absent from the file get no positive.
    """
    path = Path(path)
    if not path.is_file():
        raise GroundTruthError(f"ground-truth file not found: {path}")
    q_index = {n: i for i, n in enumerate(query_names)}
    d_index = {n: i for i, n in enumerate(db_names)}
    sets: list[set[int]] = [set() for _ in query_names]
    listed: set[int] = set()
    unknown_q: list[str] = []
    unknown_d: set[str] = set()
    try:
        lines = path.read_text(encoding="utf-8-sig").splitlines()  # a BOM is no name
    except (OSError, UnicodeDecodeError) as err:
        raise GroundTruthError(f"cannot read ground-truth file {path}: {err}") from err
    for line in lines:
        fields = line.split("#", 1)[0].split()
        if not fields:
            continue
        q = q_index.get(fields[0])
        if q is None:
            unknown_q.append(fields[0])
            continue
        listed.add(q)
        for name in fields[1:]:
            d = d_index.get(name)
            if d is None:
                unknown_d.add(name)
            else:
                sets[q].add(d)
    if not listed:
        shown = ", ".join(unknown_q[:3]) or "(no lines)"
        raise GroundTruthError(
            f"ground-truth file {path} names none of the {len(query_names)} query images "
            f"(first names in the file: {shown}); check --queries and the file"
        )
    notes = []
    if unknown_q:
        notes.append(f"{len(unknown_q)} query name(s) in {path.name} are not among the queries")
    if unknown_d:
        notes.append(f"{len(unknown_d)} database name(s) in {path.name} are not in the database")
    if len(listed) < len(query_names):
        notes.append(f"{len(query_names) - len(listed)} query image(s) are not in {path.name}")
    return [np.array(sorted(s), np.int64) for s in sets], notes


def _utm_positions(names: Sequence[str]) -> list[tuple] | None:
    parsed = [parse_utm_name(n) for n in names]
    return None if any(p is None for p in parsed) else parsed  # type: ignore[return-value]


def _xy_from_utm(parsed_q: list[tuple], parsed_d: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
    zones = {(p[2], p[3][:1] >= "N") for p in parsed_q + parsed_d}
    if len(zones) == 1:
        return (
            np.array([p[:2] for p in parsed_q], np.float64),
            np.array([p[:2] for p in parsed_d], np.float64),
        )
    if any(p[4] is None for p in parsed_q + parsed_d):
        raise GroundTruthError(
            "image names carry UTM coordinates of several zones and no lat/lon fields; "
            "give a --ground-truth file instead"
        )
    lat = np.array([p[4] for p in parsed_q + parsed_d])
    lon = np.array([p[5] for p in parsed_q + parsed_d])
    xy = latlon_to_local(lat, lon)
    return xy[: len(parsed_q)], xy[len(parsed_q) :]


def _gps_positions(image_dir: Path, names: Sequence[str]) -> tuple[np.ndarray, list[str]]:
    from .io.exif import read_gps

    out = np.full((len(names), 2), np.nan)
    missing = []
    for i, n in enumerate(names):
        pos = read_gps(image_dir / n)
        if pos is None:
            missing.append(n)
        else:
            out[i] = pos
    return out, missing


def load_ground_truth(
    query_dir: str | Path,
    query_names: Sequence[str],
    db_dir: str | Path,
    db_names: Sequence[str],
    gt_file: str | Path | None = None,
    positive_dist: float = 25.0,
) -> GroundTruth:
    """Positives of every query, from the first source that applies (module docstring).

    Raises GroundTruthError when none does, saying what to provide.
    """
    if gt_file is not None:
        positives, notes = read_ground_truth_file(gt_file, query_names, db_names)
        return GroundTruth(positives, f"file:{gt_file}", notes=notes)
    if positive_dist <= 0:
        raise GroundTruthError(f"--positive-dist must be positive, got {positive_dist}")
    parsed_q, parsed_d = _utm_positions(query_names), _utm_positions(db_names)
    if parsed_q is not None and parsed_d is not None:
        q_xy, d_xy = _xy_from_utm(parsed_q, parsed_d)
        pos = positives_within(q_xy, d_xy, positive_dist)
        return GroundTruth(pos, "utm-names", q_xy, d_xy)
    q_ll, q_missing = _gps_positions(Path(query_dir), query_names)
    d_ll, d_missing = _gps_positions(Path(db_dir), db_names)
    if len(q_missing) == len(query_names) or len(d_missing) == len(db_names):
        raise GroundTruthError(
            "no ground truth: pass --ground-truth FILE (lines 'query_name positive_db_name ...'), "
            "or use image names with UTM coordinates (@east@north@zone@letter@...), or images "
            f"with GPS in EXIF (none found in {query_dir if q_missing else db_dir})"
        )
    notes = []
    if q_missing:
        notes.append(f"{len(q_missing)} query image(s) have no GPS in EXIF")
    if d_missing:
        notes.append(f"{len(d_missing)} database image(s) have no GPS in EXIF (never positive)")
    both = np.concatenate([q_ll, d_ll])
    ok = ~np.isnan(both[:, 0])
    origin = (float(both[ok, 0].mean()), float(both[ok, 1].mean()))
    q_xy = np.full_like(q_ll, np.nan)
    d_xy = np.full_like(d_ll, np.nan)
    qo, do = ~np.isnan(q_ll[:, 0]), ~np.isnan(d_ll[:, 0])
    q_xy[qo] = latlon_to_local(q_ll[qo, 0], q_ll[qo, 1], origin)
    d_xy[do] = latlon_to_local(d_ll[do, 0], d_ll[do, 1], origin)
    far = np.where(np.isnan(d_xy), np.inf, d_xy)  # no GPS: never within the radius
    pos = positives_within(np.nan_to_num(q_xy, nan=np.inf), far, positive_dist)
    pos = [p if qo[i] else np.zeros(0, np.int64) for i, p in enumerate(pos)]
    return GroundTruth(pos, "exif-gps", q_xy, d_xy, notes=notes)
