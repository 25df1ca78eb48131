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
   reference's frame. The new photos it leaves out (past the edge of the reference's
   map) are then bridged (:mod:`.extend_bridge`).

``outputs`` is then a megaloc-sfm outputs folder of all the images: megaloc-localize
and another megaloc-extend take it as their reference.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..config import merge_conf, save_yaml
from . import features, matching, reconstruction
from .checks import writable_folder
from .descriptors_stage import descriptors_stage, stage_weights
from .extend_bridge import HOPS, ROUNDS
from .extend_bridge import bridge as bridge_photos
from .extend_cameras import CameraPlan, camera_plan
from .extend_database import copy_database, keep_reference_matches
from .extend_reference import (
    CONFIG_NAME,
    ExtendError,
    Reference,
    align_to_reference,
    check_images_present,
    extend_conf,
    inside,
    read_reference,
    signature,
)
from .extend_summary import finish
from .folder_lock import hold_outputs, reading_outputs
from .reconstruction import registered_names
from .runner import RUN_RECORD, ColmapLog, PycolmapStderr, Runner
from .sfm import DESCRIPTORS_NAME, RUN_FILES, WORK_NAME, images_key, scan_images, stage_settings
from .sfm_conf import mapping_settings
from .sfm_summary import DATABASE_NAME, SFM_NAME
from .state import STATE_NAME, WRITER, file_signature, fingerprint

__all__ = ["PAIRS_NAME", "ExtendError", "copy_database", "main"]

logger = logging.getLogger(__name__)

PAIRS_NAME = "pairs-extend.txt"
COMMAND = "megaloc-extend"  # the WRITER note of the folders it writes
MATCHING_NOTE = "matched_with"  # the key of the matching stage the new pairs were matched with


@dataclass
class _Plan:
    """What the checks (which write nothing) found."""

    ref: Reference
    conf: dict[str, Any]
    new: list[str]  # the photos to add
    names: list[str]  # every image: the reference's and the new ones, sorted
    run: Runner
    replaced: list[Path]  # files no run recorded, that --overwrite replaces
    img_key: list[Any]  # what the descriptors stage is keyed on (:func:`.sfm.images_key`)
    camera: CameraPlan | None  # modes single, per_folder, exif: who shares the reference's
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
    bridge: bool = True,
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
        bridge: pose the new photos the continued mapping leaves out (past the edge of
            the reference's map) through a small model of their own
            (:mod:`.extend_bridge`).
    Returns:
        ``outputs / "sfm"``, the extended model.
    Raises:
        ExtendError: a reference, images or outputs that cannot be extended, before
            anything is written.
        MappingError: none of the new photos registered (everything built is kept).
    """
    with PycolmapStderr(verbose):
        outputs, images = Path(outputs), Path(images)

        def check() -> _Plan:
            return _check(
                conf, Path(reference), images, outputs, image_list, weights, model, overwrite
            )

        plan = check()
        with reading_outputs([plan.ref.folder], command="megaloc-extend"):
            outputs.mkdir(parents=True, exist_ok=True)
            with hold_outputs(outputs, writer="megaloc-extend"):
                # a run that ended while this one checked may have written either folder
                if plan.run.state.changed() or plan.ref.signature != signature(plan.ref.folder):
                    logger.info("%s or the reference changed meanwhile: checking again", outputs)
                    plan = check()
                with ColmapLog(outputs, verbose) as log:
                    return _stages(
                        plan, images, outputs, (refine_existing, bridge), weights, model, log
                    )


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
    if inside(outputs, ref.folder):
        raise ExtendError(
            f"--outputs {outputs} is the reference's folder or lies in it; the reference is "
            "never changed: give a folder outside it for the extended model"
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
    if run.state.writer() not in (None, COMMAND) and not overwrite:
        raise ExtendError(
            f"--outputs {outputs} holds a {run.state.writer()} run (its {STATE_NAME}); "
            "megaloc-extend writes a folder of its own: choose another --outputs, or pass "
            "--overwrite to replace that run"
        )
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
    img_key = images_key(images, names)
    ident, noted = stage_weights(
        run,
        conf["descriptors"],
        desc,
        images,
        names,
        img_key,
        desc in replaced,
        weights,
        model,
    )
    camera = camera_plan(ref, images, new)
    return _Plan(ref, conf, new, names, run, replaced, img_key, camera, ident, noted)


def _stages(
    plan: _Plan,
    images: Path,
    outputs: Path,
    how: tuple[bool, bool],
    weights: str | Path | None,
    model: Any | None,
    log: ColmapLog,
) -> Path:
    """Run (or skip) every stage, the folders locked and checked; ``how``: whether the
    reference's poses are refined, and whether the photos left out are bridged."""
    refine_existing, bridge = how
    ref, conf, run, new, names = plan.ref, plan.conf, plan.run, plan.new, plan.names
    desc_path, pairs_path = outputs / DESCRIPTORS_NAME, outputs / PAIRS_NAME
    database, sfm_dir, work = outputs / DATABASE_NAME, outputs / SFM_NAME, outputs / WORK_NAME
    run.state.clear_leftovers()
    run.state.start(RUN_RECORD, [outputs / n for n in RUN_FILES])
    run.state.drop_other_writer(COMMAND)  # --overwrite: a megaloc-sfm run's folder
    run.state.set_note(WRITER, {"command": COMMAND})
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
        plan.img_key,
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
            "camera": plan.camera.key() if plan.camera else None,
        }
    )

    def make_features() -> dict[str, Any]:
        run.state.forget("matching")  # its matches go with the old database
        run.state.set_note(MATCHING_NOTE, {})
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
        if plan.camera is None:
            features.extract_database(fconf, images, database, new)
        else:  # the reference's cameras for the photos that share them, new ones for the rest
            for camera, same in plan.camera.shared.items():  # (pycolmap's per_folder makes
                reader = {**fconf["reader"], "existing_camera_id": camera}  # new ones)
                shared = {**fconf, "camera_mode": "single", "reader": reader}
                features.extract_database(shared, images, database, same)
            if plan.camera.rest:
                rest = {**fconf, "camera_mode": plan.camera.rest_mode}
                features.extract_database(rest, images, database, plan.camera.rest)
        return {"images": len(names), "new": len(new)}

    run.stage("features", feat_key, [database], log.wrap(make_features))

    # 4. the new pairs matched: what a run cut short with these settings matched is kept
    # (pycolmap skips it), what runs with other settings or pairs matched is removed first
    match_key = fingerprint({"m": stage_settings(conf["matching"]), "f": feat_key}, [pairs_path])

    def make_matches() -> dict[str, Any]:
        if run.state.note(MATCHING_NOTE).get("key") != match_key:
            keep_reference_matches(ref.database, database)
            run.state.set_note(MATCHING_NOTE, {"key": match_key})
        return matching.match_database(conf["matching"], database, pairs_path)

    match_info = run.stage("matching", match_key, [database], log.wrap(make_matches), owns=[])

    # 5. the reference model continued
    settings = {"m": mapping_settings(conf["mapping"]), "k": match_key, "refine": refine_existing}
    if bridge:
        settings["bridge"] = {"hops": HOPS, "rounds": ROUNDS}
    map_key = fingerprint(settings, sorted(ref.model.glob("*.bin")))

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
        bridged: list[str] = []
        if bridge and models:  # into the model that holds the most of the reference
            held = set(ref.registered)
            main = max(models, key=lambda k: len(set(registered_names(models[k])) & held))
            todo = set(new) - {n for rec in models.values() for n in registered_names(rec)}
            if todo:
                models[main], bridged = bridge_photos(
                    models[main], conf["mapping"], database, images, work / "bridge", sorted(todo)
                )
        counts = reconstruction.save_models(models, sfm_dir)
        shutil.rmtree(work, ignore_errors=True)
        return {"models": counts, "aligned": aligned, "bridged": bridged}

    map_info = run.stage("mapping", map_key, [sfm_dir], log.wrap(make_models), owns=[sfm_dir, work])
    return finish(
        ref, conf, run, new, names, outputs, refine_existing, (pair_info, match_info, map_info)
    )
