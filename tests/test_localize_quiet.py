"""megaloc-localize from Python prints none of pycolmap's INFO lines unless asked for, and puts
pycolmap's settings back.

conftest's synthetic 3-view reference; the MegaLoc descriptors are stand-ins (no weights), the
query SIFT is pycolmap's own on a real photo (it logs "Creating SIFT CPU feature extractor").
glog writes stderr from C++ (file descriptor 2), so the tests read it with ``capfd``.
"""

from __future__ import annotations

import json
import re
import shutil
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import DATA

from megaloc_sfm.colmap import localize

PHOTO = "02928139_3448003521.jpg"
GLOG_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d\.\d+ +\d+ \S+:\d+\] ", re.MULTILINE)
SIFT_LINE = "Creating SIFT CPU feature extractor"


@pytest.fixture
def pycolmap_defaults() -> Iterator[None]:
    """pycolmap's defaults (every message on stderr), put back after the test."""
    glog = pycolmap.logging
    before = (glog.alsologtostderr, glog.stderrthreshold)
    glog.alsologtostderr, glog.stderrthreshold = True, int(glog.ERROR)
    yield
    glog.alsologtostderr, glog.stderrthreshold = before


@pytest.fixture
def run(synthetic_reference: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch):
    """``run(name, **kwargs)``: localize.main of one photo into ``tmp_path/name.txt``."""

    def describe_both(_conf, _ref, _images, db_names, _qdir, qnames, *_, **__):
        return np.ones((len(db_names), 4), np.float32) / 2, np.ones((len(qnames), 4), np.float32)

    monkeypatch.setattr(localize, "describe_both", describe_both)
    qdir = tmp_path / "queries"
    qdir.mkdir()
    shutil.copy(DATA / "sacre_coeur" / PHOTO, qdir / PHOTO)
    conf = {"num": 2, "features": {"max_image_size": 400, "num_threads": 1}}

    def go(name: str, **kwargs: bool) -> dict:
        out = tmp_path / f"{name}.txt"
        localize.main(conf, synthetic_reference, tmp_path, qdir, out, **kwargs)
        return json.loads(localize.log_path(out).read_text())

    return go


def test_localize_main_keeps_pycolmap_off_stderr(
    run, capfd: pytest.CaptureFixture[str], pycolmap_defaults: None
) -> None:
    log = run("quiet")
    assert log["queries"][PHOTO]["keypoints"] > 0  # pycolmap's SIFT ran
    err = capfd.readouterr().err
    assert SIFT_LINE not in err and not GLOG_LINE.findall(err), err
    assert pycolmap.logging.alsologtostderr is True  # the caller's setting, back

    run("verbose", verbose=True)
    assert SIFT_LINE in capfd.readouterr().err
    assert pycolmap.logging.alsologtostderr is True


def test_a_caller_that_silenced_pycolmap_stays_silenced(
    run, capfd: pytest.CaptureFixture[str], pycolmap_defaults: None
) -> None:
    pycolmap.logging.alsologtostderr = False
    run("verbose", verbose=True)
    assert SIFT_LINE in capfd.readouterr().err
    assert pycolmap.logging.alsologtostderr is False
    assert pycolmap.logging.stderrthreshold == int(pycolmap.logging.ERROR)
