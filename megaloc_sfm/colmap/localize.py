"""megaloc-localize: poses of query images in a pycolmap reference model.

Per query: the top ``num`` registered reference images by MegaLoc, SIFT on the
query, matches to the reference keypoints (COLMAP database), 2D-3D through the
reference tracks, then pycolmap's LO-RANSAC absolute pose and its refinement.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch

from ..config import ConfigError, merge_conf
from ..errors import UserError
from ..progress import Progress
from . import features
from .checks import boolean, connect_read_only, groups, integer, number, writable_file
from .folder_lock import reading_outputs
from .localize_descriptors import REF_DESCRIPTORS, describe_both
from .localize_outputs import (
    LocalizationError,
    OutputExistsError,
    check_free,
    check_outputs_free,
    check_reference_database,
    eval_path,
    find_reference_database,
    log_path,
    write_outputs,
)
from .matching import match_sift
from .queries import QueryCamera, camera_for_query, find_queries
from .reconstruction import read_model, registered_names
from .retrieval_stages import check_retrieval_conf
from .runner import PycolmapStderr
from .sfm_conf import check_features
from .state import fingerprint

__all__ = [
    "LocalizationError",
    "OutputExistsError",
    "check_conf",
    "check_free",
    "check_outputs_free",
    "check_reference_database",
    "eval_path",
    "find_reference_database",
    "log_path",
    "main",
    "refuse_sfm_only",
    "write_outputs",
]

logger = logging.getLogger(__name__)

# megaloc-sfm's database-camera settings: no query camera comes from them (see refuse_sfm_only)
SFM_ONLY_FEATURES = ("camera_model", "camera_mode", "reader")

default_conf: dict[str, Any] = {
    "num": 10,  # retrieved reference images per query
    "descriptors": {"preset": "megaloc", "conf": {}},
    # SIFT; max_image_size None: the reference megaloc-sfm run's setting (its config.yaml)
    "features": {
        **{k: v for k, v in features.default_conf.items() if k not in SFM_ONLY_FEATURES},
        "max_image_size": None,
    },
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


def refuse_sfm_only(conf: Mapping[str, Any] | None, source: str = "") -> None:
    """Refuse megaloc-sfm's camera settings (``features.camera_model``, ``camera_mode``,
    ``reader``) in a user's ``conf`` in one line, ``source`` (`` in FILE``) naming where."""
    feats = (conf or {}).get("features")
    if not isinstance(feats, Mapping):
        return
    for key in SFM_ONLY_FEATURES:
        if key in feats:
            raise ConfigError(
                f"option 'features.{key}'{source} is megaloc-sfm's and megaloc-localize does "
                "not take it: query intrinsics come from an hloc query list with intrinsics "
                "(--queries 'name MODEL W H params...'), else from EXIF (SIMPLE_RADIAL), a "
                "reference camera of the same size or 1.2 x the long side; remove it"
            )


def check_conf(conf: Mapping[str, Any], devices: bool = True) -> None:
    """Every value checked before any work (ConfigError naming the option).

    ``devices``: also refuse a descriptor device this machine lacks (no model given).
    """
    refuse_sfm_only(conf)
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


def retrieve(q: np.ndarray, db: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Top-``k`` database rows by inner product: ``(scores [Nq, k], indices [Nq, k])``."""
    from ..retrieval import topk

    scores, idx = topk(torch.from_numpy(q), torch.from_numpy(db), k)
    return scores.numpy(), idx.numpy()


class ReferenceIndex:
    """Reference keypoints, descriptors and their 3D points, loaded per image on demand."""

    def __init__(self, rec: pycolmap.Reconstruction, database: Path) -> None:
        self.rec = rec
        self.db = connect_read_only(database)  # pycolmap's Database.open writes to the file
        self.by_name = {im.name: im for im in rec.images.values() if im.has_pose}
        self._cache: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    def get(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """``(descriptors uint8 [N, 128], point3D id per keypoint int64 [N], -1 for none)``."""
        if name in self._cache:
            return self._cache[name]
        image = self.by_name[name]
        row = self.db.execute(
            "SELECT d.rows, d.cols, d.data FROM images AS i JOIN descriptors AS d "
            "ON i.image_id = d.image_id WHERE i.name = ?",
            (name,),
        ).fetchone()
        if row is None:
            raise LocalizationError(f"reference image {name} is not in the reference database")
        rows, cols, data = row
        desc = np.frombuffer(data or b"", np.uint8).reshape(int(rows), int(cols) or 128)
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
        why = f"{inliers} inliers < min_inliers {conf['min_inliers']}"
        return {**out, "success": False, "reason": why}
    return {**out, "success": True, "cam_from_world": result["cam_from_world"]}


def _query(
    conf: Mapping[str, Any],
    query: tuple[Path, str],
    listed: Any,
    rec: pycolmap.Reconstruction,
    index: ReferenceIndex,
    sift: tuple[Mapping[str, Any], Any],
    retrieved: Sequence[str],
) -> tuple[dict[str, Any], Any]:
    """``(log entry, cam_from_world or None)`` of the query ``query`` (folder, name), SIFT by
    ``sift`` (settings, extractor). A query pycolmap cannot read fails, its reason logged:
    the others go on."""
    path, name = query[0] / query[1], query[1]
    try:
        xy, desc, (w, h) = features.extract_image(path, sift[0], sift[1])
    except Exception as err:  # FeatureError, or pycolmap's own: this query alone fails
        reason = f"SIFT could not run: {err}"
        logger.warning("%s: failed, %s", name, reason)
        return {"intrinsics": None, "keypoints": 0, "success": False, "inliers": 0,
                "reason": reason}, None  # fmt: skip
    qcam = camera_for_query(path, w, h, listed, rec)
    res = localize_one(conf, xy, desc, qcam, retrieved, index)
    logger.info("%s: intrinsics from %s, %s inliers, %s", name, qcam.source, res.get("inliers", 0),
                "ok" if res["success"] else f"failed: {res['reason']}")  # fmt: skip
    kept = {k: v for k, v in res.items() if k != "cam_from_world"}
    return {"intrinsics": qcam.source, "keypoints": len(xy), **kept}, res.get("cam_from_world")


def _not_described(name: str, why: str) -> dict[str, Any]:
    """The log entry of a query MegaLoc could not describe: no retrieval, so no pose (not
    even ``fallback top1``'s)."""
    reason = f"MegaLoc could not describe it: {why}"
    logger.warning("%s: failed, %s", name, reason)
    return {"retrieved": [], "scores": [], "intrinsics": None, "keypoints": 0,
            "success": False, "inliers": 0, "reason": reason, "fallback": False}  # fmt: skip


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
    verbose: bool = False,
) -> Path:
    """Localize ``queries`` (a folder, or an hloc query list) in ``reference``; returns ``output``.

    Writes ``output`` (``name qw qx qy qz tx ty tz``, world to camera, localized
    queries only) and ``<output stem>_log.json`` (every query: retrieved names,
    inliers, success, intrinsics source), and removes the ``<output
    stem>_eval.json`` of the poses it replaces. Either existing is refused
    (before any work) unless ``overwrite``, but for the log or evaluation of
    this command that a run cut short left without its poses (see
    :func:`write_outputs`). While it reads a megaloc-sfm
    outputs folder (the model's, or the database's), that folder's lock is held
    shared: a megaloc-sfm rebuilding it refuses this run, and is refused by it.

    A query that MegaLoc cannot describe or SIFT cannot run on (a damaged or unreadable
    file) fails alone, its reason in the log; the others go on. Returns normally however
    many queries were localized (the log's ``summary`` counts them). pycolmap prints only its
    errors on stderr unless ``verbose`` (every message); its ``alsologtostderr`` is put back.
    """
    refuse_sfm_only(conf)  # before the merge: a clearer line than "unknown option"
    conf = merge_conf(default_conf, conf)
    reference, output = Path(reference), Path(output)
    with PycolmapStderr(verbose):  # pycolmap's option checks log too
        check_conf(conf, devices=model is None)
        writable_file(output, "--output")
        if not overwrite:
            check_outputs_free(output)
        folders = [reference, reference.parent]
        folders += [Path(reference_db).parent] if reference_db else []
        with reading_outputs(folders):
            _localize(conf, reference, reference_images, queries, output,
                      query_images=query_images, reference_db=reference_db, weights=weights,
                      model=model, overwrite=overwrite)  # fmt: skip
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
    check_reference_database(db_path, db_names)  # before any work: a wrong file stays as it is
    qdir, qnames, qlist = find_queries(Path(queries), query_images)

    output.parent.mkdir(parents=True, exist_ok=True)
    q_cache = output.with_name(output.stem + "-queries-" + REF_DESCRIPTORS)
    not_described: dict[str, str] = {}  # queries MegaLoc could not describe -> why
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
        query_failures=not_described,
    )
    row = {n: i for i, n in enumerate(n for n in qnames if n not in not_described)}
    scores, idx = retrieve(q_desc, db_desc, int(conf["num"]))  # a row per described query

    index = ReferenceIndex(rec, db_path)
    extractor = features.make_extractor(feat)
    poses: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    log: dict[str, Any] = {}
    try:
        with Progress(len(qnames), "localize", "query", log=logger) as bar:  # logs above it
            for name in qnames:
                if name in not_described:
                    log[name] = _not_described(name, not_described[name])
                    bar.update()
                    continue
                qi = row[name]
                retrieved = [db_names[j] for j in idx[qi]]
                res, pose = _query(conf, (qdir, name), qlist.get(name), rec, index,
                                   (feat, extractor), retrieved)  # fmt: skip
                scores_i = [round(float(s), 5) for s in scores[qi]]
                entry = {"retrieved": retrieved, "scores": scores_i, **res, "fallback": False}
                if pose is None and conf["fallback"] == "top1":
                    pose = index.by_name[retrieved[0]].cam_from_world()
                    entry["fallback"] = True
                if pose is not None:
                    R = np.asarray(pose.rotation.matrix())
                    poses[name] = (rotmat_to_quat(R), np.asarray(pose.translation, np.float64))
                log[name] = entry
                bar.update()
    finally:
        index.close()

    failed = sorted(n for n, e in log.items() if not e["success"])
    summary = {
        "queries": len(qnames),
        "localized": len(qnames) - len(failed),
        "failed": failed,
        "fallback": conf["fallback"],
        "fallback_poses": sorted(n for n, e in log.items() if e["fallback"]),  # failed, posed
        "reference": str(reference),
        "conf_key": fingerprint(conf),
        "poses": output.name,
    }
    write_outputs(output, poses, {"summary": summary, "queries": log})
    logger.info(
        "localized %d of %d queries (%d fallback poses); poses in %s",
        summary["localized"],
        len(qnames),
        len(summary["fallback_poses"]),
        output,
    )
    if failed:
        logger.warning("not localized: %s", ", ".join(failed[:10]))
