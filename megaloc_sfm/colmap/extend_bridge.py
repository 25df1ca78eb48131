"""megaloc-extend's bridge: the new photos that the continued mapping left out, posed
through a small model of their own, then refined against the continued model.

The incremental mapper registers a photo from the 3D points of the model it sees. A photo
past the edge of the reference's map sees few of them (the first frame past the end of
the bundled Lund walk sees 19, under pycolmap's 30): what it shares with the map's last
photos was never triangulated, since only one of them saw it. The bridge:

1. takes the registered images within two hops of verified pairs of those photos (their
   neighbourhood);
2. maps the photos and their neighbourhood from scratch with pycolmap's global mapper;
3. moves that small model into the continued model's frame: the rotation that agrees best
   with the neighbourhood's camera orientations, then the scale and shift that put their
   centres nearest to where they are (least squares; :func:`similarity_from_poses`). It
   is not used when it is mirrored, or when its neighbourhood's cameras then lie over
   :data:`MAX_SHIFT` of their spread or :data:`MAX_TURN` degrees from the continued
   model's (:func:`disagreement`);
4. adds the photos with those poses to the continued model, then refines them in three
   rounds of triangulation (pycolmap's point triangulator, which moves no pose), bundle
   adjustment of their poses, their own cameras and the points (every other pose and
   camera held as it is), and the mapper's filter of the points;
5. keeps a photo when at least ``abs_pose_min_num_inliers`` of its keypoints see a 3D
   point, what the mapper asks of the photos it registers; when some do not, the others
   are bridged again without them.
"""

from __future__ import annotations

import logging
import shutil
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import pycolmap

from .checks import read_only_database
from .options import mapper_options

logger = logging.getLogger(__name__)

HOPS = 2  # how far (verified pairs) the neighbourhood reaches
ROUNDS = 3  # of triangulation, bundle adjustment and filtering
MAX_SHIFT = 0.25  # the small model is used when its cameras agree with the continued
MAX_TURN = 10.0  # model's within 25% of their spread and 10 degrees


class _Files(NamedTuple):
    """Where the bridge reads and writes."""

    database: Path  # the extension's database
    images: Path
    work: Path  # a scratch folder


def neighbourhood(
    pairs: Iterable[tuple[int, int]], todo: Iterable[int], registered: Iterable[int], hops: int
) -> set[int]:
    """The ``registered`` images within ``hops`` steps of ``pairs`` (edges between image
    ids) of the images ``todo``, each step through any image."""
    edges: dict[int, set[int]] = {}
    for a, b in pairs:
        edges.setdefault(a, set()).add(b)
        edges.setdefault(b, set()).add(a)
    start = set(todo)
    seen, front = set(start), set(start)
    for _ in range(hops):
        front = {n for i in front for n in edges.get(i, ())} - seen
        seen |= front
    return (seen - start) & set(registered)


def similarity_from_poses(
    src_rot: np.ndarray, src_centres: np.ndarray, tgt_rot: np.ndarray, tgt_centres: np.ndarray
) -> tuple[float, np.ndarray, np.ndarray]:
    """``(scale, rotation [3, 3], translation [3])`` that take world points of a source
    model to a target's, from N >= 2 cameras both hold: ``src_rot``, ``tgt_rot``
    ``[N, 3, 3]`` their cam-from-world rotations, ``src_centres``, ``tgt_centres``
    ``[N, 3]`` their centres.

    The rotation is the one nearest (chordal) to every camera's ``tgt_rot.T @ src_rot``;
    scale and shift are then the least-squares fit of the centres. Unlike a fit of the
    centres alone, it holds for cameras along a line (a walk).
    """
    acc = np.einsum("nji,njk->ik", tgt_rot, src_rot)  # sum of tgt_rot.T @ src_rot
    u, _, vt = np.linalg.svd(acc)
    rot = u @ np.diag([1.0, 1.0, np.linalg.det(u @ vt)]) @ vt
    a = src_centres @ rot.T
    ac, bc = a - a.mean(0), tgt_centres - tgt_centres.mean(0)
    denom = float((ac * ac).sum())
    if denom <= 0.0:
        raise ValueError("the cameras share one centre: no scale")
    scale = float((ac * bc).sum()) / denom
    return scale, rot, tgt_centres.mean(0) - scale * a.mean(0)


def disagreement(
    scale: float,
    rot: np.ndarray,
    shift: np.ndarray,
    src_rot: np.ndarray,
    src_centres: np.ndarray,
    tgt_rot: np.ndarray,
    tgt_centres: np.ndarray,
) -> tuple[float, float]:
    """How far the cameras of a source model, moved by the similarity ``(scale, rot,
    shift)``, lie from the target's (shapes as :func:`similarity_from_poses`'s): the
    largest distance of their centres as a share of the target centres' spread (RMS
    distance to their mean), and the largest angle between their orientations (deg)."""
    moved = scale * src_centres @ rot.T + shift
    spread = float(np.sqrt(((tgt_centres - tgt_centres.mean(0)) ** 2).sum(1).mean()))
    far = float(np.linalg.norm(moved - tgt_centres, axis=1).max()) / max(spread, 1e-12)
    turned = np.einsum("nij,kj->nik", src_rot, rot)  # the moved cameras' rotations
    rel = np.einsum("nji,njk->nik", tgt_rot, turned)
    cos = (np.trace(rel, axis1=1, axis2=2) - 1.0) / 2.0
    return far, float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))).max())


def verified_pairs(database: Path, min_matches: int) -> list[tuple[int, int]]:
    """The image-id pairs of ``database`` with at least ``min_matches`` verified matches."""
    with read_only_database(database) as con:
        rows = con.execute(
            "SELECT pair_id FROM two_view_geometries WHERE rows >= ?", (max(1, min_matches),)
        ).fetchall()
    pairs = [pycolmap.pair_id_to_image_pair(int(p)) for (p,) in rows]
    return [(int(a), int(b)) for a, b in pairs]


def bridge(
    rec: pycolmap.Reconstruction,
    mapping: Mapping[str, Any],
    database: Path,
    images: Path,
    work: Path,
    todo: Sequence[str],
) -> tuple[pycolmap.Reconstruction, list[str]]:
    """``(the model with the photos bridged, their names)``: the photos ``todo`` that
    ``rec`` (a continued model of ``database``'s images) lacks, added where they can be
    (see the module's docstring); ``mapping`` the mapping settings, ``work`` a scratch
    folder (removed)."""
    inc = mapper_options(
        "incremental", mapping["num_threads"], mapping.get("incremental"), mapping["seed"]
    )
    assert isinstance(inc, pycolmap.IncrementalPipelineOptions)
    with read_only_database(database) as con:
        ids = {str(n): int(i) for n, i in con.execute("SELECT name, image_id FROM images")}
    registered = {i for i, im in rec.images.items() if im.has_pose}
    wanted = sorted({ids[n] for n in todo if n in ids} - registered)
    near = neighbourhood(verified_pairs(database, inc.min_num_matches), wanted, registered, HOPS)
    if not wanted or len(near) < 2:
        return rec, []
    try:
        files = _Files(database, images, work)
        return _bridged(
            rec,
            mapping,
            inc,
            files,
            wanted,
            sorted(n for n, i in ids.items() if i in near or i in wanted),
            near,
        )
    except (RuntimeError, ValueError) as err:  # pycolmap's: the photos stay out, as they were
        logger.warning("the bridge failed (%s): %d photo(s) stay out", err, len(wanted))
        return rec, []
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _bridged(
    rec: pycolmap.Reconstruction,
    mapping: Mapping[str, Any],
    inc: pycolmap.IncrementalPipelineOptions,
    files: _Files,
    wanted: Sequence[int],
    names: list[str],
    near: set[int],
) -> tuple[pycolmap.Reconstruction, list[str]]:
    """:func:`bridge` once its photos ``wanted`` and their neighbourhood ``near`` are
    known (``names``: of both)."""
    sub = _sub_model(mapping, files, names, set(wanted), near)
    if sub is None:
        return rec, []
    got = [i for i in wanted if i in sub.images and sub.images[i].has_pose]
    got = [i for i in got if sub.images[i].frame_id == i and not rec.exists_frame(i)]
    need = int(inc.get_mapper().abs_pose_min_num_inliers)
    out = rec
    while got:  # until every photo added sees enough points
        added = _added(rec, sub, got, inc, files)
        if added is None:
            return rec, []
        kept = [i for i in got if added.images[i].num_points3D >= need]
        out = added if kept == got else rec
        if kept == got:
            break
        logger.info("bridge: %d photo(s) see under %d points, left out", len(got) - len(kept), need)
        got = kept
    done = sorted(out.images[i].name for i in got)
    if done:
        logger.info("bridged %d photo(s) the mapper left out: %s", len(done), ", ".join(done[:5]))
    return out, done


def _sub_model(
    mapping: Mapping[str, Any], files: _Files, names: list[str], wanted: set[int], near: set[int]
) -> pycolmap.Reconstruction | None:
    """The global mapper's model of the images ``names`` (``wanted`` and ``near``) that
    holds the most of ``wanted`` (with two of ``near`` at least), or None."""
    from .reconstruction import run_mapping

    conf = {**mapping, "mapper": "global"}
    conf["global"] = {**(mapping.get("global") or {}), "image_names": names}
    models = run_mapping(conf, files.database, files.images, files.work / "sub")
    best, score = None, 0
    for model in models.values():
        posed = {i for i, im in model.images.items() if im.has_pose}
        if len(posed & near) >= 2 and len(posed & wanted) > score:
            best, score = model, len(posed & wanted)
    return best


def _added(
    rec: pycolmap.Reconstruction,
    sub: pycolmap.Reconstruction,
    got: Sequence[int],
    inc: pycolmap.IncrementalPipelineOptions,
    files: _Files,
) -> pycolmap.Reconstruction | None:
    """A copy of ``rec`` with the images ``got`` of ``sub`` added, moved into its frame,
    and refined; None when ``sub``'s other images disagree with ``rec``'s (see
    :data:`MAX_SHIFT`, :data:`MAX_TURN`)."""
    common = [i for i, im in sub.images.items() if im.has_pose and i in rec.images]
    common = [i for i in common if rec.images[i].has_pose]
    poses = [
        (
            np.stack([m.images[i].cam_from_world().rotation.matrix() for i in common]),
            np.stack([m.images[i].projection_center() for i in common]),
        )
        for m in (sub, rec)
    ]
    scale, rot, shift = similarity_from_poses(*poses[0], *poses[1])
    moved_by, turned_by = disagreement(scale, rot, shift, *poses[0], *poses[1])
    if scale <= 0.0 or moved_by > MAX_SHIFT or turned_by > MAX_TURN:  # (<= 0: mirrored)
        logger.info(
            "bridge: the small model disagrees with the continued one (cameras %.1f%% of "
            "their spread and %.1f deg apart): not used",
            100 * moved_by,
            turned_by,
        )
        return None
    moved = pycolmap.Reconstruction(sub)
    moved.transform(pycolmap.Sim3d(scale, pycolmap.Rotation3d(rot), shift))
    out = pycolmap.Reconstruction(rec)
    held = {im.camera_id for im in rec.images.values() if im.has_pose}
    for i in got:
        im = moved.images[i]
        if not out.exists_camera(im.camera_id):
            out.add_camera_with_trivial_rig(moved.cameras[im.camera_id])
        keypoints = np.array([p.xy for p in im.points2D], dtype=np.float64).reshape(-1, 2)
        image = pycolmap.Image(
            name=im.name, keypoints=keypoints, camera_id=im.camera_id, image_id=i
        )
        out.add_image_with_trivial_frame(image, im.cam_from_world())
    mapper = inc.get_mapper()
    work = files.work / "triangulated"
    work.mkdir(parents=True, exist_ok=True)
    for _ in range(ROUNDS):
        out = pycolmap.triangulate_points(
            out, files.database, files.images, work, clear_points=False, options=inc
        )
        config = pycolmap.BundleAdjustmentConfig()
        for im in out.images.values():
            if im.has_pose:
                config.add_image(im.image_id)
                if im.image_id not in got:
                    config.set_constant_rig_from_world_pose(im.frame_id)
        for camera in held:
            config.set_constant_cam_intrinsics(camera)
        options = inc.get_global_bundle_adjustment()
        options.print_summary = False
        pycolmap.create_default_bundle_adjuster(options, config, out).solve()
        pycolmap.ObservationManager(out).filter_all_points3D(
            mapper.filter_max_reproj_error, mapper.filter_min_tri_angle
        )
    return out
