"""Finding and reading images.

Names are paths relative to the image folder in posix form (``sub/dir/a.jpg``),
sorted, exactly as they appear in descriptor and pairs files.

Every image is returned as RGB 8-bit (``uint8 [H, W, 3]``): grayscale, palette,
RGBA/LA (alpha dropped), CMYK, 16-bit and 32-bit images are converted (16-bit
values are scaled by 255/65535 and rounded).

EXIF orientation is applied by default: the image is upright as a viewer shows
it (OpenCV's ``IMREAD_COLOR`` pixels) and ``image_size`` is the upright size, for
orientations 5-8 the COLMAP camera's width and height swapped. hloc (since its
PR #373), COLMAP and MegaLoc's reference evaluation ignore the tag: pass
``exif_orientation=False`` (``preprocessing.exif_orientation: false``) for their
stored pixel grid. Files without the tag (or orientation 1) are the same either way.

Folder searches leave out hidden paths (a part starting with ``.``: ``._x.jpg``
sidecars, ``.ipynb_checkpoints/``) and dangling symlinks; a list still takes a
hidden file it names. :func:`read_image` refuses images of more than
:data:`MAX_PIXELS` (decoded and preprocessed, about 16 bytes per pixel);
:func:`open_header` reads the size and EXIF of any.
"""

from __future__ import annotations

import contextlib
import logging
import os
import unicodedata
from collections.abc import Sequence
from pathlib import Path

from ..errors import UserError
from .pixels import MAX_PIXELS, ImageReadError, open_header, read_image, to_rgb8

IMAGE_EXTENSIONS: tuple[str, ...] = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
_SHOWN = 20

logger = logging.getLogger(__name__)


class ImageListError(UserError, ValueError):
    """An image folder or list that cannot be used (missing, empty, bad names)."""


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


def normalise_name(raw: str) -> str:
    """A listed relative name as names are stored: posix, ``./`` and ``a/../`` folded away."""
    return os.path.normpath(Path(raw).as_posix()).replace(os.sep, "/")


def relative_name(raw: str, root: Path, where: str) -> str:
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
    name = normalise_name(str(p))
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
    from .pairs import GLOB_CHARS, list_files, listed_name

    if not path.exists() and GLOB_CHARS & set(path.name):
        return [n for f in list_files(path) for n in _read_list_file(f)]
    if path.is_dir():
        raise ImageListError(f"the image list {path} is a folder; give a text file of names")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM (Notepad, Excel) is no name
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
            names.append(listed_name(line))
    return names


def list_images(
    root: str | Path, image_list: str | Path | Sequence[str] | None = None
) -> list[str]:
    """The images under ``root``, as sorted relative posix names.

    Args:
        root: the image folder, searched recursively (symlinked folders are
            followed) for ``IMAGE_EXTENSIONS`` in any letter case; hidden paths
            (a part starting with ``.``) and dangling symlinks are left out.
        image_list: restricts the search: a text file with one name per line
            (``#`` comments and blank lines ignored) or a list of names,
            relative to ``root``. Listed names must exist (hidden ones are taken).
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
        names = sorted({relative_name(n, root, where) for n in raw})
        check_names(names, where)
        missing = [n for n in names if not (root / n).is_file()]
        if missing:
            raise ImageListError(
                f"{len(missing)} image(s) of {where} not found under {root}: {_show(missing)}"
                + _normalisation_hint(root, missing)
            )
        if not names:
            raise ImageListError(f"the image list {where} names no image")
        return names
    names, hidden = _search(root)
    if hidden:
        logger.info(
            "left out %d hidden file(s) or folder(s) of %s (names starting with '.'): %s",
            len(hidden), root, _show(hidden[:5]),
        )  # fmt: skip
    names.sort()
    if not names:
        raise ImageListError(
            f"no image found in {root} (searched recursively for "
            f"{', '.join(IMAGE_EXTENSIONS)} in any letter case"
            + (f"; {len(hidden)} hidden path(s) left out: {_show(hidden[:5])})" if hidden else ")")
        )
    check_names(names, str(root))
    return names


def _search(root: Path) -> tuple[list[str], list[str]]:
    """Images under ``root`` and the hidden paths left out (not searched into)."""
    names: list[str] = []
    hidden: list[str] = []
    seen = {os.path.realpath(root)}  # a symlink back up the tree would loop
    for dirpath, dirnames, filenames in os.walk(root, followlinks=True):
        rel = Path(dirpath).relative_to(root)
        keep = []
        for d in sorted(dirnames):
            real = os.path.realpath(os.path.join(dirpath, d))
            if d.startswith("."):
                hidden.append((rel / d).as_posix() + "/")
            elif real in seen:
                logger.warning("skipping %s: a link to a folder already searched", Path(dirpath, d))
            else:
                seen.add(real)
                keep.append(d)
        dirnames[:] = keep
        for f in filenames:
            if not _is_image(f):
                continue
            if f.startswith("."):
                hidden.append((rel / f).as_posix())
            elif not os.path.exists(os.path.join(dirpath, f)):
                logger.warning("skipping %s: a symlink to a file that does not exist", rel / f)
            else:
                names.append((rel / f).as_posix())
    return names, sorted(hidden)


def _normalisation_hint(root: Path, missing: Sequence[str]) -> str:
    """A hint for missing names that exist in another Unicode normalisation (NFC/NFD)."""
    listings: dict[Path, dict[str, str]] = {}
    for name in missing:
        here = root
        for part in name.split("/"):
            if not (here / part).exists():
                if here not in listings:
                    entries: list[str] = []
                    with contextlib.suppress(OSError):  # not a folder, or unreadable
                        entries = sorted(os.listdir(here))
                    listings[here] = {unicodedata.normalize("NFC", e): e for e in entries}
                part = listings[here].get(unicodedata.normalize("NFC", part), "")
            here = here / part
            if not part:
                break
        if part and here.is_file():
            disk = here.relative_to(root).as_posix()
            form = "NFC" if unicodedata.is_normalized("NFC", disk) else "NFD"
            return (
                f"; {name!a} is {disk!a} on disk, the same letters in another Unicode "
                f"normalisation ({form}): write the names as the files spell them (e.g. list "
                "them with find) or rename the files to NFC (convmv -f utf8 -t utf8 --nfc)"
            )
    return ""


__all__ = [
    "IMAGE_EXTENSIONS",
    "MAX_PIXELS",
    "ImageListError",
    "ImageReadError",
    "check_names",
    "list_images",
    "normalise_name",
    "open_header",
    "read_image",
    "relative_name",
    "to_rgb8",
]
