"""pycolmap's own messages stay off the terminal unless asked for: megaloc-sfm from Python and
from the command line, its mapping errors included (they are in the outputs' pycolmap log).

glog writes stderr from C++ (file descriptor 2), so these tests read it with ``capfd``.
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from pathlib import Path

import pycolmap
import pytest
from conftest import DATA

from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import sfm
from megaloc_sfm.colmap.reconstruction import MappingError

NAMES = ["02928139_3448003521.jpg", "03903474_1471484089.jpg", "10265353_3838484249.jpg"]
GLOG_LINE = re.compile(r"^[IWEF]\d{8} \d\d:\d\d:\d\d\.\d+ +\d+ \S+:\d+\] ", re.MULTILINE)
NO_MODEL = "Failed to create any sparse model"  # pycolmap's ERROR when mapping finds nothing
# SIFT at 200 px and an initial pair that can never be found: every run fails at mapping
CONF = {
    "retrieval": "exhaustive",
    "features": {"max_image_size": 200, "num_threads": 1},
    "mapping": {"num_threads": 1, "incremental": {"mapper": {"init_min_num_inliers": 100000}}},
}


@pytest.fixture
def pycolmap_defaults() -> Iterator[None]:
    """pycolmap's own defaults (every message on stderr, errors above the threshold), put
    back after the test whatever it did."""
    glog = pycolmap.logging
    before = (glog.alsologtostderr, glog.stderrthreshold)
    glog.alsologtostderr, glog.stderrthreshold = True, int(glog.ERROR)
    yield
    glog.alsologtostderr, glog.stderrthreshold = before


def _log_text(out: Path) -> str:
    (log,) = out.glob("pycolmap-*")
    return log.read_text()


def test_sfm_main_prints_no_pycolmap_line_unless_verbose(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], pycolmap_defaults: None
) -> None:
    """From Python, pycolmap's INFO lines and its mapping error go to the outputs log alone;
    ``verbose=True`` shows them on stderr too; pycolmap's settings are put back either way."""
    out = tmp_path / "quiet"
    with pytest.raises(MappingError, match="no model could be built"):
        sfm.main(CONF, DATA / "sacre_coeur", out, image_list=NAMES)
    err = capfd.readouterr().err
    assert not GLOG_LINE.findall(err), f"pycolmap printed on stderr:\n{err}"
    text = _log_text(out)
    assert "Feature extraction" in text and NO_MODEL in text  # the log has all of it
    assert pycolmap.logging.alsologtostderr is True
    assert pycolmap.logging.stderrthreshold == int(pycolmap.logging.ERROR)

    loud = tmp_path / "verbose"
    with pytest.raises(MappingError):
        sfm.main(CONF, DATA / "sacre_coeur", loud, image_list=NAMES, verbose=True)
    err = capfd.readouterr().err
    assert "Feature extraction" in err and NO_MODEL in err
    assert NO_MODEL in _log_text(loud)
    assert pycolmap.logging.alsologtostderr is True
    assert pycolmap.logging.stderrthreshold == int(pycolmap.logging.ERROR)


def test_a_caller_settings_are_put_back(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], pycolmap_defaults: None
) -> None:
    """A caller that turned pycolmap's stderr off, with a threshold of its own, gets both
    back: the run changes them only while it works."""
    pycolmap.logging.alsologtostderr = False
    pycolmap.logging.stderrthreshold = int(pycolmap.logging.WARNING)
    with pytest.raises(MappingError):
        sfm.main(CONF, DATA / "sacre_coeur", tmp_path / "out", image_list=NAMES, verbose=True)
    assert NO_MODEL in capfd.readouterr().err
    assert pycolmap.logging.alsologtostderr is False
    assert pycolmap.logging.stderrthreshold == int(pycolmap.logging.WARNING)


def test_the_cli_prints_its_own_error_line_alone(
    tmp_path: Path, capfd: pytest.CaptureFixture[str], pycolmap_defaults: None
) -> None:
    """megaloc-sfm whose mapping fails: the terminal shows its one error line, not glog's
    ``E... sfm.cc:310] Failed to create any sparse model`` before it (that is in the log)."""
    images = DATA / "sacre_coeur"
    listed = tmp_path / "names.txt"
    listed.write_text("\n".join(NAMES) + "\n")
    out = tmp_path / "out"
    argv = ["--images", str(images), "--outputs", str(out), "--image-list", str(listed)]
    argv += ["--retrieval", "exhaustive", "--max-image-size", "200", "--threads", "1"]
    argv += ["--set", "mapping.incremental.mapper.init_min_num_inliers=100000"]
    assert sfm_cli.main(argv) == 1
    err = capfd.readouterr().err
    assert not GLOG_LINE.findall(err), f"pycolmap printed on stderr:\n{err}"
    assert NO_MODEL not in err
    assert "megaloc-sfm: error: no model could be built from 3 images" in err
    assert NO_MODEL in _log_text(out)
    assert pycolmap.logging.stderrthreshold == int(pycolmap.logging.ERROR)
