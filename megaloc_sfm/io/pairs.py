"""Pairs files as hloc and COLMAP read them: one ``name_a name_b`` per line.

Names are image paths relative to the image folder (posix). Both tools split
lines on whitespace, so names that contain whitespace are refused. Image
lists (``--query-list``/``--db-list``) follow hloc's ``parse_image_list``: the
first token of each non-empty line, ``#`` lines ignored (camera parameters
after the name are allowed).
"""

from __future__ import annotations

import os
import re
from collections.abc import Iterable, Sequence
from pathlib import Path

from ..errors import UserError


class PairsFileError(UserError, ValueError):
    """A pairs or image-list file that is missing, malformed, or cannot be written."""


def _show(names: Sequence[str], n: int = 10) -> str:
    return ", ".join(repr(x) for x in names[:n]) + (" ..." if len(names) > n else "")


def check_pair_names(names: Iterable[str], where: str) -> None:
    """Raise PairsFileError listing names that a pairs file cannot hold.

    Those are empty names, names with whitespace (hloc and COLMAP split lines on
    it) and names starting with ``#`` (their lines are read as comments).
    """
    bad = sorted({n for n in names if not n or n[0] == "#" or any(c.isspace() for c in n)})
    if bad:
        raise PairsFileError(
            f"{len(bad)} image name(s) from {where} are empty, contain whitespace or start with "
            "'#', which pairs files cannot hold (hloc and COLMAP split lines on spaces and skip "
            f"those starting with '#'): {_show(bad)}; rename the images and describe them again"
        )


def write_pairs(
    path: str | Path,
    pairs: Sequence[tuple[str, str]],
    overwrite: bool = False,
    check: bool = True,
) -> Path:
    """Write ``name_a name_b`` lines atomically (a temporary file renamed into place).

    Raises PairsFileError when ``path`` exists and ``overwrite`` is False, or
    (with ``check``) when a name cannot be written.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise PairsFileError(f"pairs file {path} exists; pass --overwrite or another --output")
    if check:
        check_pair_names({n for p in pairs for n in p}, "the pairs")
    if path.parent and not path.parent.exists():
        path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp{os.getpid()}")
    try:
        with open(tmp, "w", encoding="utf-8") as f:
            f.write("".join(f"{a} {b}\n" for a, b in pairs))
        tmp.replace(path)
    except OSError as err:
        tmp.unlink(missing_ok=True)
        raise PairsFileError(f"cannot write pairs file {path}: {err}") from err
    return path


def read_text(path: Path, what: str, layout: str) -> str:
    """The text of ``path`` (a UTF-8 byte-order mark dropped); PairsFileError naming ``what``
    and the file when it is not UTF-8."""
    try:
        return path.read_text(encoding="utf-8-sig")
    except UnicodeDecodeError:
        raise PairsFileError(
            f"{what} {path} is not a UTF-8 text file; give a text file with {layout}"
        ) from None


def read_pairs(path: str | Path) -> list[tuple[str, str]]:
    """The pairs of a file (blank and ``#`` lines ignored); PairsFileError on bad lines."""
    path = Path(path)
    if not path.is_file():
        raise PairsFileError(f"pairs file not found: {path}")
    text = read_text(path, "pairs file", "one 'name_a name_b' per line")
    pairs = []
    for no, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        if len(parts) != 2:
            raise PairsFileError(f"{path}:{no}: expected 'name_a name_b', got {line!r}")
        pairs.append((parts[0], parts[1]))
    return pairs


_CAMERA_MODEL = re.compile(r"[A-Z][A-Z0-9_]+")


def listed_name(line: str) -> str:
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


GLOB_CHARS = frozenset("*?[")


def list_files(path: str | Path, what: str = "image list") -> list[Path]:
    """The files a list path stands for, as hloc's ``parse_image_lists`` reads it.

    An existing path is itself; a name with glob characters (``*?[``) is a
    pattern over the files of its folder (e.g. ``queries/*_queries_with_intrinsics.txt``,
    the day and night lists), sorted. Raises PairsFileError when nothing matches.
    """
    path = Path(path)
    if path.exists() or not GLOB_CHARS & set(path.name):
        return [path]
    found = sorted(p for p in path.parent.glob(path.name) if p.is_file())
    if not found:
        raise PairsFileError(f"no {what} matches the pattern {path}")
    return found


def read_image_list(path: str | Path) -> list[str]:
    """Names of an hloc image list (or of the lists a glob pattern matches): the first token
    per line, in file order, deduplicated, normalised as ``megaloc-extract --image-list``
    normalises them (``./a.jpg`` and ``x/../a.jpg`` are ``a.jpg``)."""
    from .images import normalise_name

    names: dict[str, None] = {}
    for f in list_files(path):
        if not f.is_file():
            raise PairsFileError(f"image list not found: {f}")
        for line in read_text(f, "image list", "one image name per line").splitlines():
            line = line.strip()
            if line and not line.startswith("#"):
                names.setdefault(normalise_name(line.split()[0]), None)
    if not names:
        raise PairsFileError(f"image list {path} names no image")
    return list(names)
