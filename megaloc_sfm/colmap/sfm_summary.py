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
        summary["plot"] = _plot(rec, outputs / PLOT_NAME)
    else:
        summary.update({"registered": 0, "total": len(names)})
        (outputs / PLOT_NAME).unlink(missing_ok=True)  # it showed a model that is gone
    _write_json(summary, outputs / SUMMARY_NAME)
    if rec is None:
        hint = {
            "exhaustive": "a larger --max-image-size or photos that overlap more",
            "file": "more pairs in the pairs file, --retrieval exhaustive or a larger "
            "--max-image-size",
        }.get(
            conf["retrieval"], "--retrieval exhaustive, a larger --num or a larger --max-image-size"
        )
        raise reconstruction.MappingError(
            f"no model could be built from {len(names)} images ({match_info.get('verified')} "
            f"verified pairs of {pair_info.get('pairs')} listed); outputs kept in {outputs}. "
            f"Try {hint}"
        )
    need = int(conf["min_registered"])
    if summary["registered"] < need:
        raise reconstruction.MappingError(
            f"only {summary['registered']} of {len(names)} images registered, fewer than "
            f"--min-registered {need}; the model and summary are kept in {outputs}"
        )
    return sfm_dir


def _plot(rec: pycolmap.Reconstruction, path: Path) -> str | None:
    """Draw the top-down plot at ``path``; on failure warn and leave no plot (not an old one)."""
    try:
        from ..viz import plot_reconstruction_topdown

        plot_reconstruction_topdown(rec, path)
    except Exception as err:  # a plot must never lose a finished model
        logger.warning("could not draw %s: %s", path, err)
        path.unlink(missing_ok=True)
        return None
    return path.name


def _write_json(data: Mapping[str, Any], path: Path) -> None:
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps(data, indent=2))
    tmp.replace(path)
