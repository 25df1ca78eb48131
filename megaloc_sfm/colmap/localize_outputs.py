"""megaloc-localize's output files (``poses.txt``, ``poses_log.json``, ``poses_eval.json``),
and the checks of its reference database.

The three always describe one run: the poses are written after their log, and the
evaluation of an earlier run's poses is removed before new poses take their place
(``--evaluate`` writes the new one). A file of these names that this command did not
write is replaced only with ``--overwrite``.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..errors import UserError
from .checks import read_only_database

logger = logging.getLogger(__name__)


class LocalizationError(UserError):
    """Missing reference data, or a reference model that does not match its database."""


class OutputExistsError(LocalizationError):
    """An output file exists and ``overwrite`` was not asked for."""


def log_path(output: Path) -> Path:
    """``poses.txt`` -> ``poses_log.json``."""
    return Path(output).with_name(Path(output).stem + "_log.json")


def eval_path(output: Path) -> Path:
    """``poses.txt`` -> ``poses_eval.json`` (what ``--evaluate`` writes)."""
    return Path(output).with_name(Path(output).stem + "_eval.json")


def check_free(paths: Sequence[Path]) -> None:
    """Refuse when any of ``paths`` exists (the caller did not ask to overwrite)."""
    for path in paths:
        if Path(path).exists():
            raise OutputExistsError(
                f"{path} exists; pass --overwrite to replace it or choose another --output"
            )


def check_outputs_free(output: Path) -> None:
    """Refuse the poses file when it exists, and its log or evaluation when either exists and
    is not this command's. This command's log or evaluation without its poses is what a run
    cut short leaves (see :func:`write_outputs`): replaced."""
    check_free([output])
    for path, own in ((log_path(output), _own_log), (eval_path(output), _own_eval)):
        if path.exists() and not own(path):
            check_free([path])
        if path.exists():
            logger.info("%s is of a run cut short (no %s): it is replaced", path, output.name)


def _read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8-sig"))
    except (OSError, UnicodeDecodeError, ValueError):
        return None


def _own_log(path: Path) -> bool:
    """Whether ``path`` is a log that megaloc-localize wrote (its summary and queries)."""
    data = _read_json(path)
    summary = data.get("summary") if isinstance(data, dict) else None
    return (
        isinstance(summary, dict)
        and "conf_key" in summary
        and isinstance(data.get("queries"), dict)
    )


def _own_eval(path: Path) -> bool:
    """Whether ``path`` is an evaluation that megaloc-localize wrote (counts, recall, errors)."""
    data = _read_json(path)
    return (
        isinstance(data, dict)
        and "evaluated" in data
        and isinstance(data.get("recall"), dict)
        and isinstance(data.get("errors"), dict)
    )


def write_outputs(output: Path, poses: Mapping[str, Any], log: Mapping[str, Any]) -> None:
    """Write the log, then the poses, so that poses never stand beside another run's log.

    Both go to temporary files first (``NAME.tmp``, which a killed run's rerun
    writes over); then the evaluation of the earlier run's poses
    (``<stem>_eval.json``) and those poses are removed, the log is renamed into
    place, and the poses last. A kill at any step leaves the earlier pair, the
    new pair, or a log without poses, which a rerun replaces without
    ``--overwrite`` (:func:`check_outputs_free`); an evaluation never stands
    beside poses it did not evaluate.
    """
    from .pose_eval import write_poses

    output = Path(output)
    log_file = log_path(output)
    tmp_log = log_file.with_name(log_file.name + ".tmp")
    tmp_poses = output.with_name(output.name + ".tmp")
    try:
        tmp_log.write_text(json.dumps(log, indent=2), encoding="utf-8")
        write_poses(tmp_poses, poses)
        stale = eval_path(output)
        if stale.exists():
            logger.info("removing %s: the evaluation of the poses this run replaces", stale)
            stale.unlink()
        output.unlink(missing_ok=True)
        tmp_log.replace(log_file)
        tmp_poses.replace(output)
    finally:
        tmp_log.unlink(missing_ok=True)
        tmp_poses.unlink(missing_ok=True)


# --- the reference database ---------------------------------------------------------------


def find_reference_database(reference: Path, database: Path | None = None) -> Path:
    """``database`` or ``database.db`` in the model folder or its parent (megaloc-sfm layout)."""
    if database is not None:
        if not Path(database).is_file():
            raise LocalizationError(f"reference database not found: {database}")
        return Path(database)
    for cand in (reference / "database.db", reference.parent / "database.db"):
        if cand.is_file():
            return cand
    raise LocalizationError(
        f"no COLMAP database.db in {reference} or {reference.parent}: the reference SIFT "
        "keypoints are needed; pass --reference-db (megaloc-sfm writes it beside sfm/)"
    )


def check_reference_database(path: Path, names: Sequence[str]) -> None:
    """Refuse a ``path`` that is not a COLMAP database holding every image of ``names``
    (read-only: pycolmap would write its schema into any file it is given)."""
    import sqlite3

    advice = "give the database.db the model was built from (--reference-db)"
    try:
        with Path(path).open("rb") as fd:
            head = fd.read(16)
    except OSError as err:
        raise LocalizationError(f"cannot read the reference database {path}: {err}") from None
    if head != b"SQLite format 3\x00":
        raise LocalizationError(f"{path} is not a COLMAP database (not an SQLite file); {advice}")
    try:
        with read_only_database(path) as con:
            stored = {row[0] for row in con.execute("SELECT name FROM images")}
            con.execute("SELECT image_id FROM keypoints LIMIT 1").fetchall()
    except sqlite3.Error as err:
        raise LocalizationError(f"{path} is not a COLMAP database ({err}); {advice}") from None
    missing = sorted(set(names) - stored)
    if missing:
        more = f" and {len(missing) - 5} more" if len(missing) > 5 else ""
        raise LocalizationError(
            f"{len(missing)} registered image(s) of the reference model are not in the database "
            f"{path}: {', '.join(missing[:5])}{more}; {advice}"
        )
