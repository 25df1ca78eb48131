"""megaloc-extend's last step: ``summary.json`` and the top-down plot of the extended model."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from . import reconstruction
from .extend_reference import Reference, reference_shift
from .runner import Runner, logs_built_with
from .sfm_summary import PLOT_NAME, SFM_NAME, SUMMARY_NAME, plot_model, write_json

logger = logging.getLogger(__name__)


def finish(
    ref: Reference,
    conf: Mapping[str, Any],
    run: Runner,
    new: Sequence[str],
    names: Sequence[str],
    outputs: Path,
    refine_existing: bool,
    infos: tuple[Mapping[str, Any], Mapping[str, Any], Mapping[str, Any]],
) -> Path:
    """``summary.json`` and the top-down plot of the model ``run`` built from ``names`` (the
    reference's and the ``new`` photos'), ``infos`` the pairs, matching and mapping stages'
    info; MappingError when no new photo registered."""
    pair_info, match_info, map_info = infos
    sfm_dir = outputs / SFM_NAME
    summary: dict[str, Any] = {
        "reference": str(ref.folder),
        "images": len(names),
        "reference_images": len(ref.registered),
        "new_images": len(new),
        "refine_existing": bool(refine_existing),
        "aligned_to_reference": map_info.get("aligned"),
        "bridged": map_info.get("bridged", []),
        "models": map_info.get("models", []),
        "pairs": {
            "listed": pair_info.get("pairs"),
            "matched": match_info.get("matched"),
            "verified": match_info.get("verified"),
        },
        "seconds": run.seconds,
        "seconds_when_built": run.built,
        "skipped": run.skipped,
        **logs_built_with(run),
    }
    rec = reconstruction.read_model(sfm_dir) if summary["models"] else None
    got: set[str] = set()
    if rec is not None:
        summary.update(reconstruction.model_stats(rec, len(names)))
        got = set(reconstruction.registered_names(rec))
        summary["registered_of_total"] = f"{summary['registered']}/{len(names)}"
        summary["reference_moved"] = reference_shift(ref, rec)
        title = (
            f"top-down view: {summary['registered']} of {len(names)} images registered "
            f"({len(got & set(new))} of {len(new)} added), {summary['points']} points"
        )
        summary["plot"] = plot_model(rec, outputs / PLOT_NAME, title, highlight=new)
    else:
        (outputs / PLOT_NAME).unlink(missing_ok=True)
    summary["new_registered"] = sorted(got & set(new))
    summary["new_unregistered"] = sorted(set(new) - got)
    summary["reference_unregistered"] = sorted(set(ref.registered) - got) if rec else []
    write_json(summary, outputs / SUMMARY_NAME)
    if not summary["new_registered"]:
        raise reconstruction.MappingError(
            f"none of the {len(new)} new photo(s) registered in the model of {ref.folder} "
            f"({match_info.get('verified')} of {pair_info.get('pairs')} pairs verified); "
            f"outputs kept in {outputs}. Try {advice(conf, match_info.get('verified'))}"
        )
    if summary["new_unregistered"]:
        logger.warning(
            "%d of %d new photo(s) did not register: %s",
            len(summary["new_unregistered"]),
            len(new),
            ", ".join(summary["new_unregistered"][:5]),
        )
    return sfm_dir


def advice(conf: Mapping[str, Any], verified: int | None) -> str:
    """What may register more of the added photos, for the settings ``conf`` of a run
    whose new pairs ``verified`` had a two-view geometry."""
    if not verified:
        return (
            "photos of the reference's place: none of their pairs was verified (or matching.* "
            "settings that refuse fewer)"
        )
    tips = [] if int((conf["pairs"] or {}).get("sequential") or 0) else ["--sequential W (walks)"]
    tips.append(f"a larger --num (it is {conf['num_pairs']})")
    mapper = (conf["mapping"]["incremental"] or {}).get("mapper") or {}
    need = int(mapper.get("abs_pose_min_num_inliers", 30))  # pycolmap's default: 30
    if need > 10:
        tips.append(
            f"--set mapping.incremental.mapper.abs_pose_min_num_inliers={max(10, need // 2)} "
            f"(it is {need}) when they see few of the reference's points (photos past the "
            "edge of its map)"
        )
    return ", ".join(tips) + ", or megaloc-sfm on all the photos"
