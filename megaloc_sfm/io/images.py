"""Finding and reading images.

Names are paths relative to the image folder in posix form (``sub/dir/a.jpg``),
sorted, exactly as they appear in descriptor and pairs files.

Every image is returned as RGB 8-bit (``uint8 [H, W, 3]``): grayscale, palette,
RGBA/LA (alpha dropped), CMYK, 16-bit and 32-bit images are converted (16-bit
values are scaled by 255/65535 and rounded).

EXIF orientation: by default the orientation tag is applied, so the image is
upright as a viewer shows it; this is what hloc's ``read_image`` (OpenCV
``IMREAD_COLOR``) does, and the recorded ``image_size`` is then the size of the
upright image. Pass ``exif_orientation=False`` for the stored pixel grid
(what COLMAP reads). Files without the tag (or with orientation 1) are the
same either way.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from ..errors import UserError

IMAGE_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
_SHOWN = 20

logger = logging.getLogger(__name__)


class ImageListError(UserError, ValueError):
    """An image folder or list that cannot be used (missing, empty, bad names)."""


class ImageReadError(UserError, OSError):
    """One image file that cannot be decoded (corrupt, truncated, not an image)."""


def _show(names: Sequence[str]) -> str:
    shown = ", ".join(repr(n) for n in names[:_SHOWN])
    return shown + (f" ... ({len(names) - _SHOWN} more)" if len(names) > _SHOWN else "")


def check_names(names: Sequence[str], where: str) -> None:
    """Refuse names that a pairs file cannot hold, before any work.

    Whitespace (pairs files are split on spaces), a leading ``#`` (read as a
    comment line by COLMAP and hloc) and bytes that are not UTF-8 (HDF5 group
    names and pairs files are UTF-8 text). Raises ImageListError listing every
    offending name.
    """
    spaced = [n for n in names if any(c.isspace() for c in n)]
    hashed = [n for n in names if n.startswith("#")]
    undecodable = [n for n in names if not _is_utf8(n)]
    problems = []  # every kind in one message: one rename round, not one per kind
    if spaced:
        problems.append(
            f"{len(spaced)} image name(s) in {where} contain whitespace, which hloc and COLMAP "
            f"pairs files cannot hold: {_show(spaced)}. Rename these files (e.g. replace spaces "
            "with '_') or leave them out with --image-list."
        )
    if hashed:
        problems.append(
            f"{len(hashed)} image name(s) in {where} start with '#', which COLMAP and hloc read "
            f"as a comment line in pairs files: {_show(hashed)}. Rename them or move them into "
            "a sub-folder, or leave them out with --image-list."
        )
    if undecodable:
        problems.append(
            f"{len(undecodable)} image name(s) in {where} are not valid UTF-8 (file names in "
            f"another encoding): {_show(undecodable)}. Rename them (e.g. with convmv) or leave "
            "them out with --image-list."
        )
    if problems:
        raise ImageListError(" Also: ".join(problems))


def _is_utf8(name: str) -> bool:
    try:
        name.encode("utf-8")
    except UnicodeEncodeError:  # undecodable bytes of the file system, as surrogate escapes
        return False
    return True


def _relative_name(raw: str, root: Path, where: str) -> str:
    """A listed name as a posix path relative to ``root`` (absolute paths inside it allowed)."""
    p = Path(raw)
    if p.is_absolute():
        for base in (root.absolute(), root.resolve()):
            try:
                p = p.relative_to(base)
                break
            except ValueError:
                continue
        else:
            raise ImageListError(
                f"{where} names {raw}, which is not under the image folder {root}; list names "
                "relative to the folder (or absolute paths inside it)"
            )
    name = os.path.normpath(p.as_posix()).replace(os.sep, "/")
    if name == ".." or name.startswith("../"):
        raise ImageListError(
            f"{where} names {raw}, which is outside the image folder {root}; list names "
            "relative to the folder"
        )
    return name


def _is_image(name: str) -> bool:
    return os.path.splitext(name)[1].lower() in IMAGE_EXTENSIONS


def _read_list_file(path: Path) -> list[str]:
    # any readable path: a regular file, a pipe (``<(ls ...)``, /dev/stdin), a device; or,
    # as hloc reads lists, a glob pattern over the files of a folder
    from .pairs import GLOB_CHARS, list_files

    if not path.exists() and GLOB_CHARS & set(path.name):
        return [n for f in list_files(path) for n in _read_list_file(f)]
    if path.is_dir():
        raise ImageListError(f"the image list {path} is a folder; give a text file of names")
    try:
        text = path.read_text()
    except FileNotFoundError:
        raise ImageListError(f"image list not found: {path}") from None
    except (OSError, UnicodeDecodeError) as err:
        raise ImageListError(
            f"cannot read the image list {path} ({err}); give a readable text file of names, "
            "one per line"
        ) from err
    names = []
    for line in text.splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            names.append(_listed_name(line))
    return names


_CAMERA_MODEL = re.compile(r"[A-Z][A-Z0-9_]+")


def _listed_name(line: str) -> str:
    """The image name of a list line: the whole line, or its first token when the line is
    hloc's ``name MODEL W H params...`` (a query list with intrinsics is an image list
    to hloc too). A name with spaces stays whole, to be refused as such."""
    parts = line.split()
    if len(parts) >= 5 and _CAMERA_MODEL.fullmatch(parts[1]) and _numbers(parts[2:]):
        return parts[0]
    return line


def _numbers(fields: Sequence[str]) -> bool:
    """Integer width and height, then numeric camera parameters."""
    try:
        int(fields[0]), int(fields[1])
        [float(f) for f in fields[2:]]
    except ValueError:
        return False
    return True


def list_images(
    root: str | Path, image_list: str | Path | Sequence[str] | None = None
) -> list[str]:
    """The images under ``root``, as sorted relative posix names.

    Args:
        root: the image folder, searched recursively (symlinked folders are
            followed) for ``IMAGE_EXTENSIONS`` in any letter case.
        image_list: restricts the search: a text file with one name per line
            (``#`` comments and blank lines ignored) or a list of names,
            relative to ``root``. Listed names must exist.
    Raises:
        ImageListError: missing folder/list/listed file, no image at all, or
            names containing whitespace (all listed, before any work).
    """
    root = Path(root)
    if not root.is_dir():
        raise ImageListError(f"image folder not found: {root}")
    if image_list is not None:
        where = str(image_list) if isinstance(image_list, str | Path) else "the image list"
        raw = (
            _read_list_file(Path(image_list))
            if isinstance(image_list, str | Path)
            else [str(n).strip() for n in image_list]
        )
        names = sorted({_relative_name(n, root, where) for n in raw})
        check_names(names, where)
        missing = [n for n in names if not (root / n).is_file()]
        if missing:
            raise ImageListError(
                f"{len(missing)} image(s) of {where} not found under {root}: {_show(missing)}"
            )
        if not names:
            raise ImageListError(f"the image list {where} names no image")
        return names
    names = []
    seen = {os.path.realpath(root)}  # a symlink back up the tree would loop
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        keep = []
        for d in sorted(dirnames):
            real = os.path.realpath(os.path.join(dirpath, d))
            if real in seen:
                logger.warning("skipping %s: a link to a folder already searched", Path(dirpath, d))
            else:
                seen.add(real)
                keep.append(d)
        dirnames[:] = keep
        rel = Path(dirpath).relative_to(root)
        for f in filenames:
            if _is_image(f):
                names.append((rel / f).as_posix())
    names.sort()
    if not names:
        raise ImageListError(
            f"no image found in {root} (searched recursively for "
            f"{', '.join(IMAGE_EXTENSIONS)} in any letter case)"
        )
    check_names(names, str(root))
    return names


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


def _read_pil(path: Path, exif_orientation: bool) -> np.ndarray:
    from PIL import Image, ImageOps

    with Image.open(path) as img:
        img.load()  # decodes everything: a truncated file raises here
        if exif_orientation:
            img = ImageOps.exif_transpose(img)
        if img.mode in ("RGB", "L", "LA", "RGBA"):
            return to_rgb8(np.asarray(img))
        if img.mode.startswith(("I", "F")):
            arr = np.asarray(img)
            if img.mode.startswith("I;16") or img.mode == "I":
                arr = arr.astype(np.int64)
            return to_rgb8(arr)
        return to_rgb8(np.asarray(img.convert("RGB")))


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
    identify (e.g. some 16-bit-per-channel TIFFs) are tried with OpenCV.

    Returns:
        ``uint8 [H, W, 3]`` RGB, C-contiguous.
    Raises:
        ImageReadError naming the file when it cannot be decoded.
    """
    from PIL import Image, UnidentifiedImageError

    path = Path(path)
    if not path.is_file():
        raise ImageReadError(f"image not found: {path}")
    try:
        out = _read_pil(path, exif_orientation)
    except (UnidentifiedImageError, Image.DecompressionBombError, ValueError, TypeError) as err:
        try:
            out = _read_cv2(path, exif_orientation)
        except Exception:
            out = None
        if out is None:
            raise ImageReadError(f"cannot read image {path}: {_reason(err, path)}") from err
    except (OSError, SyntaxError, EOFError) as err:
        raise ImageReadError(f"cannot read image {path}: {_reason(err, path)}") from err
    if not out.flags.writeable:  # arrays viewing Pillow's buffer are read-only
        out = out.copy()
    if out.shape[0] == 0 or out.shape[1] == 0:
        raise ImageReadError(f"cannot read image {path}: it has no pixels")
    return out
