"""The mapping stage on pycolmap.synthesize_dataset: no images, known ground truth."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import PYCOLMAP_THREADS

from megaloc_sfm.colmap import reconstruction
from megaloc_sfm.colmap.pose_eval import (
    camera_center,
    rotation_error_deg,
    rotmat_to_quat,
    transform_pose,
)
from megaloc_sfm.config import merge_conf


def synthetic(path: Path, frames: int, points: int = 200) -> pycolmap.Reconstruction:
    """A database of exhaustive, exact matches between ``frames`` views of ``points`` points."""
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 1, 1, frames
    opts.num_points3D = points
    pycolmap.set_random_seed(0)
    with pycolmap.Database.open(path) as db:
        return pycolmap.synthesize_dataset(opts, db)


def pose_of(image: pycolmap.Image) -> tuple[np.ndarray, np.ndarray]:
    cam = image.cam_from_world()
    return rotmat_to_quat(np.asarray(cam.rotation.matrix())), np.asarray(cam.translation)


@pytest.mark.parametrize("mapper", ["incremental", "global"])
def test_mapping_recovers_synthetic_scene(tmp_path: Path, mapper: str) -> None:
    gt = synthetic(tmp_path / "database.db", frames=8)
    conf = merge_conf(
        reconstruction.default_conf, {"mapper": mapper, "num_threads": int(PYCOLMAP_THREADS)}
    )
    models = reconstruction.run_mapping(conf, tmp_path / "database.db", tmp_path, tmp_path / "w")
    assert len(models) >= 1
    counts = reconstruction.save_models(models, tmp_path / "sfm")
    assert counts[0] == 8
    rec = reconstruction.read_model(tmp_path / "sfm")
    stats = reconstruction.model_stats(rec, 8)
    assert stats["registered"] == stats["total"] == 8
    assert stats["points"] > 150 and stats["mean_track_length"] > 5
    assert stats["mean_reprojection_error"] < 0.5
    # the model equals the ground truth up to a similarity
    centres = reconstruction.camera_centers(gt)
    spread = np.ptp(np.stack(list(centres.values())), axis=0).max()
    sim = pycolmap.align_reconstructions_via_proj_centers(rec, gt, 0.01 * spread)
    assert sim is not None
    R, t = np.asarray(sim.rotation.matrix()), np.asarray(sim.translation)
    gt_by_name = {im.name: im for im in gt.images.values()}
    for image in rec.images.values():
        q, tr = transform_pose(pose_of(image), sim.scale, R, t)
        q_gt, _t_gt = pose_of(gt_by_name[image.name])
        assert rotation_error_deg(q, q_gt) < 0.1
        centre = np.asarray(gt_by_name[image.name].projection_center())
        assert np.linalg.norm(camera_center(q, tr) - centre) < 1e-3 * spread


def test_save_models_largest_first(tmp_path: Path) -> None:
    small = synthetic(tmp_path / "a.db", frames=3, points=50)
    large = synthetic(tmp_path / "b.db", frames=6, points=50)
    sfm = tmp_path / "sfm"
    (sfm / "models" / "7").mkdir(parents=True)  # stale model of an earlier run
    counts = reconstruction.save_models({0: small, 1: large}, sfm)
    assert counts == [6, 3]
    assert reconstruction.read_model(sfm).num_reg_images() == 6
    assert reconstruction.read_model(sfm / "models" / "1").num_reg_images() == 3
    assert not (sfm / "models" / "7").exists()


def test_read_model_errors_name_the_folder(tmp_path: Path) -> None:
    from megaloc_sfm.errors import UserError

    with pytest.raises(UserError, match=str(tmp_path)):
        reconstruction.read_model(tmp_path)


def test_mapping_runs_again_when_the_largest_model_holds_under_half(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """pycolmap's seeded multi-threaded mapper still varies from run to run: a run whose
    largest model holds under half the images is followed by one with the next seed (the
    first run here is held to 2 of the 8 views, too few for a model)."""
    gt = synthetic(tmp_path / "database.db", frames=8)
    two = sorted(im.name for im in gt.images.values())[:2]
    conf = merge_conf(reconstruction.default_conf, {"num_threads": int(PYCOLMAP_THREADS)})
    real = reconstruction.run_mapping
    seeds: list[int] = []

    def first_short(c, *args, **kwargs):  # type: ignore[no-untyped-def]
        seeds.append(c["seed"])
        held = {**c, "incremental": {"image_names": two}} if len(seeds) == 1 else c
        return real(held, *args, **kwargs)

    monkeypatch.setattr(reconstruction, "run_mapping", first_short)
    db, work = tmp_path / "database.db", tmp_path / "w"
    models, attempts = reconstruction.map_with_retries(conf, db, tmp_path, work, 8)
    assert (attempts, seeds, reconstruction.largest(models)) == (2, [0, 1], 8)
    seeds.clear()
    models, attempts = reconstruction.map_with_retries(
        {**conf, "retries": 0}, db, tmp_path, work, 8
    )
    assert (attempts, reconstruction.largest(models)) == (1, 0)  # (2 views: no model)
    monkeypatch.undo()
    models, attempts = reconstruction.map_with_retries(conf, db, tmp_path, work, 8)
    assert (attempts, reconstruction.largest(models)) == (1, 8)  # no retry needed
