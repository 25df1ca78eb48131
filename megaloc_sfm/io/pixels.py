"""Decoding one image file as RGB 8-bit (:func:`read_image`), and its header alone.

Grayscale, palette, RGBA/LA (alpha dropped), CMYK, 16-bit and 32-bit images are
converted to ``uint8 [H, W, 3]`` RGB (16-bit values scaled by 255/65535 and
rounded); EXIF orientation is applied unless ``exif_orientation=False`` (see
:mod:`megaloc_sfm.io.images`). Images of more than :data:`MAX_PIXELS` are refused
before they are decoded; :func:`open_header` reads the size and EXIF of any.
:func:`read_image_reduced` may decode a JPEG at 1/2, 1/4 or 1/8 of its size when
it is resized further anyway (the opt-in ``preprocessing.jpeg_draft``).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import UserError

#: the most pixels :func:`read_image` decodes by default: Pillow's decompression-bomb limit
#: (twice its default ``Image.MAX_IMAGE_PIXELS``), about 179 Mpx, 2.9 GB while decoded and
#: preprocessed. See :func:`max_pixels` for how to raise or lift it.
MAX_PIXELS = 2 * 89_478_485
ENV_MAX_PIXELS = "MEGALOC_SFM_MAX_PIXELS"


def max_pixels() -> int | None:
    """The most pixels decoded (None: no limit): ``$MEGALOC_SFM_MAX_PIXELS`` when set (0: no
    limit), else twice Pillow's ``Image.MAX_IMAGE_PIXELS`` (its own error limit), so that
    hloc's advice, ``Image.MAX_IMAGE_PIXELS = None``, lifts it here too."""
    import os

    from PIL import Image

    env = os.environ.get(ENV_MAX_PIXELS, "").strip()
    if env:
        try:
            value = int(float(env))
            if value < 0:
                raise ValueError
        except (ValueError, OverflowError):
            raise UserError(
                f"${ENV_MAX_PIXELS} must be a number of pixels >= 0 (0: no limit), not {env!r}"
            ) from None
        return None if value <= 0 else value
    with _HEADER_LOCK:  # open_header lifts Pillow's limit for a moment, under this lock
        limit = Image.MAX_IMAGE_PIXELS
    return None if limit is None else 2 * int(limit)


class ImageReadError(UserError, OSError):
    """One image file that cannot be decoded (corrupt, truncated, not an image)."""


def to_rgb8(array: np.ndarray, mode: str = "") -> np.ndarray:
    """Convert a decoded array to ``uint8 [H, W, 3]`` RGB.

    Args:
        array: ``[H, W]`` (gray) or ``[H, W, C]`` with C in 1, 2 (gray+alpha),
            3 (RGB) or 4 (RGBA), of dtype uint8, uint16, int32 or float.
        mode: "" for RGB order, "bgr" for OpenCV's channel order.
    """
    a = np.asarray(array)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[..., 0]
    if a.dtype == np.uint8:
        pass
    elif a.dtype in (np.uint16, np.int32, np.uint32, np.int64) or a.dtype.kind in "iu":
        hi = 65535.0 if a.max(initial=0) <= 65535 else float(a.max())
        a = np.rint(np.clip(a.astype(np.float64), 0, None) * (255.0 / hi)).astype(np.uint8)
    elif a.dtype.kind == "f":
        scale = 255.0 if np.nanmax(a, initial=0.0) <= 1.0 else 1.0
        a = np.rint(np.clip(np.nan_to_num(a) * scale, 0, 255)).astype(np.uint8)
    elif a.dtype == np.bool_:
        a = a.astype(np.uint8) * 255
    else:
        raise ValueError(f"unsupported pixel type {a.dtype}")
    if a.ndim == 2:
        return np.ascontiguousarray(np.repeat(a[..., None], 3, axis=2))
    if a.ndim != 3 or a.shape[2] not in (2, 3, 4):
        raise ValueError(f"unsupported image shape {a.shape}")
    if a.shape[2] == 2:
        return np.ascontiguousarray(np.repeat(a[..., :1], 3, axis=2))
    a = a[..., :3]
    if mode == "bgr":
        a = a[..., ::-1]
    return np.ascontiguousarray(a)


_HEADER_LOCK = threading.Lock()


@contextlib.contextmanager
def open_header(path: str | Path) -> Iterator[Any]:
    """``PIL.Image.open`` without Pillow's decompression-bomb check (lifted while the header
    is parsed; nothing is decoded): the size and EXIF of an image of any size."""
    from PIL import Image

    with _HEADER_LOCK:  # the limit is Pillow's global: lifted for one header at a time
        saved = Image.MAX_IMAGE_PIXELS
        Image.MAX_IMAGE_PIXELS = None
        try:
            img = Image.open(path)
        finally:
            Image.MAX_IMAGE_PIXELS = saved
    with img:
        yield img


def _too_large(path: Path, width: int, height: int) -> ImageReadError | None:
    limit = max_pixels()
    if limit is None or width * height <= limit:
        return None
    return ImageReadError(
        f"cannot read image {path}: it has {width}x{height} = {width * height / 1e6:.3g} Mpx, "
        f"more than the {limit / 1e6:.3g} Mpx that are decoded (MAX_PIXELS; about 16 bytes a "
        f"pixel while read); downscale a copy (e.g. magick IN -resize 50% OUT), leave it out, "
        f"or raise the limit: {ENV_MAX_PIXELS}=N (0: none)"
    )


_ORIENTATION = 0x0112  # the EXIF orientation tag
#: EXIF orientations that swap the stored width and height (transposes and 90 deg turns)
_SWAPPING = (5, 6, 7, 8)
#: the decoded JPEG is kept at least this many times the size asked for (see read_image_reduced)
DRAFT_MARGIN = 2


def _draft(img: Any, min_hw: tuple[int, int], orientation: int) -> bool:
    """Let Pillow decode a JPEG (or a phone's multi-picture JPEG, MPO) at 1/2, 1/4 or 1/8
    scale (in the DCT domain) while both stored sides stay at least ``DRAFT_MARGIN`` times
    ``min_hw`` (upright ``(H, W)``); whether it will be decoded smaller."""
    if img.format not in ("JPEG", "MPO"):
        return False
    size = img.size
    h, w = (DRAFT_MARGIN * int(v) for v in min_hw)
    img.draft(img.mode, (h, w) if orientation in _SWAPPING else (w, h))  # (width, height)
    return img.size != size


def _read_pil(
    path: Path, exif_orientation: bool, min_hw: Callable[[int, int], tuple[int, int]] | None
) -> tuple[np.ndarray, tuple[int, int], int]:
    """Decode with Pillow: ``(uint8 [H, W, 3] RGB, upright (width, height) of the file, the
    EXIF orientation still to apply)`` (see :func:`read_image_reduced`)."""
    from PIL import ImageOps

    with open_header(path) as img:
        big = _too_large(path, *img.size)
        if big is not None:
            raise big  # refused before its pixels are decoded
        width, height = img.size
        tag = img.getexif().get(_ORIENTATION, 1) if exif_orientation else 1
        orientation = tag if isinstance(tag, int) and 2 <= tag <= 8 else 1
        if orientation in _SWAPPING:
            width, height = height, width
        reduced = min_hw is not None and _draft(img, min_hw(height, width), orientation)
        img.load()  # decodes everything: a truncated file raises here
        if exif_orientation and not reduced:
            ImageOps.exif_transpose(img, in_place=True)  # no copy of an upright image
            orientation = 1
        if img.mode in ("RGB", "L", "LA", "RGBA"):
            arr = np.asarray(img)
        elif img.mode.startswith(("I", "F")):
            arr = np.asarray(img)
            if img.mode.startswith("I;16") or img.mode == "I":
                arr = arr.astype(np.int64)
        else:
            arr = np.asarray(img.convert("RGB"))
        return to_rgb8(arr), (width, height), orientation


def _read_cv2(path: Path, exif_orientation: bool) -> np.ndarray | None:
    import cv2

    flags = cv2.IMREAD_COLOR | cv2.IMREAD_ANYDEPTH
    if not exif_orientation:
        flags |= cv2.IMREAD_IGNORE_ORIENTATION
    data = np.fromfile(str(path), dtype=np.uint8)
    if data.size == 0:
        return None
    arr = cv2.imdecode(data, flags)
    if arr is None:
        return None
    return to_rgb8(arr, "bgr")


def _reason(err: BaseException, path: Path) -> str:
    """The decoder's message without the file name it may repeat (it is named once)."""
    text = str(err)
    for form in (f" '{path}'", f' "{path}"', f" {path}"):
        text = text.replace(form, "")
    return text.strip() or type(err).__name__


def read_image(path: str | Path, *, exif_orientation: bool = True) -> np.ndarray:
    """Read one image as RGB 8-bit.

    Decoded with Pillow (which refuses truncated files); files Pillow cannot
    identify (e.g. some 16-bit-per-channel TIFFs) are tried with OpenCV. Images
    of more than :func:`max_pixels` pixels are refused (ImageReadError, so a
    stage reports and skips them as it does corrupt files).

    Returns:
        ``uint8 [H, W, 3]`` RGB, C-contiguous.
    Raises:
        ImageReadError naming the file when it cannot be decoded.
    """
    return read_image_reduced(path, exif_orientation=exif_orientation)[0]  # upright: whole


def read_image_reduced(
    path: str | Path,
    *,
    exif_orientation: bool = True,
    min_hw: Callable[[int, int], tuple[int, int]] | None = None,
) -> tuple[np.ndarray, tuple[int, int], int]:
    """Read one image as :func:`read_image` does, a JPEG possibly decoded smaller.

    With ``min_hw`` (upright ``(H, W)`` of the file -> the ``(H, W)`` it will be resized
    to), a JPEG is decoded by libjpeg at the smallest of 1, 1/2, 1/4 or 1/8 scale whose
    sides are all at least :data:`DRAFT_MARGIN` times that size (Pillow's ``draft``: the
    DCT blocks are decoded at the smaller size, several times faster for phone photos).
    Other formats are decoded whole.

    Returns:
        ``(uint8 [h, w, 3] RGB, (W, H), orientation)``: the pixels, the upright size of the
        file, and the EXIF orientation (2 to 8) that the pixels still need, 1 when they are
        upright. A JPEG decoded smaller comes as stored in the file, so that it can be
        resized there first (its last row and column are partial pixels, which a turn
        would move to the top or left; ``extract_conf.turn`` turns it after); anything
        else comes upright, with orientation 1 and ``(w, h) == (W, H)``.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    orientation = 1
    try:
        out, size, orientation = _read_pil(path, exif_orientation, min_hw)
    except ImageReadError:
        raise
    except (UnidentifiedImageError, ValueError, TypeError) as err:
        try:
            decoded = _read_cv2(path, exif_orientation)
        except Exception:
            decoded = None
        if decoded is None:
            raise ImageReadError(f"cannot read image {path}: {_reason(err, path)}") from err
        out = decoded
        big = _too_large(path, out.shape[1], out.shape[0])
        if big is not None:
            raise big from err
        size = (out.shape[1], out.shape[0])
    except (OSError, SyntaxError, EOFError, Image.DecompressionBombError) as err:
        raise ImageReadError(f"cannot read image {path}: {_reason(err, path)}") from err
    if not out.flags.writeable:  # arrays viewing Pillow's buffer are read-only
        out = out.copy()
    if out.shape[0] == 0 or out.shape[1] == 0:
        raise ImageReadError(f"cannot read image {path}: it has no pixels")
    return out, size, orientation
