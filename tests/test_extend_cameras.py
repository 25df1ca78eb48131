"""megaloc-extend's cameras: new photos share the reference's as its camera mode has its
own photos share them (Lund frames: one phone, 1024x768)."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from conftest import PYCOLMAP_THREADS, copy_images

from megaloc_sfm.cli import extend as extend_cli
from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import reconstruction
from megaloc_sfm.colmap.checks import read_only_database
from megaloc_sfm.colmap.extend_cameras import CameraPlan, camera_plan
from megaloc_sfm.colmap.extend_reference import ExtendError, read_reference
from megaloc_sfm.io.pairs import read_pairs


def _cameras(database: Path) -> dict[str, int]:
    with read_only_database(database) as con:
        return dict(con.execute("SELECT name, camera_id FROM images").fetchall())


def _reference(images: Path, listed: Path, out: Path, mode: str, retrieval: str) -> None:
    argv = ["--images", str(images), "--outputs", str(out), "--image-list", str(listed)]
    argv += ["--camera-mode", mode, "--retrieval", retrieval, "--mapper", "global"]
    assert sfm_cli.main([*argv, "--max-image-size", "800", "--threads", PYCOLMAP_THREADS]) == 0


def test_new_photos_share_the_one_camera_of_a_single_camera_reference(
    tmp_path: Path, fill_rule_weights: Path
) -> None:
    """Lund (one phone): frames 02-09 but 05 and 08 mapped with camera mode single, then
    05 and 08 added with their temporal neighbours."""
    frames = {f"{i:02d}.jpg": f"lund/images/{i:02d}.jpg" for i in range(2, 10)}
    images = copy_images(tmp_path / "lund", frames)
    added = ["05.jpg", "08.jpg"]
    listed = tmp_path / "six.txt"
    listed.write_text("".join(f"{n}\n" for n in frames if n not in added))
    ref = tmp_path / "ref"
    _reference(images, listed, ref, "single", "sequential")
    out = tmp_path / "out"
    argv = ["--reference", str(ref), "--images", str(images), "--outputs", str(out)]
    argv += ["--weights", str(fill_rule_weights), "--num", "2", "--sequential", "2"]
    assert extend_cli.main([*argv, "--threads", PYCOLMAP_THREADS]) == 0
    # each added frame with its 2 neighbours on each side, old or new, besides its retrieved 2
    pairs = {frozenset(p) for p in read_pairs(out / "pairs-extend.txt")}
    neighbours = {
        frozenset((f"{a:02d}.jpg", f"{b:02d}.jpg"))
        for a, b in [(3, 5), (4, 5), (5, 6), (5, 7), (6, 8), (7, 8), (8, 9)]
    }
    assert neighbours <= pairs and all(p & set(added) for p in pairs)
    assert len(pairs) <= len(neighbours) + 2 * 2
    rec = reconstruction.read_model(out / "sfm")
    assert rec.num_reg_images() == 8 and rec.num_cameras() == 1
    with read_only_database(out / "database.db") as con:
        assert con.execute("SELECT COUNT(*) FROM cameras").fetchone()[0] == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == added

    # a new photo of another size gets a camera of its own; the others still share
    from PIL import Image

    with Image.open(images / "05.jpg") as im:
        im.resize((im.width // 2, im.height // 2)).save(images / "05.jpg", quality=95)
    assert extend_cli.main([*argv, "--threads", PYCOLMAP_THREADS]) in (0, 1)
    cams = _cameras(out / "database.db")
    assert len(set(cams.values())) == 2 and cams["08.jpg"] == cams["07.jpg"] != cams["05.jpg"]


def test_new_photos_share_their_sub_folders_camera_of_a_per_folder_reference(
    tmp_path: Path, fill_rule_weights: Path
) -> None:
    """Lund frames 02-05 in a/, 06-09 in b/, mapped with camera mode per_folder but a/04
    and b/08; those two added, and frame 10 in a new sub-folder c/."""
    frames = {f"{'ab'[i > 5]}/{i:02d}.jpg": f"lund/images/{i:02d}.jpg" for i in range(2, 10)}
    images = copy_images(tmp_path / "lund", {**frames, "c/10.jpg": "lund/images/10.jpg"})
    added = ["a/04.jpg", "b/08.jpg", "c/10.jpg"]
    listed = tmp_path / "six.txt"
    listed.write_text("".join(f"{n}\n" for n in frames if n not in added))
    ref = tmp_path / "ref"
    _reference(images, listed, ref, "per_folder", "exhaustive")  # (sequential: per folder)
    assert json.loads((ref / "summary.json").read_text())["registered"] == 6
    before = _cameras(ref / "database.db")
    assert len(set(before.values())) == 2
    out = tmp_path / "out"
    argv = ["--reference", str(ref), "--images", str(images), "--outputs", str(out)]
    argv += ["--weights", str(fill_rule_weights), "--num", "2", "--sequential", "2"]
    assert extend_cli.main([*argv, "--threads", PYCOLMAP_THREADS]) in (0, 1)
    cams = _cameras(out / "database.db")
    assert {n: cams[n] for n in before} == before  # the reference's photos keep theirs
    assert cams["a/04.jpg"] == cams["a/03.jpg"] and cams["b/08.jpg"] == cams["b/07.jpg"]
    assert cams["c/10.jpg"] not in before.values() and len(set(cams.values())) == 3
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == added
    rec = reconstruction.read_model(out / "sfm")
    by_name = {im.name: im.camera_id for im in rec.images.values()}
    assert by_name["a/04.jpg"] == by_name["a/02.jpg"] and by_name["b/08.jpg"] == by_name["b/09.jpg"]

    # a photo of another size in a/ gets a camera of its own (with the other new ones of a/)
    from PIL import Image

    with Image.open(images / "a/05.jpg") as im:
        im.resize((512, 384)).save(images / "a/small.jpg")
    plan = camera_plan(read_reference(ref), images, ["a/04.jpg", "a/small.jpg", "c/10.jpg"])
    rest = ["a/small.jpg", "c/10.jpg"]
    assert plan == CameraPlan("per_folder", {before["a/03.jpg"]: ["a/04.jpg"]}, rest)
    assert plan.rest_mode == "per_folder"


def test_camera_plan_keys() -> None:
    """Mode single with one shared camera is keyed as megaloc-extend's first version keyed
    it (a rerun after the upgrade skips the features stage); the others name every group."""
    assert CameraPlan("single", {3: ["x.jpg"]}, ["odd.jpg"]).key() == [3, ["x.jpg"]]
    assert CameraPlan("single", {}, ["odd.jpg"]).rest_mode == "per_image"
    plan = CameraPlan("per_folder", {2: ["b/1.jpg"], 1: ["a/1.jpg"]}, ["c/1.jpg"])
    assert plan.key() == ["per_folder", [[1, ["a/1.jpg"]], [2, ["b/1.jpg"]]], ["c/1.jpg"]]


def _fake_reference(tmp_path: Path, mode: str, cameras: dict[str, tuple[int, int, int]]):
    """A Reference whose database holds ``{name: (camera id, width, height)}`` (the tables
    camera_plan reads) and whose photos are blank images of those sizes."""
    import sqlite3

    from megaloc_sfm.colmap.extend_reference import Reference

    db = tmp_path / "database.db"
    with sqlite3.connect(db) as con:
        con.execute("CREATE TABLE cameras (camera_id INTEGER, width INTEGER, height INTEGER)")
        con.execute("CREATE TABLE images (image_id INTEGER, name TEXT, camera_id INTEGER)")
        for i, (name, (cam, w, h)) in enumerate(sorted(cameras.items()), 1):
            con.execute("INSERT OR IGNORE INTO cameras VALUES (?, ?, ?)", (cam, w, h))
            con.execute("INSERT INTO images VALUES (?, ?, ?)", (i, name, cam))
    for name, (_, w, h) in cameras.items():
        _blank(tmp_path / "images" / name, w, h)
    conf = {"features": {"camera_mode": mode}}
    names = sorted(cameras)
    return Reference(tmp_path, tmp_path / "sfm", db, conf, names, names, None, [])  # type: ignore[arg-type]


def _blank(path: Path, w: int, h: int) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.new("RGB", (w, h)).save(path)


def test_per_folder_plans_leave_out_the_photos_the_reference_holds(tmp_path: Path) -> None:
    """Photos of the reference's database (ones its mapping left out) keep their camera
    and count in no size check: a photo of another size added beside one is taken."""
    ref = _fake_reference(
        tmp_path,
        "per_folder",
        {"a/1.jpg": (1, 40, 30), "a/2.jpg": (1, 40, 30), "b/1.jpg": (2, 40, 30)}
        | {"sc/A.jpg": (3, 30, 40)},
    )
    images = tmp_path / "images"
    for name, (w, h) in {
        "a/3.jpg": (40, 30),
        "a/odd.jpg": (20, 10),
        "sc/small.jpg": (20, 10),
    }.items():
        _blank(images / name, w, h)
    _blank(images / "c/1.jpg", 40, 30)
    new = ["a/3.jpg", "a/odd.jpg", "c/1.jpg", "sc/A.jpg", "sc/small.jpg"]
    plan = camera_plan(ref, images, new)
    assert plan == CameraPlan(
        "per_folder", {1: ["a/3.jpg"]}, ["a/odd.jpg", "c/1.jpg", "sc/small.jpg"]
    )
    # the photos of one sub-folder that share no camera get one: of one size only
    _blank(images / "c/2.jpg", 20, 10)
    with pytest.raises(ExtendError, match="folder 'c' have 2 sizes"):
        camera_plan(ref, images, [*new, "c/2.jpg"])


def test_single_plans_share_the_references_one_camera_only(tmp_path: Path) -> None:
    """A reference that is itself an extension holds the camera of an odd photo it added:
    a later photo of that size gets a camera of its own, as every odd photo does."""
    sizes = {f"{i}.jpg": (1, 40, 30) for i in range(3)} | {"odd1.jpg": (2, 20, 10)}
    ref = _fake_reference(tmp_path, "single", sizes)
    images = tmp_path / "images"
    _blank(images / "3.jpg", 40, 30)
    _blank(images / "odd2.jpg", 20, 10)
    plan = camera_plan(ref, images, ["3.jpg", "odd2.jpg"])
    assert plan == CameraPlan("single", {1: ["3.jpg"]}, ["odd2.jpg"])
    assert plan.key() == [1, ["3.jpg"]]
