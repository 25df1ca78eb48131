"""Folders of pictures that a command writes and, with ``--overwrite``, replaces.

A command records the pictures it writes in ``FOLDER/.megaloc-pictures`` (one
path per line, relative to the folder). ``--overwrite`` then deletes exactly the
pictures that a previous run recorded, never another file, so a folder given by
mistake (the photos themselves) loses nothing; and a picture folder that is, or
lies inside, an image folder being read is refused before any work.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Sequence
from pathlib import Path

from ..errors import UserError

logger = logging.getLogger(__name__)

MANIFEST = ".megaloc-pictures"
PARTIAL = ".megaloc-pictures.partial"  # present while a run draws; left by an interrupted one


class PictureFolderError(UserError, ValueError):
    """A picture folder that cannot be used (a file, or inside the images being read)."""


def check_picture_folder(folder: Path, sources: Sequence[Path], option: str) -> None:
    """Refuse a picture ``folder`` that is a file, or is or lies inside one of ``sources``."""
    folder = Path(folder)
    if folder.is_file():
        raise PictureFolderError(
            f"{option} must be a folder for the pictures, not a file: {folder}"
        )
    real = Path(os.path.realpath(folder))
    for src in sources:
        root = Path(os.path.realpath(src))
        if real == root or real.is_relative_to(root):
            raise PictureFolderError(
                f"{option} {folder} is inside the image folder {src}: the pictures would be "
                "mixed with the photos (and read as photos next time); choose another folder"
            )


def clear_pictures(folder: Path) -> int:
    """Delete the pictures that earlier runs recorded in ``folder``; returns how many."""
    manifest = Path(folder) / MANIFEST
    if not manifest.is_file():
        return 0
    gone = 0
    for line in manifest.read_text(encoding="utf-8-sig").splitlines():
        rel = Path(line.strip())
        if not line.strip() or rel.is_absolute() or ".." in rel.parts:
            continue  # only paths this module wrote: relative, inside the folder
        path = Path(folder) / rel
        if path.is_file():
            path.unlink()
            gone += 1
        for tmp in path.parent.glob(path.name + ".*tmp"):  # what a killed write left
            if _TMP.search(tmp.name):
                tmp.unlink(missing_ok=True)
    manifest.unlink()
    if gone:
        logger.info("removed %d picture(s) of an earlier run from %s", gone, folder)
    return gone


def record_pictures(folder: Path, paths: Sequence[Path]) -> None:
    """Add ``paths`` (written inside ``folder``) to its record of pictures."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rels = [Path(os.path.relpath(p, folder)).as_posix() for p in paths]
    with open(folder / MANIFEST, "a", encoding="utf-8") as f:
        f.writelines(f"{r}\n" for r in rels if not r.startswith("../"))


_TMP = re.compile(r"(\.\d+)?\.tmp$")  # a picture's temporary name (name.tmp, name.PID.tmp)


def foreign_files(folder: Path, within: Sequence[str] | None = None) -> list[str]:
    """The files of ``folder`` (relative, sorted) that no run recorded as its pictures.

    The temporary file of a recorded picture (a run killed while writing it) is a
    run's. ``within``: only the paths under these names (relative to ``folder``)
    count (default: every file of the folder).
    """
    folder = Path(folder)
    if not folder.is_dir():
        return []
    manifest = folder / MANIFEST
    ours = set(manifest.read_text(encoding="utf-8-sig").splitlines() if manifest.is_file() else [])

    def not_ours(rel: str) -> bool:
        if Path(rel).name in (MANIFEST, PARTIAL) or rel in ours or _TMP.sub("", rel) in ours:
            return False
        return within is None or any(rel == w or rel.startswith(w + "/") for w in within)

    files = (p.relative_to(folder).as_posix() for p in folder.rglob("*") if p.is_file())
    return sorted(rel for rel in files if not_ours(rel))


def check_no_foreign_pictures(
    folder: Path, option: str, within: Sequence[str] | None = None
) -> None:
    """Refuse a picture ``folder`` holding files that no earlier run recorded (overwrite guard).

    A run replaces its own recorded pictures; anything else in the folder (under
    ``within``, see :func:`foreign_files`) might be overwritten by a picture of the
    same name, so it needs ``--overwrite``.
    """
    foreign = foreign_files(folder, within)
    if foreign:
        shown = ", ".join(foreign[:3]) + (" ..." if len(foreign) > 3 else "")
        raise PictureFolderError(
            f"{option} {folder} holds {len(foreign)} file(s) that no megaloc run wrote ({shown}); "
            "pass --overwrite to draw over them, or choose an empty or new folder"
        )


def start_pictures(folder: Path, planned: Sequence[Path]) -> None:
    """Before drawing: record the ``planned`` paths and mark the folder as being drawn."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    (folder / PARTIAL).touch()
    record_pictures(folder, planned)


def finish_pictures(folder: Path) -> None:
    """After drawing: the folder is complete."""
    (Path(folder) / PARTIAL).unlink(missing_ok=True)


def interrupted_leftovers(folder: Path) -> bool:
    """True when ``folder`` holds only what an interrupted run recorded (a rerun may
    replace it without ``--overwrite``: no file of the user's, and nothing complete)."""
    return (Path(folder) / PARTIAL).is_file() and not foreign_files(folder)
