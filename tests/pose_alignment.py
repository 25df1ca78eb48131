"""Poses of two COLMAP models of the same photos compared: the models aligned by pycolmap,
the errors as shares of the camera spread (the Sacre Coeur localization and extension tests)."""

from __future__ import annotations

from collections.abc import Collection, Iterable

import numpy as np
import pycolmap

from megaloc_sfm.colmap import pose_eval, reconstruction


def spread(centres: np.ndarray) -> float:
    """RMS distance of camera centres ``[N, 3]`` to their mean."""
    return float(np.sqrt(((centres - centres.mean(0)) ** 2).sum(1).mean()))


def model_poses(rec: pycolmap.Reconstruction, names: Iterable[str]) -> dict[str, pose_eval.Pose]:
    """``{name: (quaternion wxyz, translation)}`` (world to camera) of ``names`` in ``rec``."""
    by_name = {im.name: im for im in rec.images.values()}
    out = {}
    for n in names:
        cam = by_name[n].cam_from_world()
        out[n] = (
            pose_eval.rotmat_to_quat(np.asarray(cam.rotation.matrix())),
            np.asarray(cam.translation),
        )
    return out


def aligned_errors(
    model: pycolmap.Reconstruction,
    full: pycolmap.Reconstruction,
    poses: dict[str, pose_eval.Pose],
    queries: Collection[str],
) -> list[tuple[str, tuple[float, float]]]:
    """``(name, (centre error / spread, rotation error in deg))`` of ``poses`` (in
    ``model``'s frame) against ``full``'s poses of ``queries``, the two models aligned by
    pycolmap (the spread: of the cameras of ``model`` but the queries)."""
    names = [n for n in reconstruction.registered_names(model) if n not in queries]
    full_centres = reconstruction.camera_centers(full)
    scale = spread(np.stack([full_centres[n] for n in names]))
    # same ids for the same names (else pycolmap's alignment aborts the process)
    full_ids = {im.name: im.image_id for im in full.images.values()}
    assert all(full_ids[im.name] == i for i, im in model.images.items())
    sim = pycolmap.align_reconstructions_via_reprojections(model, full, 0.3, 8.0)
    how = "reprojections"
    if sim is None:  # too few images agree to 8 px: the camera centres alone
        sim = pycolmap.align_reconstructions_via_proj_centers(model, full, 0.05 * scale)
        how = "camera centres"
    assert sim is not None
    print(f"models aligned through {how}")
    R, t = np.asarray(sim.rotation.matrix()), np.asarray(sim.translation)
    gt = model_poses(full, queries)
    out = []
    for n, p in poses.items():
        dt, dr = pose_eval.pose_error(pose_eval.transform_pose(p, sim.scale, R, t), gt[n])
        out.append((n, (dt / scale, dr)))
    return out
