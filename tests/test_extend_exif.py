"""megaloc-extend in camera mode exif: a walk's photos share one camera, whose focal length
holds the scale of what is added past its end (the bundled Lund walk: one phone)."""

from __future__ import annotations

import json
import logging
from pathlib import Path
from types import SimpleNamespace

import pytest
from conftest import DATA, PYCOLMAP_THREADS, copy_images, resaved_copy
from pose_alignment import aligned_errors, model_poses

from megaloc_sfm.cli import extend as extend_cli
from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import reconstruction
from megaloc_sfm.colmap.extend_cameras import CameraPlan, camera_plan
from megaloc_sfm.colmap.extend_reference import read_reference


def test_a_walk_extended_in_camera_mode_exif_keeps_its_scale(
    tmp_path: Path, fill_rule_weights: Path
) -> None:
    """Lund frames 01-14 mapped in camera mode exif, 15-22 added past the end of the map.
    (In camera mode auto, a camera each, the same extension registers 1 of 8, or drifts
    to twice the walk's steps when pushed: benchmarks/extend_walk.py.)"""
    frames = {f"{i:02d}.jpg": f"lund/images/{i:02d}.jpg" for i in range(1, 23)}
    images = copy_images(tmp_path / "lund", frames)
    added = [f"{i:02d}.jpg" for i in range(15, 23)]
    listed = tmp_path / "reference.txt"
    listed.write_text("".join(f"{n}\n" for n in frames if n not in added))
    common = ["--images", str(images), "--num", "5", "--set", "pairs.sequential=3"]
    common += ["--weights", str(fill_rule_weights), "--mapper", "global", "--camera-mode"]
    common += ["exif", "--max-image-size", "800", "--threads", PYCOLMAP_THREADS]
    ref = tmp_path / "ref"
    assert sfm_cli.main([*common, "--outputs", str(ref), "--image-list", str(listed)]) == 0
    assert json.loads((ref / "summary.json").read_text())["cameras"] == 1
    plan = camera_plan(read_reference(ref), images, added)
    assert plan == CameraPlan("exif", {1: added}, [])

    out = tmp_path / "out"
    argv = ["--reference", str(ref), "--images", str(images), "--num", "5", "--sequential"]
    argv += ["3", "--weights", str(fill_rule_weights), "--threads", PYCOLMAP_THREADS]
    assert extend_cli.main([*argv, "--outputs", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == added and s["cameras"] == 1
    rec = reconstruction.read_model(out / "sfm")
    assert {im.camera_id for im in rec.images.values()} == {1}

    # against all 22 frames mapped from scratch in the same mode
    full_dir = tmp_path / "full"
    assert sfm_cli.main([*common, "--outputs", str(full_dir)]) == 0
    full = reconstruction.read_model(full_dir / "sfm")
    errors = aligned_errors(rec, full, model_poses(rec, added), added)
    assert all(dt < 0.05 and dr < 3.0 for _, (dt, dr) in errors), errors

    # a photo of the phone zoomed in gets a camera of its own
    resaved_copy(images / "22.jpg", images / "zoomed.jpg", focal=8.6)
    plan = camera_plan(read_reference(ref), images, [*added, "zoomed.jpg"])
    assert plan == CameraPlan("exif", {1: added}, ["zoomed.jpg"])
    assert plan.rest_mode == "exif"


def test_a_reference_with_a_camera_per_photo_of_one_exif_camera_is_warned_of(
    caplog: pytest.LogCaptureFixture,
) -> None:
    ref = SimpleNamespace(
        conf={"features": {"camera_mode": "auto"}}, names=[f"{i:02d}.jpg" for i in (1, 2, 3)]
    )
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.colmap.extend_cameras"):
        assert camera_plan(ref, DATA / "lund" / "images", ["04.jpg"]) is None  # type: ignore[arg-type]
    assert "3 of its photos come from one EXIF camera" in caplog.text
    assert "--camera-mode exif" in caplog.text
    caplog.clear()
    sacre = sorted(p.name for p in (DATA / "sacre_coeur").glob("*.jpg"))
    assert len(sacre) == 10
    ref.names = sacre[:5]  # no EXIF: nothing to share
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.colmap.extend_cameras"):
        camera_plan(ref, DATA / "sacre_coeur", sacre[5:])  # type: ignore[arg-type]
    assert caplog.text == ""
