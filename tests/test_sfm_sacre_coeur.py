"""megaloc-sfm and megaloc-localize end to end on the bundled Sacre Coeur photos.

The models are built once per module (SIFT at the photos' full size, about
1080 px, MegaLoc descriptors at 224 px with the fill-rule weights) and shared by
the tests. At 800 px the 8-image reference was on a knife edge: COLMAP with
several threads is not reproducible run to run, and one run in CI registered 3
of 8 photos. benchmarks/stress_sfm_tests.sh reruns this module with 1 to 8
threads (MEGALOC_TEST_THREADS).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import PYCOLMAP_THREADS
from pose_alignment import aligned_errors, model_poses
from pose_alignment import spread as camera_spread

from megaloc_sfm.cli import extend as extend_cli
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
def exhaustive10(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    """The 10-image model from exhaustive pairs: the poses the localized queries are held to.

    Global mapping (rotation averaging + global positioning) here and for the reference:
    incremental models of these photos differ from run to run (COLMAP with several threads)
    and between 8 and 10 photos by 0.2-1.6 deg on the shared photos, up to 3.5 deg and 25% of
    the spread on the two weakly linked ones; with global models, runs with 2 and 8 threads
    put the localized queries within 0.01% of the spread of each other.
    (``full_run`` keeps the default incremental mapper.)
    """
    out = tmp_path_factory.mktemp("sacre_coeur_exhaustive10")
    argv = ["--images", str(data_dir / "sacre_coeur"), "--outputs", str(out)]
    assert sfm_cli.main([*argv, "--retrieval", "exhaustive", "--mapper", "global", *COMMON]) == 0
    assert json.loads((out / "summary.json").read_text())["registered"] == 10
    return out


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    """A reference mapped from 8 photos, exhaustive pairs (MegaLoc would pick all 7 others anyway).

    The global mapper is given the 8 names (``mapping.global.image_names``): the two queries never
    enter the model, but their SIFT features are in its database, so its image ids and
    keypoints are those of the 10-image run and pycolmap can align the two models through
    reprojections (aligning on the 8 camera centres alone left the rotation up to 2 degrees off).
    """
    out = tmp_path_factory.mktemp("sacre_coeur_ref")
    names = sorted(p.name for p in (data_dir / "sacre_coeur").glob("*.jpg"))
    ref8 = "[" + ", ".join(n for n in names if n not in QUERIES) + "]"
    rc = sfm_cli.main(
        [
            "--images",
            str(data_dir / "sacre_coeur"),
            "--outputs",
            str(out),
            "--retrieval",
            "exhaustive",
            "--mapper",
            "global",
            *COMMON,
            f"mapping.global.image_names={ref8}",
        ]
    )
    assert rc == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["registered"] == 8, f"the reference registered {s['registered']} of 8: {s}"
    assert sorted(s["unregistered"]) == sorted(QUERIES)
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
        assert db.num_matched_image_pairs() == len(pairs)  # a row per listed pair, even empty
        id_of = {name: i for i, name in ids.items()}
        with_matches = sum(len(db.read_matches(id_of[a], id_of[b])) > 0 for a, b in pairs)
    assert verified <= {frozenset(p) for p in pairs}
    s = json.loads((out / "summary.json").read_text())
    assert s["pairs"]["matched"] == with_matches > 0.8 * len(pairs)
    assert s["pairs"]["verified"] <= s["pairs"]["matched"]


def test_rerun_skips_every_stage(full_run) -> None:
    _rc, out, argv = full_run
    before = (out / "sfm" / "images.bin").stat().st_mtime_ns
    assert sfm_cli.main(argv) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["skipped"] == ["descriptors", "pairs", "features", "matching", "mapping"]
    assert set(s["seconds"].values()) == {0.0} and s["seconds_when_built"]["features"] > 0
    assert (out / "sfm" / "images.bin").stat().st_mtime_ns == before
    assert s["registered"] == 10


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
    (Two SfM runs, with and without the queries, never agree exactly on the shared photos,
    which adds to the localization error in the aligned comparison.)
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
    exhaustive10: Path, reference: Path, data_dir: Path, fill_rule_weights: Path, tmp_path: Path
) -> None:
    """The realistic case: an 8-image model built without the queries."""
    poses_path = tmp_path / "loc" / "poses.txt"
    qdir = _query_dir(tmp_path, data_dir)
    db = reference / "database.db"
    before = (db.read_bytes(), db.stat().st_mtime_ns)
    rc = _localize(
        reference / "sfm", data_dir, fill_rule_weights, poses_path, "--queries", str(qdir)
    )
    assert rc == 0
    # the reference database is only read (pycolmap's Database.open wrote to it)
    assert (db.read_bytes(), db.stat().st_mtime_ns) == before
    assert not [p.name for p in reference.glob("database.db-*")]
    log = json.loads(localize.log_path(poses_path).read_text())
    assert log["summary"]["localized"] == 2 and log["summary"]["failed"] == []
    ref_model = reconstruction.read_model(reference / "sfm")
    assert not set(reconstruction.registered_names(ref_model)) & set(QUERIES)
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

    # against the 10-image model, after aligning the two models with pycolmap
    full = reconstruction.read_model(exhaustive10 / "sfm")
    poses = pose_eval.read_poses(poses_path)
    for n, (dt, dr) in aligned_errors(ref_model, full, poses, QUERIES):
        print(f"{n}: centre error {dt:.2%} of the spread, rotation error {dr:.2f} deg")
        assert dr < 2.0 and dt < 0.05, (n, dt, dr)


def test_extend_an_independent_reference(
    exhaustive10: Path, reference: Path, data_dir: Path, fill_rule_weights: Path, tmp_path: Path
) -> None:
    """megaloc-extend adds the queries to the 8-image model (their SIFT is in its database
    already, unregistered), keeping its poses: their poses agree with the 10-image model's
    (measured: 0.15% of the spread and 0.13 deg at most, where localizing gave 1.8%)."""
    out = tmp_path / "extended"
    argv = ["--reference", str(reference), "--images", str(data_dir / "sacre_coeur")]
    argv += ["--outputs", str(out), "--num", "4", "--weights", str(fill_rule_weights)]
    assert extend_cli.main([*argv, "--threads", PYCOLMAP_THREADS]) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == sorted(QUERIES) and s["registered"] == 10
    assert s["reference_moved"]["max"] == 0.0  # the reference's poses are kept
    rec = reconstruction.read_model(out / "sfm")
    full = reconstruction.read_model(exhaustive10 / "sfm")
    for n, (dt, dr) in aligned_errors(rec, full, model_poses(rec, QUERIES), QUERIES):
        print(f"{n}: centre error {dt:.2%} of the spread, rotation error {dr:.2f} deg")
        assert dr < 1.0 and dt < 0.02, (n, dt, dr)


def test_localized_poses_match_the_full_model(
    full_run, held_out: Path, data_dir: Path, fill_rule_weights: Path, tmp_path: Path
) -> None:
    _, full_out, _ = full_run
    full = reconstruction.read_model(full_out / "sfm")
    assert reconstruction.read_model(held_out / "sfm").num_reg_images() == 8
    spread = camera_spread(np.stack(list(reconstruction.camera_centers(full).values())))
    gt = model_poses(full, QUERIES)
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
    assert localize_cli.main([*args, "--output", str(out)]) == 1  # no query got a pose
    assert out.read_text() == ""
    # a second run refuses to replace poses.txt / poses_log.json unless asked
    log_before = localize.log_path(out).read_text()
    assert localize_cli.main([*args, "--output", str(out)]) == 1
    assert localize.log_path(out).read_text() == log_before
    assert localize_cli.main([*args, "--output", str(out), "--overwrite"]) == 1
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
