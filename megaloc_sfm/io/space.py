"""Free-space checks before large writes.

HDF5 does not fail cleanly when the disk fills while a file is being written or
closed (a flood of tracebacks, sometimes a segfault), so the writers estimate
what they are about to need and refuse first, in one line.
"""

from __future__ import annotations

import shutil
from pathlib import Path

from ..errors import UserError

MARGIN = 1 << 20  # bytes kept free on top of every estimate


class NoSpaceError(UserError, OSError):
    """Not enough free space for a write that is about to start."""


def check_free_space(folder: str | Path, needed: int, what: str) -> None:
    """Refuse when ``folder``'s file system has less than ``needed`` + 1 MB free.

    ``what``: the write, as the message names it (e.g. "folding the journal into f.h5").
    A folder whose free space cannot be read is not refused.
    """
    folder = Path(folder)
    while not folder.exists() and folder != folder.parent:
        folder = folder.parent
    try:
        free = shutil.disk_usage(folder).free
    except OSError:
        return
    if free < needed + MARGIN:
        raise NoSpaceError(
            f"not enough free space in {folder} for {what}: about {_mb(needed + MARGIN)} "
            f"needed, {_mb(free)} free; free some space and rerun (what is done is kept), or "
            "choose another output folder"
        )


def _mb(n: int) -> str:
    return f"{n / 2**20:.1f} MB"
