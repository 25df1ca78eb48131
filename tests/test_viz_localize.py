"""megaloc-viz localize: each query of a megaloc-localize log with its retrieved images.

The log comes from a real megaloc-localize run against conftest's synthetic 3-view
reference (pycolmap), with the descriptors and the query SIFT replaced by stand-ins as in
test_localize_outputs (no weights): every query fails and ``--fallback top1`` gives it
its top-1 image's pose. The reference "photos" are Lund photos saved under the model's
image names; the queries are Sacre Coeur photos.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import frame_spans
from PIL import Image

from megaloc_sfm import viz, viz_sfm
from megaloc_sfm.cli import localize as localize_cli
from megaloc_sfm.cli.viz import main as viz_cli
from megaloc_sfm.colmap import features, localize
from megaloc_sfm.io.images import read_image

DATA = Path(__file__).resolve().parents[1] / "data"
QUERIES = ("02928139_3448003521.jpg", "03903474_1471484089.jpg")
LUND = ("03.jpg", "11.jpg", "19.jpg")


@pytest.fixture
def localized(synthetic_reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """``(log, queries folder, reference images folder)`` of a megaloc-localize run."""
    import pycolmap

    def describe_both(_conf, _ref, _images, db_names, _qdir, qnames, *_, **__):
        db = np.eye(len(db_names), 4, dtype=np.float32)  # the queries retrieve in name order
        return db, np.tile(np.array([[0.9, 0.5, 0.1, 0.0]], np.float32), (len(qnames), 1))

    def extract_image(path, _conf, _extractor=None):
        return np.zeros((0, 2)), np.zeros((0, 128), np.uint8), (640, 480)

    monkeypatch.setattr(localize, "describe_both", describe_both)
    monkeypatch.setattr(features, "extract_image", extract_image)
    monkeypatch.setattr(features, "make_extractor", lambda _conf: None)
    refs = tmp_path / "reference_images"
    refs.mkdir()
    names = sorted(i.name for i in pycolmap.Reconstruction(synthetic_reference).images.values())
    for name, src in zip(names, LUND, strict=True):
        Image.open(DATA / "lund" / "images" / src).save(refs / name)
    qdir = tmp_path / "queries"
    qdir.mkdir()
    for name in QUERIES:
        shutil.copy(DATA / "sacre_coeur" / name, qdir / name)
    argv = ["--reference", str(synthetic_reference), "--reference-images", str(refs)]
    argv += ["--queries", str(qdir), "--output", str(tmp_path / "out" / "poses.txt")]
    argv += ["--num", "3", "--min-inliers", "1000", "--fallback", "top1"]
    assert localize_cli.main(argv) == 0
    return tmp_path / "out" / "poses_log.json", qdir, refs


def _tiles(path: Path) -> tuple[np.ndarray, list[np.ndarray]]:
    """``(picture, [inner pixels of each framed tile])``, left to right."""
    with Image.open(path) as im:
        img = np.asarray(im.convert("RGB"))
    y0, y1, spans = frame_spans(img)
    b = max(4, 80 // 30)
    return img, [img[y0 + b : y1 - b, a + b : z - b] for a, z in spans]


def _same(inner: np.ndarray, photo: Path) -> bool:
    ref = cv2.resize(read_image(photo), inner.shape[1::-1], interpolation=cv2.INTER_AREA)
    return float(np.abs(ref.astype(np.float32) - inner).mean()) < 4.0


def _title_has(img: np.ndarray, color: tuple[int, int, int]) -> bool:
    ys, _ = np.nonzero(np.all(img == viz.QUERY_COLOR, axis=-1))
    return bool(np.all(img[: int(ys.min())] == color, axis=-1).any())


def test_localize_pictures_show_each_query_with_its_retrievals(localized, tmp_path: Path) -> None:
    log, qdir, refs = localized
    entries = json.loads(log.read_text())["queries"]
    assert set(entries) == set(QUERIES) and not any(e["success"] for e in entries.values())
    out = tmp_path / "pictures"
    argv = ["localize", "--log", str(log), "--queries", str(qdir), "--reference-images", str(refs)]
    argv += ["--output", str(out), "--tile-height", "80"]
    assert viz_cli(argv) == 0
    for i, q in enumerate(sorted(QUERIES)):
        img, inner = _tiles(out / viz.picture_name(i, q))
        retrieved = entries[q]["retrieved"]
        assert len(inner) == 1 + len(retrieved) == 4
        assert _same(inner[0], qdir / q)
        assert all(_same(t, refs / r) for t, r in zip(inner[1:], retrieved, strict=True))
        # not localized: the title is drawn in red
        assert _title_has(img, viz_sfm.NOT_LOCALIZED_COLOR)
        assert not _title_has(img, viz_sfm.LOCALIZED_COLOR)
    # a localized query (as the log holds one) gets a green title; --failed skips it
    data = json.loads(log.read_text())
    data["queries"][QUERIES[0]].update(success=True, inliers=250, fallback=False)
    log.write_text(json.dumps(data))
    assert viz_cli([*argv, "--overwrite"]) == 0
    img, _ = _tiles(out / viz.picture_name(0, QUERIES[0]))
    assert _title_has(img, viz_sfm.LOCALIZED_COLOR)
    assert viz_cli([*argv, "--overwrite", "--failed"]) == 0
    assert sorted(p.name for p in out.glob("*.png")) == [viz.picture_name(1, QUERIES[1])]


def test_localize_pictures_check_their_inputs_first(localized, tmp_path: Path, capsys) -> None:
    log, qdir, refs = localized
    out = tmp_path / "pictures"
    base = ["localize", "--log", str(log), "--output", str(out)]
    # the queries given as the reference folder: nothing is drawn, the message says which
    assert viz_cli([*base, "--queries", str(refs), "--reference-images", str(refs)]) == 1
    assert "query not found" in capsys.readouterr().err and not out.exists()
    assert viz_cli([*base, "--queries", str(qdir), "--reference-images", str(qdir)]) == 1
    assert "reference image not found" in capsys.readouterr().err and not out.exists()
    bad = tmp_path / "poses.txt"
    bad.write_text("q.jpg 1 0 0 0 0 0 0\n")
    argv = ["localize", "--log", str(bad), "--queries", str(qdir), "--reference-images", str(refs)]
    assert viz_cli([*argv, "--output", str(out)]) == 1
    assert "is not a megaloc-localize log" in capsys.readouterr().err and not out.exists()
