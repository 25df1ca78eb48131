"""megaloc-extend's database: the reference's copied, and the matches of earlier runs' pairs
removed before the new pairs are matched again."""

from __future__ import annotations

import contextlib
import sqlite3
from pathlib import Path

from .checks import read_only_database


def copy_database(source: Path, target: Path) -> None:
    """``target`` made a copy of the COLMAP database ``source`` (read-only there), through
    SQLite's backup (whole, even while its journal holds pages) and a temporary name."""
    for suffix in ("", "-wal", "-shm"):
        Path(f"{target}{suffix}").unlink(missing_ok=True)
    tmp = target.with_name(target.name + ".copying")
    tmp.unlink(missing_ok=True)
    try:
        with read_only_database(source) as con, contextlib.closing(sqlite3.connect(tmp)) as out:
            con.backup(out)
        tmp.replace(target)
    finally:
        tmp.unlink(missing_ok=True)


def keep_reference_matches(reference: Path, database: Path) -> None:
    """Remove from ``database`` (a copy of the COLMAP database ``reference``, added to) the
    matches and two-view geometries of every pair that ``reference`` lacks."""
    with read_only_database(reference) as src:
        keep = {
            int(row[0])
            for table in ("matches", "two_view_geometries")
            for row in src.execute(f"SELECT pair_id FROM {table}")
        }
    with contextlib.closing(sqlite3.connect(database)) as con, con:
        for table in ("matches", "two_view_geometries"):
            stale = [
                r for r in con.execute(f"SELECT pair_id FROM {table}") if int(r[0]) not in keep
            ]
            con.executemany(f"DELETE FROM {table} WHERE pair_id = ?", stale)
