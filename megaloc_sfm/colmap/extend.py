"""megaloc-extend: new photos added to a megaloc-sfm model, which is continued, not rebuilt.

The reference (a megaloc-sfm outputs folder) is only read, under a shared lock. Its
database and descriptors are copied into ``outputs`` and completed there, stage by
stage, each resumable as megaloc-sfm's are (``stages.json``):

1. descriptors: MegaLoc descriptors of every image, the reference's copied from its
   ``global-feats-megaloc.h5`` when they were made with the same weights;
2. pairs: each new photo's ``num_pairs`` most similar images among all (reference and
   new), unique (``pairs-extend.txt``);
3. features: the reference's database copied, then the new photos' SIFT added with the
   reference's SIFT and camera settings;
4. matching: those pairs only (the reference's matches are kept);
5. mapping: pycolmap's incremental mapper continues the reference model, registering
   the new photos with the reference's poses kept as they are; with ``refine_existing``
   bundle adjustment refines them too, and the model is then taken back to the
   reference's frame.

``outputs`` is then a megaloc-sfm outputs folder of all the images: megaloc-localize
and another megaloc-extend take it as their reference.
"""

from __future__ import annotations

import contextlib
import logging
import shutil
import sqlite3
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import merge_conf, save_yaml
from . import features, matching, reconstruction
from .checks import read_only_database, writable_folder
from .descriptors_stage import descriptors_stage, stage_weights
from .extend_reference import (
    CONFIG_NAME,
    ExtendError,
    Reference,
    align_to_reference,
    check_images_present,
    extend_conf,
    read_reference,
    reference_shift,
    same_folder,
    shared_camera,
)
from .folder_lock import hold_outputs, reading_outputs
from .runner import RUN_RECORD, ColmapLog, PycolmapStderr, Runner, logs_built_with
from .sfm import DESCRIPTORS_NAME, RUN_FILES, WORK_NAME, images_key, scan_images, stage_settings
from .sfm_conf import mapping_settings
from .sfm_summary import DATABASE_NAME, PLOT_NAME, SFM_NAME, SUMMARY_NAME, plot_model, write_json
from .state import file_signature, fingerprint

__all__ = ["PAIRS_NAME", "ExtendError", "main"]

logger = logging.getLogger(__name__)

PAIRS_NAME = "pairs-extend.txt"


@dataclass
class _Plan:
    """What the checks (which write nothing) found."""

    ref: Reference
    conf: dict[str, Any]
    new: list[str]  # the photos to add
    names: list[str]  # every image: the reference's and the new ones, sorted
    run: Runner
    replaced: list[Path]  # files no run recorded, that --overwrite replaces
    camera: int | None  # the reference's camera the new photos share (camera mode single)
    ident: str | None  # SHA-256 of the weights (None: unknown)
    known: dict[str, Any] | None  # the weights' hash note to record


def main(
    conf: Mapping[str, Any] | None,
    reference: Path,
    images: Path,
    outputs: Path,
    *,
    image_list: Path | Sequence[str] | None = None,
    refine_existing: bool = False,
    weights: str | Path | None = None,
    model: Any | None = None,
    overwrite: bool = False,
    verbose: bool = False,
) -> Path:
    """Add the photos of ``images`` that ``reference``'s model lacks to it, in ``outputs``.

    The new photos are those the model has not registered: photos its database holds
    already (e.g. ones its mapping left out) keep their SIFT and matches.

    Args:
        conf: settings over the reference's own (``config.yaml``): those of
            :data:`~.extend_reference.OPEN_KEYS` only (``num_pairs``, ``pairs``,
            ``matching``, ``mapping.incremental``, threads, ...).
        reference: a megaloc-sfm outputs folder (or its ``sfm/``); never written.
        images: the folder of the reference's photos and the new ones; ``image_list``
            restricts the scan (names relative to ``images``).
        outputs: a new folder (or one an earlier run of this command wrote).
        refine_existing: let bundle adjustment refine the reference's camera poses too
            (default: they are kept as they are, and so is the model's frame).
    Returns:
        ``outputs / "sfm"``, the extended model.
    Raises:
        ExtendError: a reference, images or outputs that cannot be extended, before
            anything is written.
        MappingError: none of the new photos registered (everything built is kept).
    """
    with PycolmapStderr(verbose):
        outputs, images = Path(outputs), Path(images)
        plan = _check(conf, Path(reference), images, outputs, image_list, weights, model, overwrite)
        outputs.mkdir(parents=True, exist_ok=True)
        with hold_outputs(outputs), reading_outputs([plan.ref.folder], command="megaloc-extend"):
            if plan.run.state.changed():  # a run that just ended wrote the folder
                logger.info("%s changed while this run checked it: checking again", outputs)
                plan = _check(
                    conf, Path(reference), images, outputs, image_list, weights, model, overwrite
                )
            with ColmapLog(outputs, verbose) as log:
                return _stages(plan, images, outputs, refine_existing, weights, model, log)


def _check(
    overrides: Mapping[str, Any] | None,
    reference: Path,
    images: Path,
    outputs: Path,
    image_list: Path | Sequence[str] | None,
    weights: str | Path | None,
    model: Any | None,
    overwrite: bool,
) -> _Plan:
    """The reference, the images, the settings, the outputs and the weights, checked."""
    ref = read_reference(reference)
    if same_folder(ref.folder, outputs) or same_folder(ref.model, outputs):
        raise ExtendError(
            f"--outputs {outputs} is the reference's folder; the reference is never changed: "
            "give a new folder for the extended model"
        )
    conf = extend_conf(ref, overrides)
    writable_folder(outputs, "--outputs")
    scanned = scan_images(images, outputs, image_list)
    registered = set(ref.registered)
    new = [n for n in scanned if n not in registered]  # some may be in its database already
    if not new:
        where = "list them in --image-list" if image_list is not None else "put them in --images"
        raise ExtendError(
            f"every image of --images {images}{' (--image-list)' if image_list else ''} is "
            f"registered in the reference ({len(scanned)} of them): nothing to add; to add new "
            f"photos, {where}"
        )
    check_images_present(ref, images)
    features.check_decodable(images, new)
    names = sorted(set(ref.names) | set(new))
    run = Runner(outputs, overwrite)
    replaced = run.check_foreign(
        {
            RUN_RECORD: [outputs / n for n in RUN_FILES],
            "descriptors": [outputs / DESCRIPTORS_NAME],
            "pairs": [outputs / PAIRS_NAME],
            "features": [outputs / DATABASE_NAME],
            "mapping": [outputs / SFM_NAME, outputs / WORK_NAME],
        }
    )
    desc = outputs / DESCRIPTORS_NAME
    ident, noted = stage_weights(
        run,
        conf["descriptors"],
        desc,
        images,
        names,
        images_key(images, names),
        desc in replaced,
        weights,
        model,
    )
    camera = shared_camera(ref, images, new)
    return _Plan(ref, conf, new, names, run, replaced, camera, ident, noted)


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


def _stages(
    plan: _Plan,
    images: Path,
    outputs: Path,
    refine_existing: bool,
    weights: str | Path | None,
    model: Any | None,
    log: ColmapLog,
) -> Path:
    """Run (or skip) every stage, the folders locked and checked."""
    ref, conf, run, new, names = plan.ref, plan.conf, plan.run, plan.new, plan.names
    desc_path, pairs_path = outputs / DESCRIPTORS_NAME, outputs / PAIRS_NAME
    database, sfm_dir, work = outputs / DATABASE_NAME, outputs / SFM_NAME, outputs / WORK_NAME
    run.state.clear_leftovers()
    run.state.start(RUN_RECORD, [outputs / n for n in RUN_FILES])
    if plan.known:
        run.state.set_note("weights", plan.known)
    save_yaml(conf, outputs / CONFIG_NAME)

    # 1. descriptors of every image (the reference's copied when made with these weights)
    descriptors_stage(
        run,
        conf["descriptors"],
        images,
        names,
        desc_path,
        images_key(images, names),
        plan.ident,
        desc_path in plan.replaced,
        weights=weights,
        model=model,
        seed=ref.folder / DESCRIPTORS_NAME,
    )

    # 2. each new photo's partners among every image
    pairs_key = fingerprint(
        {"p": {k: conf[k] for k in ("num_pairs", "pairs")}, "new": new, "all": names}, [desc_path]
    )

    def make_pairs() -> dict[str, Any]:
        from .. import pairs
        from ..pair_lists import sequential_pairs

        pconf = merge_conf(pairs.default_conf, {"num": int(conf["num_pairs"]), "unique": True})
        pconf = merge_conf(pconf, conf["pairs"] or {}, "pairs")
        window, pconf["sequential"] = int(pconf["sequential"]), 0  # among every image, below
        pairs.main(pconf, desc_path, pairs_path, overwrite=True, query_list=new, db_list=names)
        listed = matching.read_pairs(pairs_path)
        if window:  # each new photo's neighbours before and after it, old or new
            added, seen = set(new), {frozenset(p) for p in listed}
            listed += [
                p
                for p in sequential_pairs(names, window)
                if (p[0] in added or p[1] in added) and frozenset(p) not in seen
            ]
            matching.write_pairs(pairs_path, listed)
        return {"pairs": len(matching.unique_pairs(listed))}

    pair_info = run.stage("pairs", pairs_key, [pairs_path], make_pairs)

    # 3. the reference's database copied, the new photos' SIFT added
    feat_key = fingerprint(
        {
            "f": stage_settings(conf["features"]),
            "img": images_key(images, new),
            "ref": file_signature(ref.database),
            "camera": plan.camera,
        }
    )

    def make_features() -> dict[str, Any]:
        run.state.forget("matching")  # its matches go with the old database
        if conf["check_disk_space"]:
            features.check_database_room(
                conf["features"],
                database,
                len(new),
                int(pair_info.get("pairs") or 0),
                features.max_matches(conf["matching"]),
                copied=ref.database.stat().st_size,
            )
        copy_database(ref.database, database)
        fconf = conf["features"]
        if plan.camera is not None:  # one camera for all, as the reference's mode says
            fconf = {**fconf, "reader": {**fconf["reader"], "existing_camera_id": plan.camera}}
        features.extract_database(fconf, images, database, new)
        return {"images": len(names), "new": len(new)}

    run.stage("features", feat_key, [database], log.wrap(make_features))

    # 4. the new pairs matched; what an interrupted run matched is kept (pycolmap skips it)
    match_key = fingerprint({"m": stage_settings(conf["matching"]), "f": feat_key}, [pairs_path])

    def make_matches() -> dict[str, Any]:
        return matching.match_database(conf["matching"], database, pairs_path)

    match_info = run.stage("matching", match_key, [database], log.wrap(make_matches), owns=[])

    # 5. the reference model continued
    map_key = fingerprint(
        {"m": mapping_settings(conf["mapping"]), "k": match_key, "refine": bool(refine_existing)},
        sorted(ref.model.glob("*.bin")),
    )

    def make_models() -> dict[str, Any]:
        shutil.rmtree(work, ignore_errors=True)  # what an interrupted run left
        models = reconstruction.run_mapping(
            conf["mapping"],
            database,
            images,
            work,
            input_path=ref.model,
            fix_existing=not refine_existing,
        )
        aligned = None  # how the model holding the reference's images was taken back
        if refine_existing:  # bundle adjustment moved the frame: back to the reference's
            for rec in models.values():
                aligned = align_to_reference(ref, rec) or aligned
        counts = reconstruction.save_models(models, sfm_dir)
        shutil.rmtree(work, ignore_errors=True)
        return {"models": counts, "aligned": aligned}

    map_info = run.stage("mapping", map_key, [sfm_dir], log.wrap(make_models), owns=[sfm_dir, work])
    return _finish(plan, outputs, refine_existing, pair_info, match_info, map_info)


def _finish(
    plan: _Plan,
    outputs: Path,
    refine_existing: bool,
    pair_info: Mapping[str, Any],
    match_info: Mapping[str, Any],
    map_info: Mapping[str, Any],
) -> Path:
    """``summary.json`` and the top-down plot; MappingError when no new photo registered."""
    ref, new, names, run = plan.ref, plan.new, plan.names, plan.run
    sfm_dir = outputs / SFM_NAME
    summary: dict[str, Any] = {
        "reference": str(ref.folder),
        "images": len(names),
        "reference_images": len(ref.registered),
        "new_images": len(new),
        "refine_existing": bool(refine_existing),
        "aligned_to_reference": map_info.get("aligned"),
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
            f"({len(got & set(new))} of {len(new)} new), {summary['points']} points"
        )
        summary["plot"] = plot_model(rec, outputs / PLOT_NAME, title)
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
            f"outputs kept in {outputs}. Try {_advice(plan.conf)}"
        )
    if summary["new_unregistered"]:
        logger.warning(
            "%d of %d new photo(s) did not register: %s",
            len(summary["new_unregistered"]),
            len(new),
            ", ".join(summary["new_unregistered"][:5]),
        )
    return sfm_dir


def _advice(conf: Mapping[str, Any]) -> str:
    """What may register more of the added photos, for the settings ``conf``."""
    tips = (
        []
        if int((conf["pairs"] or {}).get("sequential") or 0)
        else ["--sequential W (walks, video)"]
    )
    tips.append(f"a larger --num (it is {conf['num_pairs']})")
    tips.append(
        "--set mapping.incremental.mapper.abs_pose_min_num_inliers=15 (pycolmap's is 30) when "
        "they see few of the reference's points (photos past the edge of its map)"
    )
    return ", ".join(tips) + ", or megaloc-sfm on all the photos"
