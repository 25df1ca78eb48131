"""megaloc-sfm and megaloc-localize end to end on the bundled Sacre Coeur photos.

The models are built once per module (SIFT at the photos' full size, about
1080 px, MegaLoc descriptors at 224 px with the fill-rule weights) and shared by
the tests. At 800 px the 8-image reference was on a knife edge: COLMAP with
several threads is not reproducible run to run, and one run in CI registered 3
of 8 photos; at full size 20 runs with 1 to 16 threads registered all 8.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import PYCOLMAP_THREADS

from megaloc_sfm.cli import localize as localize_cli
from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import localize, pose_eval, reconstruction
from megaloc_sfm.io.pairs import read_pairs

# two photos whose removal leaves a well-constrained 8-image reference
QUERIES = ("02928139_3448003521.jpg", "10265353_3838484249.jpg")
COMMON = [
    "--max-image-size",
    "1600",
    "--threads",
    PYCOLMAP_THREADS,
    "--set",
    "descriptors.preset=megaloc-max224",
    "mapping.seed=0",
]


@pytest.fixture(scope="module")
def full_run(tmp_path_factory: pytest.TempPathFactory, data_dir: Path, fill_rule_weights: Path):
    """megaloc-sfm on all 10 photos with 5 MegaLoc pairs per image."""
    out = tmp_path_factory.mktemp("sacre_coeur_sfm")
    argv = [
        "--images",
        str(data_dir / "sacre_coeur"),
        "--outputs",
        str(out),
        "--num",
        "5",
        "--weights",
        str(fill_rule_weights),
        *COMMON,
    ]
    rc = sfm_cli.main(argv)
    return rc, out, argv


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    """An 8-image reference (exhaustive pairs: MegaLoc would pick all 7 others anyway)."""
    out = tmp_path_factory.mktemp("sacre_coeur_ref")
    names = sorted(p.name for p in (data_dir / "sacre_coeur").glob("*.jpg"))
    (out.parent / "ref8.txt").write_text("\n".join(n for n in names if n not in QUERIES) + "\n")
    rc = sfm_cli.main(
        [
            "--images",
            str(data_dir / "sacre_coeur"),
            "--outputs",
            str(out),
            "--image-list",
            str(out.parent / "ref8.txt"),
            "--retrieval",
            "exhaustive",
            *COMMON,
            # with 8 photos, 32809961 has 15-30 inliers to the others: let it register
            "mapping.incremental.mapper.abs_pose_min_num_inliers=15",
            "mapping.incremental.mapper.abs_pose_min_inlier_ratio=0.1",
        ]
    )
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["registered"] == 8, f"the reference registered {s['registered']} of 8: {s}"
    return out


def test_registers_all_ten(full_run) -> None:
    rc, out, _ = full_run
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["registered"] == s["images"] == 10 and s["unregistered"] == []
    assert s["mean_reprojection_error"] < 1.5
    assert s["points"] > 300 and s["mean_track_length"] > 2.5
    assert s["pairs"]["exhaustive"] == 45
    assert 25 <= s["pairs"]["listed"] < 45  # 10 x 5 retrieved, made unique
    assert set(s["seconds"]) == {"descriptors", "pairs", "features", "matching", "mapping"}
    for name in (
        "global-feats-megaloc.h5",
        "pairs-megaloc.txt",
        "database.db",
        "config.yaml",
        "sfm/cameras.bin",
        "sfm/images.bin",
        "sfm/points3D.bin",
        s["plot"],
        s["pycolmap_log"],
    ):
        assert (out / name).is_file(), name
    assert "Feature extraction" in (out / s["pycolmap_log"]).read_text()
    rec = reconstruction.read_model(out / "sfm")
    assert rec.num_reg_images() == 10
    assert abs(rec.compute_mean_reprojection_error() - s["mean_reprojection_error"]) < 1e-6


def test_exactly_the_listed_pairs_are_matched(full_run) -> None:
    _, out, _ = full_run
    pairs = read_pairs(out / "pairs-megaloc.txt")
    assert len({frozenset(p) for p in pairs}) == len(pairs)  # unique
    with pycolmap.Database.open(out / "database.db") as db:
        ids = {im.image_id: im.name for im in db.read_all_images()}
        pair_ids, _ = db.read_two_view_geometries()
        verified = set()
        for pid in pair_ids:
            a, b = pycolmap.pair_id_to_image_pair(pid)
            verified.add(frozenset((ids[a], ids[b])))
        assert db.num_matched_image_pairs() == len(pairs)
    assert verified <= {frozenset(p) for p in pairs}
    s = json.loads((out / "summary.json").read_text())
    assert s["pairs"]["matched"] == len(pairs)


def test_rerun_skips_every_stage(full_run) -> None:
    _rc, out, argv = full_run
    before = (out / "sfm" / "images.bin").stat().st_mtime_ns
    assert sfm_cli.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["skipped"] == ["descriptors", "pairs", "features", "matching", "mapping"]
    assert set(s["seconds"].values()) == {0.0} and s["seconds_when_built"]["features"] > 0
    assert (out / "sfm" / "images.bin").stat().st_mtime_ns == before
    assert s["registered"] == 10


def _spread(centres: np.ndarray) -> float:
    """RMS distance of camera centres ``[N, 3]`` to their mean."""
    return float(np.sqrt(((centres - centres.mean(0)) ** 2).sum(1).mean()))


def _localize(reference: Path, data_dir: Path, weights: Path, output: Path, *extra: str) -> int:
    return localize_cli.main(
        ["--reference", str(reference), "--reference-images", str(data_dir / "sacre_coeur"),
         "--output", str(output), "--num", "4", "--weights", str(weights),
         "--set", "descriptors.preset=megaloc-max224", *extra]
    )  # fmt: skip


def _query_dir(tmp_path: Path, data_dir: Path) -> Path:
    qdir = tmp_path / "queries"
    qdir.mkdir()
    for n in QUERIES:
        (qdir / n).symlink_to(data_dir / "sacre_coeur" / n)
    return qdir


@pytest.fixture(scope="module")
def held_out(full_run, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The 10-image model with the two query photos deregistered, in megaloc-sfm's layout.

    Its points keep the positions the full model gave them, so the localized query poses can
    be compared with the full model's poses in the same frame, with no alignment: a check of
    retrieval + matching + 2D-3D + pose estimation alone, not of how repeatable SfM is.
    (Two SfM runs of these photos, with and without the queries, differ by up to a few
    degrees on the shared images, which would swamp the localization error.)
    """
    _, full_out, _ = full_run
    out = tmp_path_factory.mktemp("sacre_coeur_held_out")
    rec = reconstruction.read_model(full_out / "sfm")
    for im in list(rec.images.values()):
        if im.name in QUERIES:
            rec.deregister_frame(im.frame_id)
    (out / "sfm").mkdir()
    rec.write(out / "sfm")
    for name in ("database.db", "config.yaml"):
        (out / name).write_bytes((full_out / name).read_bytes())
    return out


def test_localize_against_an_independent_reference(
    reference: Path, data_dir: Path, fill_rule_weights: Path, tmp_path: Path
) -> None:
    """The realistic case: an 8-image model built without the queries."""
    poses_path = tmp_path / "loc" / "poses.txt"
    qdir = _query_dir(tmp_path, data_dir)
    rc = _localize(
        reference / "sfm", data_dir, fill_rule_weights, poses_path, "--queries", str(qdir)
    )
    assert rc == 0
    log = json.loads(localize.log_path(poses_path).read_text())
    assert log["summary"]["localized"] == 2 and log["summary"]["failed"] == []
    ref_model = reconstruction.read_model(reference / "sfm")
    for n in QUERIES:
        entry = log["queries"][n]
        assert entry["success"] and entry["inliers"] >= 50 and len(entry["retrieved"]) == 4
        assert entry["intrinsics"] in ("exif", "default") or entry["intrinsics"].startswith("ref")
        # the focal length is refined with the pose, the distortion is kept as guessed
        cam = entry["camera"]
        if entry["intrinsics"].startswith("reference camera"):
            given = list(ref_model.cameras[int(entry["intrinsics"].split()[-1])].params)
        else:  # default / EXIF: SIMPLE_RADIAL, centred principal point, no distortion
            given = [cam["params"][0], cam["width"] / 2, cam["height"] / 2, 0.0]
        assert cam["model"] == "SIMPLE_RADIAL" and cam["params"][1:] == given[1:]
    assert (reference / "global-feats-megaloc.h5").is_file() or (
        reference / "sfm" / "global-feats-megaloc.h5"
    ).is_file()  # cached next to the reference
    assert len(pose_eval.read_poses(poses_path)) == 2


def _gt_poses(full: pycolmap.Reconstruction) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    by_name = {im.name: im for im in full.images.values()}
    out = {}
    for n in QUERIES:
        cam = by_name[n].cam_from_world()
        out[n] = (
            pose_eval.rotmat_to_quat(np.asarray(cam.rotation.matrix())),
            np.asarray(cam.translation),
        )
    return out


def test_localized_poses_match_the_full_model(
    full_run, held_out: Path, data_dir: Path, fill_rule_weights: Path, tmp_path: Path
) -> None:
    _, full_out, _ = full_run
    full = reconstruction.read_model(full_out / "sfm")
    assert reconstruction.read_model(held_out / "sfm").num_reg_images() == 8
    spread = _spread(np.stack(list(reconstruction.camera_centers(full).values())))
    gt = _gt_poses(full)
    poses_path = tmp_path / "loc" / "poses.txt"
    qdir = _query_dir(tmp_path, data_dir)
    assert (
        _localize(held_out / "sfm", data_dir, fill_rule_weights, poses_path, "--queries", str(qdir))
        == 0
    )
    log = json.loads(localize.log_path(poses_path).read_text())["queries"]
    estimates = pose_eval.read_poses(poses_path)
    assert set(estimates) == set(QUERIES)
    for n in QUERIES:
        assert log[n]["success"] and not set(log[n]["retrieved"]) & set(QUERIES)
        dt, dr = pose_eval.pose_error(estimates[n], gt[n])
        print(f"{n}: centre error {dt / spread:.2%} of the spread, rotation error {dr:.2f} deg")
        assert dr < 1.0, (n, dr)
        assert dt < 0.02 * spread, (n, dt, spread)

    # an hloc query list with the intrinsics of the 10-image model, names relative to its folder
    by_name = {im.name: im for im in full.images.values()}
    qlist = tmp_path / "lists" / "queries_with_intrinsics.txt"
    qlist.parent.mkdir()
    lines = []
    for n in QUERIES:
        cam = full.cameras[by_name[n].camera_id]
        params = " ".join(f"{v:.6f}" for v in cam.params)
        lines.append(f"sacre_coeur/{n} {cam.model_name} {cam.width} {cam.height} {params}\n")
    qlist.write_text("".join(lines))
    listed = tmp_path / "loc" / "poses_list.txt"
    extra = ("--queries", str(qlist), "--query-images", str(data_dir))
    assert _localize(held_out / "sfm", data_dir, fill_rule_weights, listed, *extra) == 0
    log = json.loads(localize.log_path(listed).read_text())["queries"]
    assert [log[f"sacre_coeur/{n}"]["intrinsics"] for n in QUERIES] == ["list", "list"]
    for n in QUERIES:  # as given, not refined, and at least as accurate
        entry = log[f"sacre_coeur/{n}"]
        given = [float(v) for v in lines[QUERIES.index(n)].split()[4:]]
        assert entry["success"] and np.allclose(entry["camera"]["params"], given, atol=1e-5)
        dt, dr = pose_eval.pose_error(pose_eval.read_poses(listed)[f"sacre_coeur/{n}"], gt[n])
        assert dr < 1.0 and dt < 0.02 * spread, (n, dr, dt / spread)

    # --evaluate against the full model's poses: both within 2% of the spread and 1 degree
    gt_path = tmp_path / "gt.txt"
    pose_eval.write_poses(gt_path, gt)
    assert localize_cli.main(["--output", str(poses_path), "--evaluate", str(gt_path)]) == 0
    res = json.loads((poses_path.parent / "poses_eval.json").read_text())
    assert res["localized"] == 2 and res["median_rotation_error_deg"] < 1.0


def test_unlocalizable_query_is_listed_not_guessed(
    reference: Path, data_dir: Path, fill_rule_weights: Path, tmp_path: Path
) -> None:
    from PIL import Image

    qdir = tmp_path / "q"
    qdir.mkdir()
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 255, (300, 400, 3), dtype=np.uint8)).save(qdir / "noise.png")
    args = [
        "--reference",
        str(reference / "sfm"),
        "--reference-images",
        str(data_dir / "sacre_coeur"),
        "--queries",
        str(qdir),
        "--num",
        "2",
        "--weights",
        str(fill_rule_weights),
        "--set",
        "descriptors.preset=megaloc-max224",
    ]
    out = tmp_path / "poses.txt"
    assert localize_cli.main([*args, "--output", str(out)]) == 0
    assert out.read_text() == ""
    # a second run refuses to replace poses.txt / poses_log.json unless asked
    log_before = localize.log_path(out).read_text()
    assert localize_cli.main([*args, "--output", str(out)]) == 1
    assert localize.log_path(out).read_text() == log_before
    assert localize_cli.main([*args, "--output", str(out), "--overwrite"]) == 0
    log = json.loads(localize.log_path(out).read_text())
    assert log["summary"]["failed"] == ["noise.png"]
    assert log["queries"]["noise.png"]["success"] is False
    assert log["queries"]["noise.png"]["intrinsics"] == "default"
    out2 = tmp_path / "poses_top1.txt"
    assert localize_cli.main([*args, "--output", str(out2), "--fallback", "top1"]) == 0
    top1 = json.loads(localize.log_path(out2).read_text())["queries"]["noise.png"]
    assert top1["fallback"] is True and top1["success"] is False
    ref = reconstruction.read_model(reference / "sfm")
    im = next(i for i in ref.images.values() if i.name == top1["retrieved"][0])
    ((_q, tr),) = pose_eval.read_poses(out2).values()
    assert np.allclose(tr, np.asarray(im.cam_from_world().translation), atol=1e-6)
