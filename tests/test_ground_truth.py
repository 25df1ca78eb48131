"""Ground truth for megaloc-eval: the file format, UTM names, projections and EXIF GPS."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from conftest import utm_name
from PIL import Image

from megaloc_sfm.ground_truth import (
    GroundTruthError,
    latlon_to_local,
    latlon_to_utm,
    load_ground_truth,
    parse_utm_name,
    positives_within,
    read_ground_truth_file,
    utm_zone,
)


def test_ground_truth_file(tmp_path: Path) -> None:
    gt = tmp_path / "gt.txt"
    gt.write_text(
        "# comment line\n"
        "q1.jpg d2.jpg d0.jpg   # trailing comment\n"
        "q2.jpg\n"
        "q1.jpg d1.jpg\n"
        "qX.jpg d0.jpg\n"
        "q3.jpg dZ.jpg d1.jpg\n"
    )
    pos, notes = read_ground_truth_file(
        gt, ["q1.jpg", "q2.jpg", "q3.jpg", "q4.jpg"], ["d0.jpg", "d1.jpg", "d2.jpg"]
    )
    assert [p.tolist() for p in pos] == [[0, 1, 2], [], [1], []]
    joined = " ".join(notes)
    assert "1 query name" in joined and "1 database name" in joined and "1 query image" in joined
    with pytest.raises(GroundTruthError, match="names none"):
        read_ground_truth_file(gt, ["other.jpg"], ["d0.jpg"])
    with pytest.raises(GroundTruthError, match="not found"):
        read_ground_truth_file(tmp_path / "missing.txt", ["q1.jpg"], ["d0.jpg"])


def test_utm_and_local_projection() -> None:
    # the central meridian of zone 31 at the equator is (500000, 0) by definition
    e, n, zone, letter = latlon_to_utm(0.0, 3.0)
    assert (float(e), float(n), zone) == (pytest.approx(500000.0), pytest.approx(0.0, abs=1e-6), 31)
    # on the central meridian the northing is 0.9996 x the WGS84 meridian arc (4984944.38 m at 45°)
    _, n45, _, _ = latlon_to_utm(45.0, 3.0)
    assert float(n45) == pytest.approx(0.9996 * 4984944.378, abs=0.05)
    # the CN Tower, Toronto: 17T 630084 4833439 (a standard worked example)
    e, n, zone, letter = latlon_to_utm(43.642567, -79.387139)
    assert (round(float(e)), round(float(n)), zone, letter) == (630084, 4833439, 17, "T")
    assert utm_zone(60.0, 5.0) == (32, "V")  # the Norway exception
    assert latlon_to_utm(-33.87, 151.21)[1] > 6e6  # false northing in the south
    # a local plane and UTM agree on distances over a few hundred metres (UTM scale ~0.9997)
    lat = np.array([55.6980, 55.7000, 55.6990])
    lon = np.array([13.1950, 13.1970, 13.2000])
    xy = latlon_to_local(lat, lon)
    ue, un, _, _ = latlon_to_utm(lat, lon)
    for i, j in [(0, 1), (0, 2), (1, 2)]:
        d_local = float(np.hypot(*(xy[i] - xy[j])))
        d_utm = float(np.hypot(ue[i] - ue[j], un[i] - un[j]))
        assert d_utm / d_local == pytest.approx(1.0, abs=1e-3)


def test_utm_names_distance_threshold(tmp_path: Path) -> None:
    base_e, base_n = 387000.0, 6173000.0
    db = [utm_name(base_e + 10.0 * i, base_n) for i in range(6)]  # every 10 m along east
    queries = [utm_name(base_e + 3.0, base_n + 4.0), utm_name(base_e + 200.0, base_n)]
    assert parse_utm_name("sub/" + db[1])[:4] == (base_e + 10.0, base_n, 33, "U")
    assert parse_utm_name("plain.jpg") is None
    gt = load_ground_truth(tmp_path, queries, tmp_path, db, positive_dist=25.0)
    assert gt.source == "utm-names"
    # query 0 is 5 m from db 0, then sqrt(7^2+4^2)=8.1, 17.5, 27.3 m...: three within 25 m
    assert gt.positives[0].tolist() == [0, 1, 2]
    assert gt.positives[1].tolist() == []  # 150 m from the last one: no positive
    tight = load_ground_truth(tmp_path, queries, tmp_path, db, positive_dist=8.0)
    assert tight.positives[0].tolist() == [0]
    with pytest.raises(GroundTruthError, match="positive-dist"):
        load_ground_truth(tmp_path, queries, tmp_path, db, positive_dist=0.0)
    # names without coordinates and no GPS in EXIF: a clear error saying what to provide
    for n in ("a.png", "b.png"):
        Image.new("RGB", (8, 8)).save(tmp_path / n)
    with pytest.raises(GroundTruthError, match="--ground-truth"):
        load_ground_truth(tmp_path, ["a.png"], tmp_path, ["b.png"])


def test_nordland_names_without_zone_are_one_planar_grid(tmp_path: Path) -> None:
    """VPR-datasets-downloader's Nordland names: ``@0@north@@@@@index@@@@@@@@.jpg``."""
    db = [f"@0@{25.0 * i / 10.5:07.1f}@@@@@{i}@@@@@@@@.jpg" for i in range(12)]
    queries = [f"@0@{25.0 * i / 10.5:07.1f}@@@@@{i}@@@@@@@@.jpg" for i in (0, 5)]
    assert parse_utm_name(db[3])[:4] == (0.0, 7.1, None, "")
    gt = load_ground_truth(tmp_path, queries, tmp_path, db, positive_dist=25.0)
    assert gt.source == "utm-names"
    assert gt.positives[0].tolist() == list(range(11))  # up to 23.8 m away (10 frames)
    assert gt.positives[1].tolist()[:3] == [5, 4, 6] and len(gt.positives[1]) == 12


def test_positives_within_matches_brute_force() -> None:
    rng = np.random.default_rng(1)
    q, d = rng.uniform(0, 100, (30, 2)), rng.uniform(0, 100, (50, 2))
    got = positives_within(q, d, 20.0)
    for i in range(30):
        dist = np.linalg.norm(d - q[i], axis=1)
        assert sorted(got[i].tolist()) == np.flatnonzero(dist <= 20.0).tolist()
        assert np.all(np.diff(dist[got[i]]) >= 0)  # sorted by distance


def test_gps_ground_truth_from_lund_exif(data_dir: Path) -> None:
    from megaloc_sfm.io.exif import read_gps

    root = data_dir / "lund" / "images"
    names = sorted(p.name for p in root.glob("*.jpg"))
    queries, db = names[1::3], [n for i, n in enumerate(names) if i % 3 != 1]
    gt = load_ground_truth(root, queries, root, db, positive_dist=15.0)
    assert gt.source == "exif-gps"
    # positives agree with great-circle distances computed independently
    r = 6371008.8
    for qi, q in enumerate(queries):
        la, lo = read_gps(root / q)
        expect = []
        for di, d in enumerate(db):
            lb, lob = read_gps(root / d)
            dp, dl = math.radians(lb - la), math.radians(lob - lo)
            h = (
                math.sin(dp / 2) ** 2
                + math.cos(math.radians(la)) * math.cos(math.radians(lb)) * math.sin(dl / 2) ** 2
            )
            dist = 2 * r * math.asin(math.sqrt(h))
            assert abs(dist - 15.0) > 0.05  # no case on the edge of the threshold
            if dist <= 15.0:
                expect.append(di)
        assert sorted(gt.positives[qi].tolist()) == expect
    assert sum(len(p) > 0 for p in gt.positives) >= len(queries) - 1


def test_a_database_image_exactly_at_the_radius_is_a_positive(tmp_path: Path) -> None:
    e0, n0 = 387000.0, 6173000.0
    # 25 m east, 15 m east + 20 m north (a 3-4-5 triangle: 25 m), and 25.01 m east
    db = [utm_name(e0 + 25.0, n0), utm_name(e0 + 15.0, n0 + 20.0), utm_name(e0 + 25.01, n0)]
    gt = load_ground_truth(tmp_path, [utm_name(e0, n0)], tmp_path, db, positive_dist=25.0)
    assert gt.positives[0].tolist() == [0, 1]
    near = positives_within([[0.0, 0.0]], [[3.0, 4.0], [5.0, 0.0], [0.0, -5.5]], 5.0)
    assert near[0].tolist() == [0, 1]  # both exactly 5 m, in distance order (ties: as given)


def test_local_plane_across_the_antimeridian() -> None:
    # 0.002 degrees of longitude on the equator: the WGS84 equatorial radius x the angle
    expect = 6378137.0 * math.radians(0.002)  # 222.64 m
    xy = latlon_to_local([0.0, 0.0], [179.999, -179.999], origin=(0.0, 179.999))
    assert float(np.hypot(*(xy[1] - xy[0]))) == pytest.approx(expect, abs=0.01)
    assert xy[1, 0] == pytest.approx(expect, abs=0.01)  # east of the origin, not 40,000 km west
    xy = latlon_to_local([0.0], [-179.999], origin=(0.0, 179.999))
    assert xy[0].tolist() == [pytest.approx(expect, abs=0.01), pytest.approx(0.0, abs=1e-9)]


def test_default_origin_across_the_antimeridian(tmp_path: Path) -> None:
    """The default origin averages longitudes on the circle: points either side of 180 (UTM
    zones 60 and 1 in Fiji) are metres apart, not the 40,000 km of an arithmetic mean near 0."""
    expect = 6378137.0 * math.radians(0.002)
    xy = latlon_to_local([0.0, 0.0], [179.999, -179.999])
    assert float(np.hypot(*(xy[1] - xy[0]))) == pytest.approx(expect, abs=0.5)
    # the same through UTM names of zones 60 and 1 (Fiji, -16 degrees), 22 m apart
    q = "@821089.29@8228746.14@60@L@-16.0@179.9999@.jpg"
    d = "@178910.71@8228746.14@1@L@-16.0@-179.9999@.jpg"
    gt = load_ground_truth(tmp_path, [q], tmp_path, [d], positive_dist=25.0)
    assert gt.positives[0].tolist() == [0]


def test_one_zone_in_both_hemispheres_is_not_one_grid(tmp_path: Path) -> None:
    """Zone 33 north (band N) and south (band M, false northing 10,000 km) of the equator:
    the northings are of two grids, so distances come from the lat/lon fields."""
    # 0.0001 degrees either side of the equator on zone 33's central meridian (15 E): northings
    # of 0.9996 x 11.06 m of meridian arc, and 10,000 km (the false northing) minus that
    q = "@500000.00@11.05@33@N@0.0001@15.0@.jpg"
    d = "@500000.00@9999988.95@33@M@-0.0001@15.0@.jpg"
    # 0.0002 degrees of latitude at the equator: the meridian radius of curvature a(1 - e^2)
    f = 1 / 298.257223563
    expect = 6378137.0 * (1 - f * (2 - f)) * math.radians(0.0002)  # 22.11 m
    assert expect == pytest.approx(22.11, abs=0.01)
    gt = load_ground_truth(tmp_path, [q], tmp_path, [d], positive_dist=25.0)
    assert gt.positives[0].tolist() == [0]
    assert float(np.hypot(*(gt.query_xy[0] - gt.db_xy[0]))) == pytest.approx(expect, abs=0.05)
    assert (
        load_ground_truth(tmp_path, [q], tmp_path, [d], positive_dist=20.0).positives[0].size == 0
    )
    # without lat/lon fields nothing can join the two grids: refused
    with pytest.raises(GroundTruthError, match="several zones"):
        load_ground_truth(
            tmp_path, ["@500000@11@33@N@.jpg"], tmp_path, ["@500000@9999989@33@M@.jpg"]
        )


def test_utm_zone_exceptions_and_names_that_are_not_utm() -> None:
    # Svalbard (72-84 N, 0-42 E): only the odd zones 31, 33, 35, 37, split at 9, 21 and 33 E
    assert utm_zone(78.0, 20.0) == (33, "X")
    assert utm_zone(78.0, 8.0) == (31, "X")
    assert utm_zone(78.0, 21.0) == (35, "X")
    assert utm_zone(78.0, 40.0) == (37, "X")
    assert utm_zone(70.0, 20.0) == (34, "W")  # south of 72 N: the regular 6-degree zone
    # the fields follow the first '@' of the file name: a name with text before it is not one
    assert parse_utm_name("img@1@2@33@U@.jpg") is None
    assert parse_utm_name("sub/@1@2@33@U@.jpg")[:4] == (1.0, 2.0, 33, "U")
