"""Captions of retrieval rows: they fit small tiles, keep the names, and draw non-ASCII names.

R7: at ``--tile-height 40`` the old captions ran into the next tile and off the right edge
and shortened names to ``...jpg``. N7: ``写真.jpg`` was captioned ``??.jpg`` and its picture
saved as ``0008_.png``.
"""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import cv2
import numpy as np
from conftest import frame_spans, write_h5
from PIL import Image

from megaloc_sfm import viz
from megaloc_sfm.cli.viz import main as viz_cli
from megaloc_sfm.io.images import read_image

LUND = Path(__file__).resolve().parents[1] / "data" / "lund" / "images"
GAP = 12  # the white margin around a row and between its tiles


def _png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        return np.asarray(im.convert("RGB"))


def _thumbs(folder: Path, names: list[str]) -> dict[str, np.ndarray]:
    out = {}
    for n in names:
        grey = cv2.cvtColor(read_image(folder / n), cv2.COLOR_RGB2GRAY)
        v = cv2.resize(grey, (8, 6), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
        out[n] = (v - v.mean()) / np.linalg.norm(v - v.mean())
    return out


def test_captions_fit_small_tiles(tmp_path: Path) -> None:
    """Sacre Coeur: portrait photos (30 px wide tiles at 40 px) and long names."""
    images = LUND.parents[1] / "sacre_coeur"
    names = sorted(p.name for p in images.glob("*.jpg"))
    h5 = write_h5(tmp_path / "d.h5", _thumbs(images, names))
    out = tmp_path / "rows"
    argv = ["rows", "--images", str(images), "--descriptors", str(h5), "--output", str(out)]
    assert viz_cli([*argv, "--num-queries", "10", "--tile-height", "40"]) == 0
    pictures = sorted(out.glob("*.png"))
    assert len(pictures) == 10
    for path in pictures:
        img = _png(path)
        ink = ~np.all(img == 255, axis=-1)
        # nothing runs off the picture: the margins stay white
        assert not ink[:, -(GAP - 2) :].any(), path.name
        assert not ink[-(GAP - 2) :, :].any(), path.name
        _, bottom, spans = frame_spans(img)
        assert len(spans) == 6  # the query and its top 5
        captions = ink[bottom:]
        for (a0, _), (_, b1) in itertools.pairwise(spans):
            # between two tiles' captions a white band at least a gap wide: no caption
            # reaches its neighbour's
            free = ~captions[:, a0:b1].any(axis=0)
            runs = np.diff(np.flatnonzero(np.diff(np.r_[0, free.astype(int), 0])))[::2]
            assert runs.size and runs.max() >= GAP, path.name


def test_names_are_wrapped_not_cut() -> None:
    from megaloc_sfm.plotting import caption_font, fit_name, text_width

    font = caption_font(10)
    for name in ("05.jpg", "lund_street_photo_07.jpg", "sub/dir/IMG_0001.jpg"):
        lines = fit_name(name, font, 50)  # a 40 px tall photo is about 60 px wide
        assert "".join(lines) == name and len(lines) <= 3
        assert all(text_width(t, font) <= 50 for t in lines)
    # a path too long for 3 lines keeps its file name whole
    assert (
        "".join(fit_name("sub/dir/IMG_20240101_120000.jpg", font, 50)) == "IMG_20240101_120000.jpg"
    )
    long = "a_very_long_street_name_in_lund_with_a_number_0001.jpg"
    lines = fit_name(long, font, 50)
    text = "".join(lines)
    assert len(lines) <= 3 and text.startswith("a_") and text.endswith("0001.jpg")


def test_non_ascii_names_keep_their_letters(tmp_path: Path) -> None:
    images = tmp_path / "img"
    images.mkdir()
    srcs = sorted(LUND.glob("*.jpg"))[:4]
    names = ["写真.jpg", "café.jpg", "01.jpg", "Straße 2.jpg"]
    for src, name in zip(srcs, names, strict=True):
        shutil.copy(src, images / name)
    h5 = write_h5(tmp_path / "d.h5", _thumbs(images, names))
    out = tmp_path / "rows"
    argv = ["rows", "--images", str(images), "--descriptors", str(h5), "--output", str(out)]
    assert viz_cli([*argv, "--num-queries", "4", "--k", "2", "--tile-height", "60"]) == 0
    # picture file names keep the letters; white space becomes "_"
    assert sorted(p.name for p in out.glob("*.png")) == sorted(
        ["0000_01.png", "0001_Straße_2.png", "0002_café.png", "0003_写真.png"]
    )
    assert viz.picture_name(8, "写真.jpg") == "0008_写真.png"
    assert viz.picture_name(7, "sub/dir/img.jpg") == "0007_sub_dir_img.png"
    assert viz.picture_name(1, 'a:b*c?"d<e>f|g\\h.jpg') == "0001_a_b_c_d_e_f_g_h.png"
    assert len(viz.picture_name(0, "写" * 300 + ".jpg").encode()) <= 255
    # captions: what the font lacks is written as its Python escape; Latin letters as they are
    query = read_image(srcs[0])

    def drawn(label: str) -> np.ndarray:
        return viz.compose_retrieval_row(query, [query], [0.5], labels=[label], tile_height=60)[0]

    assert np.array_equal(drawn("写真.jpg"), drawn("\\u5199\\u771f.jpg"))
    assert not np.array_equal(drawn("café.jpg"), drawn("cafe.jpg"))
    assert not np.array_equal(drawn("café.jpg"), drawn("caf?.jpg"))
