"""What EXIF tells about a photo: GPS position, focal length in pixels, and the camera.

Read with Pillow. Every reader returns ``None`` when the tag is missing or
unusable (a file without EXIF is normal, not an error); a file that cannot be
opened at all raises :class:`ExifReadError`.
"""

from __future__ import annotations

import contextlib
import logging
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..errors import UserError

logger = logging.getLogger(__name__)

# EXIF tag numbers (EXIF 2.32 / TIFF 6.0)
_EXIF_IFD = 0x8769
_GPS_IFD = 0x8825
_GPS_LAT_REF, _GPS_LAT, _GPS_LON_REF, _GPS_LON, _GPS_ALT_REF, _GPS_ALT = 1, 2, 3, 4, 5, 6
_FOCAL_LENGTH = 0x920A
_FOCAL_35MM = 0xA405
_FOCAL_PLANE_XRES = 0xA20E
_FOCAL_PLANE_UNIT = 0xA210
_EXIF_WIDTH = 0xA002
_EXIF_HEIGHT = 0xA003
_MAKE, _MODEL, _LENS_MODEL, _DIGITAL_ZOOM = 0x010F, 0x0110, 0xA434, 0xA404
# FocalPlaneResolutionUnit -> millimetres per unit (2 = inch is the EXIF default)
_UNIT_MM = {1: 25.4, 2: 25.4, 3: 10.0, 4: 1.0, 5: 1e-3}
# the diagonal-free convention used by OpenSfM and COLMAP: a 35 mm frame is 36 mm wide
_FILM_WIDTH_MM = 36.0


class ExifReadError(UserError, OSError):
    """An image file that cannot be opened to read its EXIF."""


@dataclass(frozen=True)
class GpsPosition:
    """A WGS84 position: degrees (north and east positive), altitude in metres or None."""

    lat: float
    lon: float
    alt: float | None = None


def _exif(path: str | Path) -> tuple[Any, tuple[int, int]]:
    """The EXIF and the stored size, from the header: of an image of any size (Pillow's
    decompression-bomb limit is for decoding pixels, which this does not)."""
    from PIL import Image

    from .images import open_header

    path = Path(path)
    try:
        with open_header(path) as im:
            return im.getexif(), im.size
    except (OSError, Image.DecompressionBombError) as err:  # UnidentifiedImageError: OSError
        raise ExifReadError(f"cannot read image {path} for its EXIF: {err}") from err


def _float(value: Any) -> float | None:
    try:
        out = float(value)
    except (TypeError, ValueError, ZeroDivisionError):
        return None
    return out if out == out else None  # NaN (e.g. a 0/0 rational) counts as missing


def _dms(value: Any) -> float | None:
    """Degrees from an EXIF (degrees, minutes, seconds) triple (or a single number)."""
    if isinstance(value, tuple | list):
        parts = [_float(v) for v in value]
        numbers = [p for p in parts if p is not None]
        if not parts or len(numbers) < len(parts):
            return None
        return sum(p / 60.0**i for i, p in enumerate(numbers[:3]))
    return _float(value)


def _ref(value: Any) -> str:
    if isinstance(value, bytes):
        value = value.decode(errors="ignore")
    return str(value or "").strip("\x00 ").upper()


def gps_from_tags(gps: dict[int, Any]) -> GpsPosition | None:
    """A :class:`GpsPosition` from a GPS IFD ``{tag: value}``, or None if incomplete.

    (0, 0) is taken as "no fix": cameras write it when they have no position.
    """
    lat, lon = _dms(gps.get(_GPS_LAT)), _dms(gps.get(_GPS_LON))
    if lat is None or lon is None:
        return None
    if _ref(gps.get(_GPS_LAT_REF)) == "S":
        lat = -lat
    if _ref(gps.get(_GPS_LON_REF)) == "W":
        lon = -lon
    if not (-90.0 <= lat <= 90.0 and -180.0 <= lon <= 180.0) or (lat == 0.0 and lon == 0.0):
        return None
    alt = _float(gps.get(_GPS_ALT))
    ref = gps.get(_GPS_ALT_REF)
    if alt is not None and (ref == 1 or ref == b"\x01"):
        alt = -alt  # below sea level
    return GpsPosition(lat, lon, alt)


def read_gps_position(path: str | Path) -> GpsPosition | None:
    """Latitude, longitude and altitude from the GPS IFD of ``path``, or None."""
    exif, _ = _exif(path)
    try:
        gps = dict(exif.get_ifd(_GPS_IFD))
    except (KeyError, ValueError, TypeError):
        return None
    return gps_from_tags(gps) if gps else None


def read_gps(path: str | Path) -> tuple[float, float] | None:
    """``(lat, lon)`` in degrees from the EXIF of ``path``, or None when it has no GPS fix."""
    pos = read_gps_position(path)
    return None if pos is None else (pos.lat, pos.lon)


def focal_px_from_tags(
    tags: dict[int, Any], width: int, height: int, sensor_width_mm: float | None = None
) -> float | None:
    """Focal length in pixels of a ``width`` x ``height`` image from EXIF IFD tags.

    In order: ``FocalLengthIn35mmFilm`` (f35 / 36 mm * the long side), then
    ``FocalLength`` with ``FocalPlaneXResolution`` (pixels per sensor unit,
    rescaled from ``ExifImageWidth`` to the actual image), then ``FocalLength``
    with ``sensor_width_mm`` (the sensor's long side) when given.
    """
    long_side = float(max(width, height))
    f35 = _float(tags.get(_FOCAL_35MM))
    if f35 is not None and f35 > 0:
        return f35 / _FILM_WIDTH_MM * long_side
    f_mm = _float(tags.get(_FOCAL_LENGTH))
    if f_mm is None or f_mm <= 0:
        return None
    xres = _float(tags.get(_FOCAL_PLANE_XRES))
    unit = tags.get(_FOCAL_PLANE_UNIT, 2)
    if xres is not None and xres > 0 and int(unit) in _UNIT_MM:
        px_per_mm = xres / _UNIT_MM[int(unit)]
        exif_w, exif_h = _float(tags.get(_EXIF_WIDTH)), _float(tags.get(_EXIF_HEIGHT))
        scale = 1.0
        if exif_w and exif_h and exif_w > 0 and exif_h > 0:
            scale = long_side / max(exif_w, exif_h)  # the image was resized after capture
        return f_mm * px_per_mm * scale
    if sensor_width_mm is not None and sensor_width_mm > 0:
        return f_mm / sensor_width_mm * long_side
    return None


def read_focal_px(
    path: str | Path,
    width: int | None = None,
    height: int | None = None,
    sensor_width_mm: float | None = None,
) -> float | None:
    """Focal length in pixels from the EXIF of ``path`` (see :func:`focal_px_from_tags`).

    ``width``/``height`` default to the image's own size; pass them when the
    image is used at another resolution.
    """
    exif, size = _exif(path)
    width = size[0] if width is None else width
    height = size[1] if height is None else height
    tags: dict[int, Any] = dict(exif)
    with contextlib.suppress(KeyError, ValueError, TypeError):
        tags.update(exif.get_ifd(_EXIF_IFD))
    return focal_px_from_tags(tags, width, height, sensor_width_mm)


def read_camera_key(path: str | Path) -> tuple[Any, ...] | None:
    """What the photos one camera took at one zoom have in common: ``(make, model, lens,
    focal length in mm, 35 mm focal length, digital zoom, width, height)`` of ``path``
    (the stored size, the orientation tag ignored, as pycolmap reads the pixels); None
    when its EXIF gives no focal length."""
    exif, size = _exif(path)
    sub: dict[int, Any] = {}
    with contextlib.suppress(KeyError, ValueError, TypeError):
        sub = dict(exif.get_ifd(_EXIF_IFD))
    focal, focal_35 = _float(sub.get(_FOCAL_LENGTH)), _float(sub.get(_FOCAL_35MM))
    if not focal and not focal_35:
        return None
    zoom = _float(sub.get(_DIGITAL_ZOOM)) or 1.0  # 0 means "not used"
    names = (_ref(exif.get(_MAKE)), _ref(exif.get(_MODEL)), _ref(sub.get(_LENS_MODEL)))
    numbers = tuple(None if v is None else round(v, 4) for v in (focal, focal_35, zoom))
    return (*names, *numbers, *size)
