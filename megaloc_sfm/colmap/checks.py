"""Value checks shared by megaloc-sfm and megaloc-localize, run before any work.

Each check raises a one-line ConfigError naming the option (``num_pairs``,
``features.extraction.sift.max_num_features``) and what it takes, instead of the
ValueError, TypeError or pycolmap "Check failed" that the stage would hit later.
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import sys
import tempfile
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

from ..config import ConfigError
from ..errors import UserError


def integer(value: Any, key: str, minimum: int | None = None, hint: str = "") -> int:
    """``value`` as an int (not a bool, not a float), at least ``minimum``."""
    ok = isinstance(value, int) and not isinstance(value, bool)
    if not ok or (minimum is not None and value < minimum):
        need = "an integer" if minimum is None else f"an integer >= {minimum}"
        raise ConfigError(f"option '{key}' must be {need}{hint}; got {value!r}")
    return int(value)


def number(
    value: Any, key: str, above: float | None = None, at_most: float | None = None, hint: str = ""
) -> float:
    """``value`` as a finite float, greater than ``above`` and at most ``at_most``."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    ok = ok and math.isfinite(float(value))
    ok = ok and (above is None or float(value) > above)
    ok = ok and (at_most is None or float(value) <= at_most)
    if not ok:
        parts = [f"> {above:g}" if above is not None else "", f"<= {at_most:g}" if at_most else ""]
        need = " and ".join(p for p in parts if p)
        raise ConfigError(
            f"option '{key}' must be a finite number{' ' + need if need else ''}{hint}; "
            f"got {value!r}"
        )
    return float(value)


def boolean(value: Any, key: str) -> bool:
    if not isinstance(value, bool):
        raise ConfigError(f"option '{key}' must be true or false; got {value!r}")
    return value


def groups(default: Mapping[str, Any], conf: Mapping[str, Any], where: str = "") -> None:
    """Every key that is a group of options in ``default`` must be a mapping in ``conf``.

    Open slots (an empty dict by default, e.g. ``features.extraction``) may also be null.
    """
    for key, base in default.items():
        if not isinstance(base, Mapping) or key not in conf:
            continue
        path = f"{where}{key}"
        value = conf[key]
        if value is None and not base:
            continue
        if not isinstance(value, Mapping):
            raise ConfigError(
                f"option '{path}' is a group of options; give a mapping (e.g. --set "
                f"{path}.KEY=VALUE); got {value!r}"
            )
        groups(base, value, f"{path}.")


@contextlib.contextmanager
def _stderr_to(path: Path) -> Iterator[None]:
    """Send file descriptor 2 (where glog writes its "Check failed" lines) to ``path``."""
    sys.stderr.flush()
    saved = os.dup(2)
    try:
        with open(path, "wb") as f:
            os.dup2(f.fileno(), 2)
            try:
                yield
            finally:
                os.dup2(saved, 2)
    finally:
        os.close(saved)


def _run_check(check: Any) -> tuple[bool, str]:
    """``(passed, reason)``: some checks return False (reason on stderr), others raise."""
    try:
        result = check()
    except (ValueError, RuntimeError) as err:
        return False, str(err)
    return result is None or bool(result), ""


def pycolmap_check(opts: Any, key: str) -> None:
    """Run a pycolmap option object's own ``check()``; refused values name ``key``.

    pycolmap reports why on stderr (glog's "Check failed: max_num_features > 0");
    that line is caught and put into the message. Checks that raise instead give
    their message.
    """
    check = getattr(opts, "check", None)
    if check is None:
        return
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "stderr"
        try:
            with _stderr_to(log):
                ok, text = _run_check(check)
        except OSError:  # no usable file descriptor 2: check without the reason
            ok, text = _run_check(check)
        text += log.read_text(errors="replace") if log.is_file() else ""
    if ok:
        return
    reasons = re.findall(r"Check failed: (.*)", text)
    why = "; ".join(r.strip() for r in reasons) or "see the pycolmap log"
    raise ConfigError(f"pycolmap refuses the options under '{key}': {why}")


def _file_in_the_way(path: Path) -> Path | None:
    """The first of ``path`` and its parents that exists, when it is not a folder."""
    for p in (path, *path.parents):
        if p.exists():
            return None if p.is_dir() else p
    return None


def writable_folder(path: Path, option: str) -> None:
    """``path`` is a folder or can be made one (no file in the way), before any work."""
    found = _file_in_the_way(Path(path))
    if found == Path(path):
        raise UserError(f"{option} {path} is a file; give a folder (new or existing)")
    if found is not None:
        raise UserError(f"{option} {path}: {found} is a file, not a folder")


def writable_file(path: Path, option: str) -> None:
    """``path`` is not a folder and its folder can be made (no file in the way)."""
    path = Path(path)
    if path.is_dir():
        raise UserError(f"{option} {path} is a folder; give a file path")
    found = _file_in_the_way(path.parent)
    if found is not None:
        raise UserError(f"{option} {path}: {found} is a file, not a folder")


def connect_read_only(path: str | Path) -> Any:
    """An ``sqlite3`` connection to a COLMAP database that cannot write to it (pycolmap's
    own would add its schema to any file it is given, and changes its mtime).

    COLMAP's databases are in WAL mode, where even a read-only connection leaves a
    ``-wal`` and a ``-shm`` file beside the database; without a ``-wal`` file the
    database file holds everything, so it is read as immutable, which writes nothing.
    """
    import sqlite3

    path = Path(path).absolute()
    whole = not Path(f"{path}-wal").exists()
    return sqlite3.connect(
        path.as_uri() + ("?mode=ro&immutable=1" if whole else "?mode=ro"), uri=True
    )


@contextlib.contextmanager
def read_only_database(path: str | Path) -> Iterator[Any]:
    """:func:`connect_read_only`, closed after the block."""
    con = connect_read_only(path)
    try:
        yield con
    finally:
        con.close()
