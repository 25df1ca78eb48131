"""Which files are images and how listed names are spelt: hidden files, dangling links,
``./`` names in lists, NFC/NFD names (bundled photos throughout)."""

from __future__ import annotations

import logging
import shutil
import unicodedata
from pathlib import Path

import pytest
from conftest import copy_images

from megaloc_sfm.io.images import ImageListError, list_images

LUND = "lund/images"


def _lund(data_dir: Path, n: int) -> list[str]:
    return sorted(p.name for p in (data_dir / LUND).glob("*.jpg"))[:n]


def test_hidden_files_and_folders_are_not_images(
    tmp_path: Path, data_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """macOS sidecars, notebook checkpoints and .git are left out of a folder search (and
    counted in the log); a list that names a hidden file still takes it."""
    a, b = _lund(data_dir, 2)
    root = copy_images(
        tmp_path / "imgs",
        {
            "a.jpg": f"{LUND}/{a}",
            "sub/b.jpg": f"{LUND}/{b}",
            "._a.jpg": f"{LUND}/{a}",  # AppleDouble sidecar (a real JPEG here, still hidden)
            ".ipynb_checkpoints/a-checkpoint.jpg": f"{LUND}/{a}",
            "sub/.git/c.png": f"{LUND}/{b}",
        },
    )
    (root / ".DS_Store").write_bytes(b"\0\0\0\1Bud1")
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.io.images"):
        assert list_images(root) == ["a.jpg", "sub/b.jpg"]
    info = [r.getMessage() for r in caplog.records if r.levelno == logging.INFO]
    assert any("left out 3 hidden" in m and "'._a.jpg'" in m for m in info), info
    assert any("'.ipynb_checkpoints/'" in m and "'sub/.git/'" in m for m in info), info
    assert list_images(root, ["._a.jpg", "a.jpg"]) == ["._a.jpg", "a.jpg"]
    for rel in ("a.jpg", "sub/b.jpg"):
        (root / rel).unlink()
    with pytest.raises(ImageListError, match=r"no image found.*3 hidden path\(s\) left out"):
        list_images(root)


def test_a_dangling_symlink_is_left_out_with_a_warning(
    tmp_path: Path, data_dir: Path, caplog: pytest.LogCaptureFixture
) -> None:
    (a,) = _lund(data_dir, 1)
    root = copy_images(tmp_path / "imgs", {"a.jpg": f"{LUND}/{a}"})
    (root / "gone.jpg").symlink_to(tmp_path / "deleted.jpg")
    (root / "linked.jpg").symlink_to(root / "a.jpg")  # a link to a file is an image
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.io.images"):
        assert list_images(root) == ["a.jpg", "linked.jpg"]
    assert any("gone.jpg" in r.getMessage() for r in caplog.records)


def test_hidden_folders_are_no_training_places(tmp_path: Path, data_dir: Path) -> None:
    """``place_0/.ipynb_checkpoints`` (copies of its parent's photos) is no place of its own."""
    from megaloc_sfm.train.datasets import build_sources

    names = _lund(data_dir, 8)
    layout = {f"place_{i // 4}/{n}": f"{LUND}/{n}" for i, n in enumerate(names)}
    layout.update({f"place_0/.ipynb_checkpoints/{n}": f"{LUND}/{n}" for n in names[:4]})
    layout.update({f"place_1/._{n}": f"{LUND}/{n}" for n in names[4:]})
    root = copy_images(tmp_path / "folders", layout)
    (src,) = build_sources({"type": "folders", "root": str(root)})
    assert sorted(src.places) == ["place_0", "place_1"]
    assert all(len(g) == 4 for g in src.places.values())
    assert not any(r.path.name.startswith(".") for g in src.groups for r in g)


def test_hidden_cities_and_scenes_are_skipped(tmp_path: Path, data_dir: Path) -> None:
    """gsv_cities ``Dataframes/._X.csv`` sidecars and posed ``.scene`` folders are not read."""
    from megaloc_sfm.train import toydata
    from megaloc_sfm.train.datasets import build_sources

    photos = toydata.load_photos(sorted((data_dir / LUND).glob("*.jpg"))[:8])
    gsv = toydata.make_gsv_cities(tmp_path / "gsv", photos)
    (gsv / "Dataframes" / "._Boston.csv").write_bytes(b"\0\5\26\7\0\2\0\0Mac OS X")
    (src,) = build_sources({"type": "gsv_cities", "root": str(gsv)})
    assert src.num_places == 6
    posed = toydata.make_posed(tmp_path / "posed", photos)
    scenes = sorted(d for d in posed.iterdir() if d.is_dir())
    shutil.copytree(scenes[0], posed / ".trash")
    (posed / ".trash" / "poses.txt").write_text("not a pose\n", encoding="utf-8")
    (src,) = build_sources({"type": "posed", "root": str(posed)})
    assert src.num_places > 0


def test_query_list_names_with_dot_slash(tmp_path: Path, data_dir: Path) -> None:
    """``./café.jpg`` in a query list is the image ``café.jpg``: the names find_queries returns
    and the keys of its cameras are those of the descriptors."""
    from PIL import Image

    from megaloc_sfm.colmap.queries import find_queries

    a, b = _lund(data_dir, 2)
    qdir = copy_images(tmp_path / "q", {"café.jpg": f"{LUND}/{a}", "sub/b.jpg": f"{LUND}/{b}"})
    w, h = Image.open(qdir / "café.jpg").size
    lst = tmp_path / "q" / "list.txt"
    lst.write_text(
        f"./café.jpg SIMPLE_PINHOLE {w} {h} 800 {w / 2} {h / 2}\n"
        f"sub/../sub/b.jpg SIMPLE_PINHOLE {w} {h} 800 {w / 2} {h / 2}\n",
        encoding="utf-8",
    )
    got_dir, names, cams = find_queries(lst)
    assert got_dir == qdir
    assert names == ["café.jpg", "sub/b.jpg"] == list(cams)
    assert cams["café.jpg"].width == w


def test_pairs_lists_take_what_extract_takes(tmp_path: Path, data_dir: Path) -> None:
    """megaloc-pairs --query-list accepts ``./a.jpg``, as megaloc-extract --image-list does."""
    from megaloc_sfm.io.pairs import read_image_list
    from megaloc_sfm.pairs_select import select_names

    a, b = _lund(data_dir, 2)
    root = copy_images(tmp_path / "imgs", {"a.jpg": f"{LUND}/{a}", "x/b.jpg": f"{LUND}/{b}"})
    lst = tmp_path / "list.txt"
    lst.write_text("./a.jpg\nx/./b.jpg\n", encoding="utf-8")
    assert list_images(root, lst) == ["a.jpg", "x/b.jpg"]
    assert read_image_list(lst) == ["a.jpg", "x/b.jpg"]
    pool = ["a.jpg", "x/b.jpg"]
    assert select_names(pool, None, lst, "query", "feats.h5") == ["a.jpg", "x/b.jpg"]
    assert select_names(pool, None, ["./x/b.jpg"], "db", "feats.h5") == ["x/b.jpg"]


@pytest.mark.parametrize(("listed", "on_disk"), [("NFC", "NFD"), ("NFD", "NFC")])
def test_another_unicode_normalisation_is_hinted(
    tmp_path: Path, data_dir: Path, listed: str, on_disk: str
) -> None:
    (a,) = _lund(data_dir, 1)
    disk = unicodedata.normalize(on_disk, "Kraków/café.jpg")
    root = copy_images(tmp_path / "imgs", {disk: f"{LUND}/{a}"})
    name = unicodedata.normalize(listed, "Kraków/café.jpg")
    with pytest.raises(ImageListError) as err:
        list_images(root, [name])
    msg = str(err.value)
    assert "not found under" in msg
    assert f"{disk!a} on disk" in msg and f"({on_disk})" in msg, msg
    assert "convmv" in msg
    with pytest.raises(ImageListError) as err:  # a name with no such twin: no hint
        list_images(root, ["Kraków/other.jpg"])
    assert "normalisation" not in str(err.value)
