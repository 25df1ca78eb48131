"""EXIF readers: GPS and focal length, on the Lund photos and on written test files."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from megaloc_sfm.io.exif import (
    ExifReadError,
    focal_px_from_tags,
    read_focal_px,
    read_gps,
    read_gps_position,
)


def _haversine(a: tuple[float, float], b: tuple[float, float]) -> float:
    r = 6371008.8
    p1, p2 = math.radians(a[0]), math.radians(b[0])
    dp, dl = p2 - p1, math.radians(b[1] - a[1])
    h = math.sin(dp / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    return 2 * r * math.asin(math.sqrt(h))


def test_lund_gps_is_a_street_walk(data_dir: Path) -> None:
    names = sorted((data_dir / "lund" / "images").glob("*.jpg"))
    assert len(names) == 29
    pos = [read_gps_position(p) for p in names]
    assert all(p is not None for p in pos)
    lat = np.array([p.lat for p in pos])
    lon = np.array([p.lon for p in pos])
    # Lund, Sweden: north and east of Greenwich, so the N/E references keep the signs positive
    assert np.all((lat > 55.6) & (lat < 55.8)) and np.all((lon > 13.1) & (lon < 13.3))
    assert all(p.alt is not None and 0 < p.alt < 200 for p in pos)
    steps = [_haversine((lat[i], lon[i]), (lat[i + 1], lon[i + 1])) for i in range(28)]
    total = _haversine((lat[0], lon[0]), (lat[-1], lon[-1]))
    # photos taken in sequence along a ~170 m walk: small steps, a long way end to end
    assert max(steps) < 40 and 80 < sum(steps) < 400 and total > 50
    assert read_gps(names[0]) == (pos[0].lat, pos[0].lon)


def test_lund_focal_from_35mm_equivalent(data_dir: Path) -> None:
    path = data_dir / "lund" / "images" / "01.jpg"
    f = read_focal_px(path)
    # the file says FocalLengthIn35mmFilm = 35 and the image is 1024 wide
    with Image.open(path) as im:
        f35 = im.getexif().get_ifd(0x8769)[0xA405]
    assert f == pytest.approx(f35 / 36.0 * 1024)
    # at half resolution the focal length in pixels halves
    assert read_focal_px(path, 512, 384) == pytest.approx(f / 2)


def _jpeg_with_exif(path: Path, size: tuple[int, int], exif_tags: dict, gps_tags: dict) -> Path:
    im = Image.new("RGB", size, (120, 80, 40))
    ex = Image.Exif()
    ifd = ex.get_ifd(0x8769)
    ifd.update(exif_tags)
    gps = ex.get_ifd(0x8825)
    gps.update(gps_tags)
    im.save(path, exif=ex)
    return path


def test_southern_western_gps_below_sea_level(tmp_path: Path) -> None:
    path = _jpeg_with_exif(
        tmp_path / "a.jpg",
        (64, 48),
        {},
        {1: "S", 2: (33.0, 30.0, 36.0), 3: "W", 4: (70.0, 15.0, 0.0), 5: b"\x01", 6: 12.5},
    )
    pos = read_gps_position(path)
    assert pos is not None
    assert pos.lat == pytest.approx(-(33 + 30 / 60 + 36 / 3600))
    assert pos.lon == pytest.approx(-70.25)
    assert pos.alt == pytest.approx(-12.5)


def test_focal_plane_resolution_rescaled_to_the_image(tmp_path: Path) -> None:
    # 8 mm lens, 200 pixels per mm on the sensor, photo stored at 640x480 of a 1280x960 capture
    tags = {0x920A: 8.0, 0xA20E: 200.0, 0xA210: 4, 0xA002: 1280, 0xA003: 960}
    path = _jpeg_with_exif(tmp_path / "b.jpg", (640, 480), tags, {})
    assert read_focal_px(path) == pytest.approx(8.0 * 200.0 * 0.5)
    # inch units (2): 5080 px/inch = 200 px/mm
    tags_inch = {0x920A: 8.0, 0xA20E: 5080.0, 0xA210: 2}
    assert focal_px_from_tags(tags_inch, 1280, 960) == pytest.approx(1600.0)
    # focal length alone needs the sensor width
    assert focal_px_from_tags({0x920A: 8.0}, 1280, 960) is None
    assert focal_px_from_tags({0x920A: 8.0}, 1280, 960, sensor_width_mm=6.4) == pytest.approx(1600)


def test_no_exif_and_bad_files(tmp_path: Path) -> None:
    plain = tmp_path / "plain.png"
    Image.new("RGB", (32, 32)).save(plain)
    assert read_gps(plain) is None
    assert read_focal_px(plain) is None
    nofix = _jpeg_with_exif(
        tmp_path / "nofix.jpg", (32, 32), {}, {1: "N", 2: (0.0, 0.0, 0.0), 3: "E", 4: (0.0,)}
    )
    assert read_gps(nofix) is None  # (0, 0) is what cameras write without a fix
    bad = tmp_path / "bad.jpg"
    bad.write_bytes(b"not an image")
    with pytest.raises(ExifReadError, match=r"bad\.jpg"):
        read_gps(bad)
