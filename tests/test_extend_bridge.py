"""megaloc-extend's bridge: photos past the edge of a map, posed through a small model of
their own (the maths alone, then the end of the bundled Lund walk)."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import PYCOLMAP_THREADS, copy_images
from pose_alignment import aligned_errors, model_poses

from megaloc_sfm.cli import extend as extend_cli
from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import extend_bridge, reconstruction
from megaloc_sfm.colmap.extend_bridge import disagreement, neighbourhood, similarity_from_poses
from megaloc_sfm.config import load_yaml


def test_the_neighbourhood_is_the_registered_images_within_the_hops() -> None:
    pairs = [(1, 2), (2, 3), (3, 4), (4, 5), (10, 11)]
    assert neighbourhood(pairs, [1], {2, 3, 4, 5, 11}, 1) == {2}
    assert neighbourhood(pairs, [1], {2, 3, 4, 5, 11}, 2) == {2, 3}
    assert neighbourhood(pairs, [1], {3, 4}, 2) == {3}  # through an unregistered image
    assert neighbourhood(pairs, [1, 2], {1, 2, 3}, 1) == {3}  # never the photos themselves
    assert neighbourhood(pairs, [10], {2, 3}, 3) == set()


def _rotation(axis_angle: list[float]) -> np.ndarray:
    return np.asarray(pycolmap.Rotation3d(np.array(axis_angle, dtype=float)).matrix())


def test_the_similarity_of_cameras_along_a_line_is_recovered() -> None:
    """A walk: the centres alone leave the turn about their line free, the cameras'
    orientations fix it."""
    rng = np.random.default_rng(3)
    centres = np.array([[0.0, 0.0, z] for z in range(5)])
    rots = np.stack([_rotation(list(rng.normal(size=3))) for _ in centres])
    scale, rot, shift = 2.5, _rotation([0.3, -0.2, 1.1]), np.array([1.0, -4.0, 2.0])
    moved = scale * centres @ rot.T + shift
    moved_rots = np.einsum("nij,kj->nik", rots, rot)  # cam-from-world in the new world
    got_scale, got_rot, got_shift = similarity_from_poses(rots, centres, moved_rots, moved)
    assert got_scale == pytest.approx(scale)
    np.testing.assert_allclose(got_rot, rot, atol=1e-9)
    np.testing.assert_allclose(got_shift, shift, atol=1e-9)
    assert disagreement(got_scale, got_rot, got_shift, rots, centres, moved_rots, moved) == (
        pytest.approx(0.0, abs=1e-9),
        pytest.approx(0.0, abs=1e-5),
    )
    # one camera moved by 1 and turned by 6 degrees: both measured
    off_rots = moved_rots.copy()
    off_rots[2] = _rotation([0.0, np.radians(6.0), 0.0]) @ off_rots[2]
    off = moved.copy()
    off[2, 0] += 1.0
    spread = float(np.sqrt(((off - off.mean(0)) ** 2).sum(1).mean()))
    far, turned = disagreement(scale, rot, shift, rots, centres, off_rots, off)
    assert far == pytest.approx(1.0 / spread) and turned == pytest.approx(6.0)
    with pytest.raises(ValueError, match="one centre"):
        similarity_from_poses(rots[:2], np.zeros((2, 3)), moved_rots[:2], moved[:2])


def test_photos_past_the_end_of_a_walk_are_bridged(
    tmp_path: Path, fill_rule_weights: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Lund frames 14-24 mapped, then 25-27 added: past the end of the map, they see too
    few of its points for the mapper (none registers without the bridge)."""
    frames = {f"{i:02d}.jpg": f"lund/images/{i:02d}.jpg" for i in range(14, 28)}
    images = copy_images(tmp_path / "lund", frames)
    added = ["25.jpg", "26.jpg", "27.jpg"]
    listed = tmp_path / "reference.txt"
    listed.write_text("".join(f"{n}\n" for n in frames if n not in added))
    common = ["--images", str(images), "--num", "5", "--set", "pairs.sequential=3"]
    common += ["--weights", str(fill_rule_weights), "--mapper", "global"]
    common += ["--max-image-size", "800", "--threads", PYCOLMAP_THREADS]
    ref = tmp_path / "ref"
    assert sfm_cli.main([*common, "--outputs", str(ref), "--image-list", str(listed)]) == 0
    argv = ["--reference", str(ref), "--images", str(images), "--num", "5", "--sequential"]
    argv += ["3", "--weights", str(fill_rule_weights), "--threads", PYCOLMAP_THREADS]

    without = tmp_path / "without"
    assert extend_cli.main([*argv, "--outputs", str(without), "--no-bridge"]) == 1
    s = json.loads((without / "summary.json").read_text())
    assert s["new_registered"] == [] and s["bridged"] == []
    # pycolmap failing inside the bridge leaves the model as the mapper left it
    left = reconstruction.read_model(without / "sfm")
    mapping = load_yaml(without / "config.yaml")["mapping"]

    def fails(*args: object) -> None:
        raise RuntimeError("no model")

    monkeypatch.setattr(extend_bridge, "_sub_model", fails)
    work = tmp_path / "work"
    got, names = extend_bridge.bridge(left, mapping, without / "database.db", images, work, added)
    assert got is left and names == [] and not work.exists()
    monkeypatch.undo()

    out = tmp_path / "out"
    assert extend_cli.main([*argv, "--outputs", str(out)]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == s["bridged"] == added and s["registered"] == 14
    assert s["reference_moved"] == {"cameras": 11, "max": 0.0, "median": 0.0}
    rec = reconstruction.read_model(out / "sfm")
    by_name = {im.name: im for im in rec.images.values()}
    assert all(by_name[n].num_points3D >= 30 for n in added)  # what the mapper asks
    assert not (out / "work").exists()
    assert extend_cli.main([*argv, "--outputs", str(out)]) == 0  # a rerun redoes nothing
    assert json.loads((out / "summary.json").read_text())["skipped"] == [
        "descriptors",
        "pairs",
        "features",
        "matching",
        "mapping",
    ]

    # against a model of all 14 frames from scratch: the reference's own last frame is
    # 1.5% of the spread and 1.4 deg from it (the reference, held, was mapped without them)
    full_dir = tmp_path / "full"
    assert sfm_cli.main([*common, "--outputs", str(full_dir)]) == 0
    full = reconstruction.read_model(full_dir / "sfm")
    errors = aligned_errors(rec, full, model_poses(rec, added), added)
    assert all(dt < 0.06 and dr < 3.0 for _, (dt, dr) in errors), errors
