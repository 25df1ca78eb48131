"""Camera mode exif: the photos of one EXIF camera (focal length and size) share one COLMAP
camera; photos without an EXIF focal length get one each (the bundled photos: the Lund walk
has a focal length in its EXIF, the Sacre Coeur photos have no EXIF)."""

from __future__ import annotations

import logging
from pathlib import Path

import pycolmap
import pytest
from conftest import DATA, copy_images, resaved_copy

from megaloc_sfm.colmap import features
from megaloc_sfm.colmap.exif_cameras import exif_key
from megaloc_sfm.config import merge_conf

LUND = DATA / "lund" / "images"
SACRE = sorted((DATA / "sacre_coeur").rglob("*.jpg"))


def test_the_exif_key_names_the_camera_its_focal_length_and_the_size(tmp_path: Path) -> None:
    keys = {exif_key(LUND / f"{i:02d}.jpg") for i in range(1, 30)}
    assert len(keys) == 1 and None not in keys  # one phone, one zoom, 1024x768
    (key,) = keys
    assert key is not None and key[3] == pytest.approx(4.3) and key[-2:] == (1024, 768)
    assert exif_key(resaved_copy(LUND / "01.jpg", tmp_path / "same.jpg")) == key
    assert exif_key(resaved_copy(LUND / "01.jpg", tmp_path / "zoom.jpg", focal=8.6)) not in keys
    assert exif_key(resaved_copy(LUND / "01.jpg", tmp_path / "small.jpg", size=512)) not in keys
    assert [exif_key(p) for p in SACRE] == [None] * len(SACRE)  # no EXIF: a camera each
    (tmp_path / "text.jpg").write_text("not an image")
    assert exif_key(tmp_path / "text.jpg") is None


def _extract(images: Path, db: Path, names: list[str]) -> dict[str, int]:
    conf = merge_conf(
        features.default_conf, {"camera_mode": "exif", "max_image_size": 200, "num_threads": 2}
    )
    features.extract_database(conf, images, db, names)
    with pycolmap.Database.open(db) as d:
        images_ = d.read_all_images()
        assert all(d.num_keypoints_for_image(im.image_id) > 20 for im in images_)
        # each camera has its rig, and each image's frame is of its camera's rig
        rigs = {r.ref_sensor_id.id: r.rig_id for r in d.read_all_rigs()}
        assert sorted(rigs) == sorted(c.camera_id for c in d.read_all_cameras())
        frames = {i.id: f.rig_id for f in d.read_all_frames() for i in f.image_ids}
        assert all(frames[im.image_id] == rigs[im.camera_id] for im in images_)
        ids = {im.name: im.image_id for im in images_}
        assert [ids[n] for n in sorted(ids)] == list(range(1, len(ids) + 1))  # name order
        return {im.name: im.camera_id for im in images_}


def test_photos_of_one_exif_camera_share_a_colmap_camera(tmp_path: Path) -> None:
    """Interleaved names: the walk's photos share a camera across the others' runs."""
    images = copy_images(
        tmp_path / "images",
        {"a1.jpg": "lund/images/01.jpg", "c2.jpg": "lund/images/02.jpg"}
        | {"e3.jpg": "lund/images/03.jpg"}
        | {"b.jpg": str(SACRE[0].relative_to(DATA)), "d.jpg": str(SACRE[1].relative_to(DATA))},
    )
    resaved_copy(LUND / "04.jpg", images / "b2.jpg", focal=8.6)
    resaved_copy(LUND / "05.jpg", images / "f4.jpg", focal=8.6)
    names = sorted(p.name for p in images.iterdir())
    cam = _extract(images, tmp_path / "database.db", names)
    assert cam["a1.jpg"] == cam["c2.jpg"] == cam["e3.jpg"]  # the walk
    assert cam["b2.jpg"] == cam["f4.jpg"] != cam["a1.jpg"]  # the same phone zoomed in
    assert len({cam["b.jpg"], cam["d.jpg"], cam["a1.jpg"], cam["b2.jpg"]}) == 4  # no EXIF
    assert len(set(cam.values())) == 4


def test_an_interrupted_import_goes_on_with_the_camera_it_gave(tmp_path: Path) -> None:
    images = copy_images(
        tmp_path / "images", {f"{i}.jpg": f"lund/images/0{i}.jpg" for i in (1, 2, 3)}
    )
    db = tmp_path / "database.db"
    first = _extract(images, db, ["1.jpg"])
    assert _extract(images, db, ["1.jpg", "2.jpg", "3.jpg"]) == dict.fromkeys(
        ["1.jpg", "2.jpg", "3.jpg"], first["1.jpg"]
    )


def test_camera_mode_auto_says_when_the_photos_share_an_exif_camera(
    caplog: pytest.LogCaptureFixture,
) -> None:
    conf = merge_conf(features.default_conf, {})
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.colmap.features"):
        features.hint_exif(conf, LUND, ["01.jpg", "02.jpg", "03.jpg", "sub/none.jpg"])
    assert "3 of the 4 images come from one EXIF camera" in caplog.text  # (a missing one)
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.colmap.features"):
        features.hint_exif(conf, DATA / "sacre_coeur", [p.name for p in SACRE])  # no EXIF
        features.hint_exif({**conf, "camera_mode": "exif"}, LUND, ["01.jpg", "02.jpg", "03.jpg"])
    assert caplog.text == ""


def test_a_photo_pycolmap_cannot_read_first_in_its_group_is_reported_by_name(
    tmp_path: Path,
) -> None:
    """Its header (and EXIF) reads, its pixels do not: the others still share a camera, and
    the run stops in one line naming it."""
    images = copy_images(
        tmp_path / "images", {f"{i}.jpg": f"lund/images/0{i}.jpg" for i in (1, 2, 3)}
    )
    data = (LUND / "04.jpg").read_bytes()
    (images / "0.jpg").write_bytes(data[: data.index(b"\xff\xda")])  # cut before the pixels
    assert exif_key(images / "0.jpg") == exif_key(images / "1.jpg")
    names = ["0.jpg", "1.jpg", "2.jpg", "3.jpg"]
    conf = merge_conf(
        features.default_conf, {"camera_mode": "exif", "max_image_size": 200, "num_threads": 2}
    )
    with pytest.raises(features.FeatureError, match=r"could not read 1 image\(s\).*0\.jpg"):
        features.extract_database(conf, images, tmp_path / "database.db", names)
    with pycolmap.Database.open(tmp_path / "database.db") as d:
        assert len({im.camera_id for im in d.read_all_images()}) == 1


def test_camera_mode_exif_refuses_a_camera_of_the_users(tmp_path: Path) -> None:
    from megaloc_sfm.colmap.sfm_conf import check_features
    from megaloc_sfm.config import ConfigError

    conf = merge_conf(features.default_conf, {"camera_mode": "exif"})
    check_features(conf)
    with pytest.raises(ConfigError, match=r"features\.reader\.existing_camera_id"):
        check_features({**conf, "reader": {"existing_camera_id": 1}})
    check_features({**conf, "camera_mode": "single", "reader": {"existing_camera_id": 1}})
