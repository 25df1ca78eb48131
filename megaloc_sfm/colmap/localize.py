"""megaloc-localize: poses of query images in a pycolmap reference model.

Per query: the top ``num`` registered reference images by MegaLoc, SIFT on the
query, matches to the reference keypoints (COLMAP database), 2D-3D through the
reference tracks, then pycolmap's LO-RANSAC absolute pose and its refinement.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch
from tqdm import tqdm

from ..config import merge_conf
from ..errors import UserError
from . import features
from .checks import boolean, groups, integer, number, writable_file
from .folder_lock import reading_outputs
from .localize_descriptors import REF_DESCRIPTORS, describe_both
from .matching import match_sift
from .queries import QueryCamera, camera_for_query, find_queries
from .reconstruction import read_model, registered_names
from .retrieval_stages import check_retrieval_conf
from .sfm_conf import check_features
from .state import fingerprint

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "num": 10,  # retrieved reference images per query
    "descriptors": {"preset": "megaloc", "conf": {}},
    # SIFT; max_image_size None: the reference megaloc-sfm run's setting (its config.yaml)
    "features": {**features.default_conf, "max_image_size": None},
    "max_ratio": 0.8,
    "max_distance": 0.7,
    "ransac_threshold": 12.0,  # px, LO-RANSAC inlier threshold
    "min_inliers": 12,
    # with the pose, refine the focal length / the distortion (extra) params of queries whose
    # intrinsics are a guess (EXIF, a reference camera, the default); a query list's are kept
    "refine_focal": True,
    "refine_extra_params": False,
    "fallback": "none",  # none | top1 (the top-1 reference pose for failed queries)
    "seed": 0,  # RANSAC random seed (-1: random)
}


def check_conf(conf: Mapping[str, Any], devices: bool = True) -> None:
    """Every value checked before any work (ConfigError naming the option).

    ``devices``: also refuse a descriptor device this machine lacks (no model given).
    """
    groups(default_conf, conf)
    if conf["fallback"] not in ("none", "top1"):
        raise UserError(f"--fallback must be none or top1; got {conf['fallback']!r}")
    integer(conf["num"], "num", 1, " (--num)")
    number(conf["ransac_threshold"], "ransac_threshold", above=0, hint=" (--ransac-threshold)")
    integer(conf["min_inliers"], "min_inliers", 0, " (--min-inliers)")
    number(conf["max_ratio"], "max_ratio", above=0, at_most=1)
    number(conf["max_distance"], "max_distance", above=0)
    boolean(conf["refine_focal"], "refine_focal")
    boolean(conf["refine_extra_params"], "refine_extra_params")
    integer(conf["seed"], "seed", -1, " (-1: random)")
    check_features(conf["features"], "features", sfm=False)
    check_retrieval_conf(conf["descriptors"], devices=devices)


class LocalizationError(UserError):
    """Missing reference data, or a reference model that does not match its database."""


class OutputExistsError(LocalizationError):
    """An output file exists and ``overwrite`` was not asked for."""


def check_free(paths: Sequence[Path]) -> None:
    """Refuse when any of ``paths`` exists (the caller did not ask to overwrite)."""
    for path in paths:
        if Path(path).exists():
            raise OutputExistsError(
                f"{path} exists; pass --overwrite to replace it or choose another --output"
            )


def check_outputs_free(output: Path) -> None:
    """Refuse the poses file and its log when either exists, but for a log of this command
    without its poses: what a run cut short leaves (see :func:`write_outputs`), replaced."""
    log = log_path(output)
    check_free([output])
    if log.exists() and not _own_log(log):
        check_free([log])
    if log.exists():
        logger.info("%s is the log of a run cut short (no %s): it is replaced", log, output.name)


def _own_log(path: Path) -> bool:
    """Whether ``path`` is a log that megaloc-localize wrote (its summary and queries)."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, UnicodeDecodeError, ValueError):
        return False
    summary = data.get("summary") if isinstance(data, dict) else None
    return (
        isinstance(summary, dict)
        and "conf_key" in summary
        and isinstance(data.get("queries"), dict)
    )


def write_outputs(output: Path, poses: Mapping[str, Any], log: Mapping[str, Any]) -> None:
    """Write the log, then the poses, so that poses never stand beside another run's log.

    Both go to temporary files first (``NAME.tmp``, which a killed run's rerun
    writes over); then an earlier run's poses are removed, the log is renamed
    into place, and the poses last. A kill at any step leaves the earlier pair,
    the new pair, or a log without poses, which a rerun replaces without
    ``--overwrite`` (:func:`check_outputs_free`).
    """
    from .pose_eval import write_poses

    log_file = log_path(output)
    tmp_log = log_file.with_name(log_file.name + ".tmp")
    tmp_poses = output.with_name(output.name + ".tmp")
    try:
        tmp_log.write_text(json.dumps(log, indent=2))
        write_poses(tmp_poses, poses)
        output.unlink(missing_ok=True)
        tmp_log.replace(log_file)
        tmp_poses.replace(output)
    finally:
        tmp_log.unlink(missing_ok=True)
        tmp_poses.unlink(missing_ok=True)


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


def retrieve(q: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` database rows by inner product: ``(scores [Nq, k], indices [Nq, k])``."""
    from ..retrieval import topk

    scores, idx = topk(torch.from_numpy(q), torch.from_numpy(db), k)
    return scores.numpy(), idx.numpy()


class ReferenceIndex:
    """Reference keypoints, descriptors and their 3D points, loaded per image on demand."""

    def __init__(self, rec: pycolmap.Reconstruction, database: Path) -> None:
        self.rec = rec
        self.db = pycolmap.Database.open(database)
        self.by_name = {im.name: im for im in rec.images.values() if im.has_pose}
        self._cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(descriptors uint8 [N, 128], point3D id per keypoint int64 [N], -1 for none)``."""
        if name in self._cache:
            return self._cache[name]
        image = self.by_name[name]
        db_image = self.db.read_image_with_name(name)
        if db_image is None:
            raise LocalizationError(f"reference image {name} is not in the reference database")
        desc = np.asarray(self.db.read_descriptors(db_image.image_id).data, np.uint8)
        if len(desc) != image.num_points2D():
            raise LocalizationError(
                f"reference image {name}: {len(desc)} keypoints in the database but "
                f"{image.num_points2D()} in the model; use the database the model was built from"
            )
        ids = np.array([p.point3D_id if p.has_point3D() else -1 for p in image.points2D], np.int64)
        self._cache[name] = (desc, ids)
        return self._cache[name]

    def close(self) -> None:
        self.db.close()


def localize_one(
    conf: Mapping[str, Any],
    xy: np.ndarray,
    desc: np.ndarray,
    qcam: QueryCamera,
    retrieved: Sequence[str],
    index: ReferenceIndex,
) -> dict[str, Any]:
    """Pose of one query from its SIFT ``xy [N, 2]``, ``desc [N, 128]`` and retrieved names."""
    pairs: list[np.ndarray] = []
    per_image = {}
    for name in retrieved:
        rdesc, ids = index.get(name)
        m = match_sift(desc, rdesc, conf["max_ratio"], conf["max_distance"])
        m = m[ids[m[:, 1]] >= 0]
        per_image[name] = len(m)
        pairs.append(np.stack([m[:, 0], ids[m[:, 1]]], 1))
    # one correspondence per (query keypoint, 3D point): a track seen in several images counts once
    both = np.unique(np.concatenate(pairs), axis=0) if pairs else np.zeros((0, 2), np.int64)
    pts2d = xy[both[:, 0]]
    ids = both[:, 1]
    pts3d = np.array([index.rec.points3D[int(i)].xyz for i in ids], np.float64).reshape(-1, 3)
    out: dict[str, Any] = {"matches_2d3d": len(ids), "matches_per_image": per_image}
    camera = qcam.camera
    if len(ids) < 4:
        return {**out, "success": False, "inliers": 0, "reason": "fewer than 4 2D-3D matches"}
    est = pycolmap.AbsolutePoseEstimationOptions()
    est.ransac.max_error = float(conf["ransac_threshold"])
    est.ransac.random_seed = int(conf["seed"])
    est.estimate_focal_length = qcam.estimate_focal
    ref = pycolmap.AbsolutePoseRefinementOptions()
    ref.refine_focal_length = qcam.refine_focal and bool(conf["refine_focal"])
    ref.refine_extra_params = qcam.refine_focal and bool(conf["refine_extra_params"])
    result = pycolmap.estimate_and_refine_absolute_pose(pts2d, pts3d, camera, est, ref)
    if result is None:
        return {**out, "success": False, "inliers": 0, "reason": "RANSAC found no pose"}
    inliers = int(result["num_inliers"])
    out["inliers"] = inliers
    out["camera"] = {
        "model": camera.model_name,
        "width": camera.width,
        "height": camera.height,
        "params": [float(v) for v in camera.params],
    }
    if inliers < int(conf["min_inliers"]):
        return {**out, "success": False, "reason": f"{inliers} inliers < {conf['min_inliers']}"}
    return {**out, "success": True, "cam_from_world": result["cam_from_world"]}


def main(
    conf: Mapping[str, Any] | None,
    reference: Path,
    reference_images: Path,
    queries: Path,
    output: Path,
    *,
    query_images: Path | None = None,
    reference_db: Path | None = None,
    weights: str | Path | None = None,
    model: Any | None = None,
    overwrite: bool = False,
) -> Path:
    """Localize ``queries`` (a folder, or an hloc query list) in ``reference``; returns ``output``.

    Writes ``output`` (``name qw qx qy qz tx ty tz``, world to camera, localized
    queries only) and ``<output stem>_log.json`` (every query: retrieved names,
    inliers, success, intrinsics source). Either existing is refused (before
    any work) unless ``overwrite``, but for the log that a run cut short left
    without its poses (see :func:`write_outputs`). While it reads a megaloc-sfm
    outputs folder (the model's, or the database's), that folder's lock is held
    shared: a megaloc-sfm rebuilding it refuses this run, and is refused by it.
    """
    conf = merge_conf(default_conf, conf)
    check_conf(conf, devices=model is None)
    reference, output = Path(reference), Path(output)
    writable_file(output, "--output")
    if not overwrite:
        check_outputs_free(output)
    folders = [reference, reference.parent, *([Path(reference_db).parent] if reference_db else [])]
    with reading_outputs(folders):
        _localize(conf, reference, reference_images, queries, output, query_images=query_images,
                  reference_db=reference_db, weights=weights, model=model,
                  overwrite=overwrite)  # fmt: skip
    return output


def _localize(
    conf: Mapping[str, Any],
    reference: Path,
    reference_images: Path,
    queries: Path,
    output: Path,
    *,
    query_images: Path | None,
    reference_db: Path | None,
    weights: str | Path | None,
    model: Any | None,
    overwrite: bool,
) -> None:
    """:func:`main`'s work, once its outputs are known free and its reference locked."""
    from .pose_eval import rotmat_to_quat

    rec = read_model(reference)
    db_path = find_reference_database(reference, reference_db)
    feat = features.reference_features(reference, conf["features"])
    db_names = registered_names(rec)
    if not db_names:
        raise LocalizationError(f"the reference model {reference} has no registered image")
    qdir, qnames, qlist = find_queries(Path(queries), query_images)

    output.parent.mkdir(parents=True, exist_ok=True)
    q_cache = output.with_name(output.stem + "-queries-" + REF_DESCRIPTORS)
    db_desc, q_desc = describe_both(
        conf["descriptors"],
        reference,
        reference_images,
        db_names,
        qdir,
        qnames,
        q_cache,
        weights=weights,
        model=model,
        overwrite=overwrite,
    )
    scores, idx = retrieve(q_desc, db_desc, int(conf["num"]))

    index = ReferenceIndex(rec, db_path)
    extractor = features.make_extractor(feat)
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    log: dict[str, Any] = {}
    try:
        for qi, name in enumerate(tqdm(qnames, desc="localize", unit="query")):
            retrieved = [db_names[j] for j in idx[qi]]
            xy, desc, (w, h) = features.extract_image(qdir / name, feat, extractor)
            qcam = camera_for_query(qdir / name, w, h, qlist.get(name), rec)
            res = localize_one(conf, xy, desc, qcam, retrieved, index)
            entry = {
                "retrieved": retrieved,
                "scores": [round(float(s), 5) for s in scores[qi]],
                "intrinsics": qcam.source,
                "keypoints": len(xy),
                **{k: v for k, v in res.items() if k != "cam_from_world"},
                "fallback": False,
            }
            logger.info(
                "%s: intrinsics from %s, %s inliers, %s",
                name,
                qcam.source,
                entry.get("inliers", 0),
                "ok" if res["success"] else "failed",
            )
            pose = res.get("cam_from_world")
            if pose is None and conf["fallback"] == "top1":
                pose = index.by_name[retrieved[0]].cam_from_world()
                entry["fallback"] = True
            if pose is not None:
                R = np.asarray(pose.rotation.matrix())
                poses[name] = (rotmat_to_quat(R), np.asarray(pose.translation, np.float64))
            log[name] = entry
    finally:
        index.close()

    failed = sorted(n for n, e in log.items() if not e["success"])
    summary = {
        "queries": len(qnames),
        "localized": len(qnames) - len(failed),
        "failed": failed,
        "fallback": conf["fallback"],
        "reference": str(reference),
        "conf_key": fingerprint(conf),
        "poses": output.name,
    }
    write_outputs(output, poses, {"summary": summary, "queries": log})
    logger.info(
        "localized %d of %d queries; poses in %s", summary["localized"], len(qnames), output
    )
    if failed:
        logger.warning("not localized: %s", ", ".join(failed[:10]))


def log_path(output: Path) -> Path:
    """``poses.txt`` -> ``poses_log.json``."""
    return output.with_name(output.stem + "_log.json")
