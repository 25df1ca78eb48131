"""megaloc-sfm's last step: ``summary.json`` and the top-down plot of the model it built."""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import pycolmap

from . import matching, reconstruction
from .runner import Runner, logs_built_with

logger = logging.getLogger(__name__)

SFM_NAME = "sfm"
DATABASE_NAME = "database.db"
SUMMARY_NAME = "summary.json"
PLOT_NAME = "sfm-topdown.png"


def finish(
    conf: Mapping[str, Any],
    run: Runner,
    names: Sequence[str],
    outputs: Path,
    pair_info: Mapping[str, Any],
    match_info: Mapping[str, Any],
    map_info: Mapping[str, Any],
) -> Path:
    """Write ``summary.json`` and the top-down plot of the model (a plot of an earlier model is
    removed when there is none); MappingError when the model falls short."""
    sfm_dir = outputs / SFM_NAME
    summary: dict[str, Any] = {
        "images": len(names),
        "retrieval": conf["retrieval"],
        **({"pairs_file": conf["pairs_file"]} if conf["retrieval"] == "file" else {}),
        "mapper": conf["mapping"]["mapper"],
        "models": map_info.get("models", []),
        "mapping_attempts": map_info.get("attempts", 1),
        "pairs": {
            "listed": pair_info.get("pairs"),
            "matched": match_info.get("matched"),
            "verified": match_info.get("verified"),
            "exhaustive": matching.num_exhaustive(len(names)),
        },
        "seconds": run.seconds,
        "seconds_when_built": run.built,
        "skipped": run.skipped,
        **logs_built_with(run),
    }
    n_ex = summary["pairs"]["exhaustive"]
    summary["pairs"]["fraction_of_exhaustive"] = (
        round(summary["pairs"]["listed"] / n_ex, 4) if n_ex else None
    )
    rec = None
    if summary["models"]:
        rec = pycolmap.Reconstruction(str(sfm_dir))
        summary.update(reconstruction.model_stats(rec, len(names)))
        summary["registered_of_total"] = f"{summary['registered']}/{len(names)}"
        summary["unregistered"] = sorted(set(names) - set(reconstruction.registered_names(rec)))
        title = (
            f"top-down view: {summary['registered']} of {len(names)} images registered, "
            f"{summary['points']} points"
        )
        summary["plot"] = plot_model(rec, outputs / PLOT_NAME, title)
    else:
        summary.update({"registered": 0, "total": len(names)})
        (outputs / PLOT_NAME).unlink(missing_ok=True)  # it showed a model that is gone
    write_json(summary, outputs / SUMMARY_NAME)
    if rec is None:
        raise reconstruction.MappingError(
            f"no model could be built from {len(names)} images ({match_info.get('verified')} "
            f"verified pairs of {pair_info.get('pairs')} listed); outputs kept in {outputs}. "
            f"Try {advice(conf, outputs / DATABASE_NAME)}"
        )
    got, need = summary["registered"], int(conf["min_registered"])
    if got < need:
        raise reconstruction.MappingError(
            f"only {got} of {len(names)} images registered, fewer than --min-registered {need}; "
            f"the model and summary are kept in {outputs}. To register more, try "
            f"{advice(conf, outputs / DATABASE_NAME)}"
        )
    if 2 * got < len(names):  # a model, but of a small part of the images
        logger.warning(
            "only %d of %d images registered (the model is in %s); to register more, try %s",
            got,
            len(names),
            sfm_dir,
            advice(conf, outputs / DATABASE_NAME),
        )
    return sfm_dir


def advice(conf: Mapping[str, Any], database: Path) -> str:
    """What may register more images, for the settings ``conf`` of a run: the global mapper
    (walks and video: the incremental one often fails on forward motion), denser pairs, and
    a larger SIFT size when SIFT saw the images (``database``'s cameras) downscaled."""
    tips = []
    if conf["mapping"]["mapper"] == "incremental":
        tips.append("--mapper global (the better one for walks and video)")
    tips += {
        "megaloc": ["--retrieval exhaustive", f"a larger --num (it is {conf['num_pairs']})"],
        "sequential": [
            "--retrieval exhaustive",
            f"more neighbours (--set sequential_overlap={2 * int(conf['sequential_overlap'])})",
        ],
        "file": ["more pairs in the pairs file", "--retrieval exhaustive"],
    }.get(conf["retrieval"], ["photos that overlap more"])
    size, side = int(conf["features"]["max_image_size"]), _long_side(database)
    if size > 0 and side is not None and size < side:
        tips.append(f"a larger --max-image-size (it is {size}, the images' long side {side} px)")
    return " or ".join(tips) if len(tips) < 3 else ", ".join(tips[:-1]) + f" or {tips[-1]}"


def _long_side(database: Path) -> int | None:
    """The long side of the largest camera in ``database``, px (None: not known)."""
    import sqlite3

    from .checks import read_only_database

    if not database.is_file():
        return None
    try:
        with read_only_database(database) as con:
            row = con.execute("SELECT MAX(MAX(width, height)) FROM cameras").fetchone()
    except sqlite3.Error:
        return None
    return int(row[0]) if row and row[0] is not None else None


def plot_model(
    rec: pycolmap.Reconstruction,
    path: Path,
    title: str | None = None,
    highlight: Sequence[str] = (),
) -> str | None:
    """Draw the top-down plot at ``path`` (the cameras of ``highlight`` marked apart); on
    failure warn and leave no plot (not an old one)."""
    try:
        from ..viz import plot_reconstruction_topdown

        plot_reconstruction_topdown(rec, path, title=title, highlight=highlight)
    except Exception as err:  # a plot must never lose a finished model
        logger.warning("could not draw %s: %s", path, err)
        path.unlink(missing_ok=True)
        return None
    return path.name


def write_json(data: Mapping[str, Any], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)
