"""Pose maths, pose files, query lists, intrinsics sources and the SIFT matcher of localization."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest

from megaloc_sfm.colmap import pose_eval as pe
from megaloc_sfm.colmap.matching import match_sift
from megaloc_sfm.colmap.queries import QueryListError, camera_for_query, read_query_list


def rot_z(deg: float) -> np.ndarray:
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1.0]])


def pose(R: np.ndarray, centre: list[float]) -> pe.Pose:  # noqa: N803
    """World-to-camera pose of a camera at ``centre`` with rotation ``R``."""
    return pe.rotmat_to_quat(R), -R @ np.asarray(centre, float)


def test_quaternion_round_trip_matches_pycolmap() -> None:
    rng = np.random.default_rng(3)
    for _ in range(200):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        R = pe.quat_to_rotmat(q)
        xyzw = np.array([q[1], q[2], q[3], q[0]])
        assert np.allclose(R, pycolmap.Rotation3d(xyzw).matrix(), atol=1e-12)
        assert np.allclose(pe.rotmat_to_quat(R), q * np.sign(q[0]), atol=1e-9)
    # 180-degree turns (trace -1) are the hard case for matrix -> quaternion
    for R in (np.diag([1.0, -1, -1]), np.diag([-1.0, 1, -1]), np.diag([-1.0, -1, 1])):
        assert np.allclose(pe.quat_to_rotmat(pe.rotmat_to_quat(R)), R)


def test_handmade_pose_errors() -> None:
    gt = pose(np.eye(3), [1.0, 2.0, 3.0])
    est = pose(rot_z(3.0), [1.0, 2.3, 3.4])  # 0.5 m away, 3 degrees off
    dt, dr = pe.pose_error(est, gt)
    assert dt == pytest.approx(0.5)
    assert dr == pytest.approx(3.0)
    assert np.allclose(pe.camera_center(*gt), [1, 2, 3])


def test_recall_and_medians_on_handmade_poses() -> None:
    gt = {f"q{i}.jpg": pose(np.eye(3), [float(i), 0.0, 0.0]) for i in range(4)}
    est = {
        "q0.jpg": pose(rot_z(0.5), [0.05, 0.0, 0.0]),  # 5 cm, 0.5 deg: passes all five
        "q1.jpg": pose(rot_z(4.0), [1.4, 0.0, 0.0]),  # 0.4 m, 4 deg: (0.5, 5), (5, 10), (1, 5)
        "q2.jpg": pose(rot_z(8.0), [5.0, 0.0, 0.0]),  # 3 m, 8 deg: (5, 10) only
        "extra.jpg": pose(np.eye(3), [0.0, 0.0, 0.0]),  # not in the ground truth: ignored
    }  # q3 missing: a failure
    res = pe.evaluate_poses(est, gt)
    assert res["evaluated"] == 4 and res["localized"] == 3
    assert res["queries"] == 5 and res["without_ground_truth"] == ["extra.jpg"]
    assert res["recall"] == {
        "0.25m_2deg": 0.25,
        "0.5m_5deg": 0.5,
        "5m_10deg": 0.75,
        "0.1m_1deg": 0.25,
        "1m_5deg": 0.5,
    }
    assert res["median_translation_error"] == pytest.approx((0.4 + 3.0) / 2)
    assert res["median_rotation_error_deg"] == pytest.approx(6.0)
    assert res["errors"]["q3.jpg"] == [np.inf, np.inf]
    assert "0.25m, 2deg: 25.0%" in pe.format_recall(res)


def test_ground_truth_of_no_query_is_left_out(caplog: pytest.LogCaptureFixture) -> None:
    """Ground-truth poses of images that were not queried are no failures (the report's
    repro: a ground truth of 8 poses, one query localized, was 12.5%); a query without a
    ground-truth pose is left out too; each gets one warning that counts them."""
    gt = {f"ref{i}.jpg": pose(np.eye(3), [float(i), 0.0, 0.0]) for i in range(8)}
    est = {"ref3.jpg": pose(rot_z(0.01), [3.0009, 0.0, 0.0])}
    with caplog.at_level("WARNING", logger="megaloc_sfm.colmap.pose_eval"):
        res = pe.evaluate_poses(est, gt, queries=["ref3.jpg", "ref5.jpg", "new.jpg"])
    assert res["evaluated"] == 2 and res["localized"] == 1 and res["queries"] == 3
    assert res["not_queried"] == 6 and res["without_ground_truth"] == ["new.jpg"]
    assert set(res["errors"]) == {"ref3.jpg", "ref5.jpg"}  # ref5 was asked for: a failure
    assert res["recall"]["0.25m_2deg"] == 0.5
    warnings = [r.getMessage() for r in caplog.records]
    assert len(warnings) == 2, warnings
    assert "leaving out 6 ground-truth pose(s)" in warnings[0]
    assert "ref0.jpg, ref1.jpg, ref2.jpg, ref4.jpg, ref6.jpg ... (1 more)" in warnings[0]
    assert "leaving out 1 query(ies) without a ground-truth pose: new.jpg" in warnings[1]
    # the estimate alone (queries not given as names): the same one query counts
    only = pe.evaluate_poses(est, gt, queries=[])
    assert only["evaluated"] == 1 and only["recall"]["0.25m_2deg"] == 1.0
    with pytest.raises(pe.PoseFileError, match="none of the 1 queries has a pose"):
        pe.evaluate_poses({}, gt, queries=["new.jpg"])


def test_transform_pose_moves_centre_and_keeps_view() -> None:
    R_cam = rot_z(20.0)
    p = pose(R_cam, [1.0, 0.0, 0.0])
    S, t = rot_z(90.0), np.array([0.0, 0.0, 5.0])
    q2, t2 = pe.transform_pose(p, 2.0, S, t)
    assert np.allclose(pe.camera_center(q2, t2), [0.0, 2.0, 5.0])
    # a world point seen by the camera stays at the same camera coordinates
    X = np.array([0.3, -0.2, 4.0])
    x_cam = pe.quat_to_rotmat(p[0]) @ X + p[1]
    x_cam2 = pe.quat_to_rotmat(q2) @ (2.0 * S @ X + t) + t2
    assert np.allclose(x_cam2, 2.0 * x_cam)


def test_pose_file_round_trip_and_errors(tmp_path: Path) -> None:
    poses = {"a/b.jpg": pose(rot_z(10), [1, 2, 3]), "c.png": pose(np.eye(3), [0, 0, 0])}
    path = pe.write_poses(tmp_path / "poses.txt", poses)
    back = pe.read_poses(path)
    assert list(back) == ["a/b.jpg", "c.png"]
    for k in poses:
        assert np.allclose(back[k][0], poses[k][0]) and np.allclose(back[k][1], poses[k][1])
    assert path.read_text().split("\n")[0].split()[0] == "a/b.jpg"
    (tmp_path / "bad.txt").write_text("# comment\nx.jpg 1 0 0 0 1 2\n")
    with pytest.raises(pe.PoseFileError, match=r"bad.txt:2"):
        pe.read_poses(tmp_path / "bad.txt")
    with pytest.raises(pe.PoseFileError, match="not found"):
        pe.read_poses(tmp_path / "missing.txt")


def test_query_list_parsing(tmp_path: Path) -> None:
    path = tmp_path / "queries_with_intrinsics.txt"
    path.write_text(
        "# hloc\nq/1.jpg SIMPLE_RADIAL 640 480 500 320 240 0.01\n"
        "q/2.jpg PINHOLE 100 50 80 81 50 25\n"
    )
    cams = read_query_list(path)
    assert cams["q/2.jpg"].model == "PINHOLE" and cams["q/2.jpg"].params == [80, 81, 50, 25]
    path.write_text("q.jpg SIMPLE_RADIAL 640 480 500 320\n")  # one parameter short
    with pytest.raises(QueryListError, match="takes"):
        read_query_list(path)
    path.write_text("q.jpg NOT_A_MODEL 640 480 500 320 240\n")
    with pytest.raises(QueryListError, match=r"txt:1: unknown camera model .NOT_A_MODEL"):
        read_query_list(path)


def test_intrinsics_sources(tmp_path: Path, data_dir: Path) -> None:
    from PIL import Image

    ref = pycolmap.Reconstruction()
    ref.add_camera(
        pycolmap.Camera(
            model="SIMPLE_RADIAL", width=64, height=48, params=[70.0, 32, 24, 0.01], camera_id=1
        )
    )
    plain = tmp_path / "plain.png"
    Image.new("RGB", (64, 48)).save(plain)
    qc = camera_for_query(plain, 64, 48, None, ref)
    assert qc.source == "reference camera 1" and qc.refine_focal and not qc.estimate_focal
    assert list(qc.camera.params) == [70.0, 32, 24, 0.01]
    qc = camera_for_query(plain, 80, 60, None, ref)
    assert qc.source == "default" and qc.estimate_focal
    assert qc.camera.params[0] == pytest.approx(1.2 * 80)
    lund = sorted((data_dir / "lund" / "images").iterdir())[0]
    from megaloc_sfm.io.exif import read_focal_px

    if read_focal_px(lund) is None:
        pytest.skip("the bundled Lund photos carry no EXIF focal length")
    qc = camera_for_query(lund, 1024, 768, None, ref)
    assert qc.source == "exif" and qc.camera.params[0] == pytest.approx(read_focal_px(lund))


def test_match_sift_mutual_and_ratio() -> None:
    rng = np.random.default_rng(0)
    a = rng.random((50, 128)).astype(np.float32)
    perm = rng.permutation(50)
    b = a[perm] + 0.01 * rng.random((50, 128)).astype(np.float32)
    b = np.concatenate([b, b[:5]])  # 5 duplicated rows: ambiguous, must fail the ratio test
    m = match_sift(a, b)
    inv = np.argsort(perm)
    ok = {(i, int(inv[i])) for i in range(50) if inv[i] >= 5}
    assert {tuple(x) for x in m.tolist()} == ok
    assert match_sift(a[:0], b).shape == (0, 2)


def test_existing_outputs_are_refused_before_any_work(tmp_path: Path, capsys) -> None:
    """poses.txt, poses_log.json (and poses_eval.json with --evaluate) are never replaced
    silently; the check comes before the reference is even read."""
    from megaloc_sfm.cli import localize as localize_cli

    out = tmp_path / "poses.txt"
    loc = ["--reference", str(tmp_path / "no_model"), "--reference-images", str(tmp_path)]
    loc += ["--queries", str(tmp_path), "--output", str(out)]
    for existing in (out, tmp_path / "poses_log.json"):
        existing.write_text("the user's own file")
        assert localize_cli.main(loc) == 1
        err = capsys.readouterr().err
        assert f"{existing} exists; pass --overwrite" in err
        assert existing.read_text() == "the user's own file"
        existing.unlink()
    # with --overwrite the check is passed (here the missing model is the next error)
    out.write_text("old")
    assert localize_cli.main([*loc, "--overwrite"]) == 1
    assert "no COLMAP model" in capsys.readouterr().err

    # --evaluate alone (no localization) on an existing pose file still works ...
    gt = {"q.jpg": pose(np.eye(3), [0.0, 0.0, 0.0])}
    pe.write_poses(out, {"q.jpg": pose(rot_z(1.0), [0.1, 0.0, 0.0])})
    pe.write_poses(tmp_path / "gt.txt", gt)
    ev = ["--output", str(out), "--evaluate", str(tmp_path / "gt.txt")]
    assert localize_cli.main(ev) == 0
    res = json.loads((tmp_path / "poses_eval.json").read_text())
    assert res["localized"] == 1 and res["median_translation_error"] == pytest.approx(0.1)
    # ... but does not replace an earlier evaluation unless asked
    assert localize_cli.main(ev) == 1
    assert "poses_eval.json exists; pass --overwrite" in capsys.readouterr().err
    assert localize_cli.main([*ev, "--overwrite"]) == 0
