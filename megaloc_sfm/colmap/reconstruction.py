"""Mapping with pycolmap (incremental or global) and the statistics of the result."""

from __future__ import annotations

import logging
import shutil
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap

from ..errors import UserError
from .options import mapper_options

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "mapper": "incremental",  # incremental | global
    "num_threads": -1,
    "seed": 0,  # pycolmap random seed (-1: random)
    "incremental": {},  # any pycolmap.IncrementalPipelineOptions key
    "global": {},  # any pycolmap.GlobalPipelineOptions key
    # map again (the next seed) when the largest model holds under half the images, as
    # many times at most, keeping the run whose largest model holds the most (pycolmap's
    # multi-threaded mapper, seeded, still varies: 2 of 10 bundled photos in 2 of ~15 runs)
    "retries": 1,
}


class MappingError(UserError):
    """Mapping that produced no model, or too few registered images."""


def run_mapping(
    conf: Mapping[str, Any],
    database: Path,
    image_dir: Path,
    work_dir: Path,
    input_path: Path | None = None,
    fix_existing: bool = False,
) -> dict[int, pycolmap.Reconstruction]:
    """Run the mapper on ``database``; pycolmap writes its models under ``work_dir``.

    ``input_path``: a model (of images in ``database``) that the incremental mapper
    continues, registering the database's other images; ``fix_existing`` keeps the poses
    of its images as they are.
    """
    mapper = conf["mapper"]
    opts = mapper_options(mapper, conf["num_threads"], conf.get(mapper), conf["seed"])
    if input_path is not None:
        if not isinstance(opts, pycolmap.IncrementalPipelineOptions):
            raise ValueError("only the incremental mapper continues a model (input_path)")
        opts.fix_existing_frames = bool(fix_existing)
    if conf["seed"] >= 0:
        pycolmap.set_random_seed(int(conf["seed"]))
    work_dir.mkdir(parents=True, exist_ok=True)
    logger.info("%s mapping of %s", mapper, database)
    if isinstance(opts, pycolmap.IncrementalPipelineOptions):  # mapper == "incremental"
        models = pycolmap.incremental_mapping(
            database, image_dir, work_dir, opts, input_path=str(input_path or "")
        )
    else:
        models = pycolmap.global_mapping(database, image_dir, work_dir, opts)
    return dict(models)


def largest(models: Mapping[int, pycolmap.Reconstruction]) -> int:
    """The registered images of the largest of ``models`` (0 for none)."""
    return max((int(m.num_reg_images()) for m in models.values()), default=0)


def map_with_retries(
    conf: Mapping[str, Any], database: Path, image_dir: Path, work_dir: Path, num_images: int
) -> tuple[dict[int, pycolmap.Reconstruction], int]:
    """``(models, attempts)``: :func:`run_mapping`, run again up to ``conf["retries"]``
    times (the next seed each time) while its largest model holds under half of the
    ``num_images``; the run whose largest model holds the most is kept (the first of
    equals)."""
    best = run_mapping(conf, database, image_dir, work_dir)
    attempts = 1
    seed, retries = int(conf["seed"]), int(conf.get("retries", 0))
    while 2 * largest(best) < num_images and attempts <= retries:
        logger.warning(
            "mapping registered %d of %d images: mapping again (%d of %d)",
            largest(best),
            num_images,
            attempts,
            retries,
        )
        shutil.rmtree(work_dir, ignore_errors=True)
        again = {**conf, "seed": seed + attempts if seed >= 0 else seed}
        models = run_mapping(again, database, image_dir, work_dir)
        attempts += 1
        if largest(models) > largest(best):
            best = models
    return best, attempts


def save_models(models: Mapping[int, pycolmap.Reconstruction], sfm_dir: Path) -> list[int]:
    """Write the largest model in ``sfm_dir`` and the others in ``sfm_dir/models/N``.

    Returns the registered-image counts in the order written (largest first).
    Previous model files in ``sfm_dir`` are replaced.
    """
    ordered = sorted(models.values(), key=lambda r: r.num_reg_images(), reverse=True)
    sfm_dir.mkdir(parents=True, exist_ok=True)
    for stale in ("cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"):
        (sfm_dir / stale).unlink(missing_ok=True)
    if (sfm_dir / "models").exists():
        shutil.rmtree(sfm_dir / "models")
    counts = []
    for i, rec in enumerate(ordered):
        out = sfm_dir if i == 0 else sfm_dir / "models" / str(i)
        out.mkdir(parents=True, exist_ok=True)
        rec.write_binary(str(out))
        counts.append(rec.num_reg_images())
    return counts


def model_stats(rec: pycolmap.Reconstruction, num_images: int | None = None) -> dict[str, Any]:
    """Registered images, points, mean track length and mean reprojection error (px)."""
    stats: dict[str, Any] = {
        "registered": int(rec.num_reg_images()),
        "points": int(rec.num_points3D()),
        "observations": int(rec.compute_num_observations()),
        "mean_track_length": float(rec.compute_mean_track_length()),
        "mean_reprojection_error": float(rec.compute_mean_reprojection_error()),
        "cameras": int(rec.num_cameras()),
    }
    if num_images is not None:
        stats["total"] = int(num_images)
    return stats


def registered_names(rec: pycolmap.Reconstruction) -> list[str]:
    return sorted(im.name for im in rec.images.values() if im.has_pose)


def camera_centers(rec: pycolmap.Reconstruction) -> dict[str, np.ndarray]:
    """World position ``[3]`` of each registered image, by name."""
    return {
        im.name: np.asarray(im.projection_center(), np.float64)
        for im in rec.images.values()
        if im.has_pose
    }


def read_model(path: Path) -> pycolmap.Reconstruction:
    """Read a COLMAP model folder (binary or text), with an error that names it."""
    path = Path(path)
    if not any((path / f).is_file() for f in ("images.bin", "images.txt")):
        raise UserError(f"no COLMAP model in {path} (expected images.bin, cameras.bin, ...)")
    try:
        return pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises plain RuntimeError/ValueError
        raise UserError(f"cannot read the COLMAP model in {path}: {err}") from err
