"""megaloc-localize on real photos: a query pycolmap cannot read, and its progress output."""

from __future__ import annotations

import io
import json
import logging
import re
import shutil
from pathlib import Path

import pycolmap
import pytest
from conftest import PYCOLMAP_THREADS, Terminal, cli_logging, copy_images
from PIL import Image

from megaloc_sfm.colmap import localize, sfm
from megaloc_sfm.colmap.pose_eval import read_poses

REFERENCE = [f"{i:02d}.jpg" for i in range(1, 9)]
CONF = {"num": 8, "descriptors": {"preset": "megaloc-max224", "conf": {"device": "cpu"}}}
LOG_LINE = re.compile(r"\[\d\d:\d\d:\d\d megaloc_sfm\.[\w.]+ (INFO|WARNING)\] ")


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    """8 frames of the Lund walk, sequential pairs, global mapper, SIFT at 640 px."""
    out = tmp_path_factory.mktemp("lund_reference")
    conf = {
        "retrieval": "sequential",
        "features": {"max_image_size": 640, "num_threads": int(PYCOLMAP_THREADS)},
        "mapping": {"mapper": "global", "num_threads": int(PYCOLMAP_THREADS)},
    }
    sfm.main(conf, data_dir / "lund" / "images", out, image_list=REFERENCE)
    assert json.loads((out / "summary.json").read_text())["registered"] == 8
    return out


def _queries(root: Path, data_dir: Path, webp: bool) -> Path:
    """Frames 4 and 6 as queries (they are in the reference: they localize), and with
    ``webp`` frame 5 as ``a.webp``, first in name order."""
    qdir = copy_images(root, {"b.jpg": "lund/images/04.jpg", "c.jpg": "lund/images/06.jpg"})
    if webp:
        with Image.open(data_dir / "lund/images/05.jpg") as im:
            im.save(qdir / "a.webp")
    return qdir


def test_an_unreadable_query_fails_alone(
    reference: Path, data_dir: Path, tmp_path: Path, fill_rule_model: object
) -> None:
    qdir = _queries(tmp_path / "q", data_dir, webp=True)
    if pycolmap.Bitmap.read(str(qdir / "a.webp"), False) is not None:
        pytest.skip(f"pycolmap {pycolmap.__version__} reads WebP")
    out = tmp_path / "poses.txt"
    images = data_dir / "lund" / "images"
    localize.main(CONF, reference / "sfm", images, qdir, out, model=fill_rule_model)
    log = json.loads(localize.log_path(out).read_text())
    assert log["summary"]["queries"] == 3 and log["summary"]["failed"] == ["a.webp"]
    failed = log["queries"]["a.webp"]
    assert failed["success"] is False and failed["fallback"] is False
    assert ".webp images" in failed["reason"] and "JPEG or PNG" in failed["reason"]
    assert len(failed["retrieved"]) == 8  # MegaLoc read it: only SIFT could not
    # the queries after it were localized and their poses written
    assert sorted(read_poses(out)) == ["b.jpg", "c.jpg"]
    assert all(log["queries"][n]["success"] for n in ("b.jpg", "c.jpg"))

    # with --fallback top1 it gets the pose of its top-1 reference image, like any failure
    out2 = tmp_path / "top1.txt"
    conf = {**CONF, "fallback": "top1"}
    localize.main(conf, reference / "sfm", images, qdir, out2, model=fill_rule_model)
    entry = json.loads(localize.log_path(out2).read_text())["queries"]["a.webp"]
    assert entry["fallback"] is True and "a.webp" in read_poses(out2)


@pytest.mark.parametrize("terminal", [False, True])
def test_progress_and_log_lines_do_not_mix(
    reference: Path,
    data_dir: Path,
    tmp_path: Path,
    fill_rule_model: object,
    monkeypatch: pytest.MonkeyPatch,
    terminal: bool,
) -> None:
    qdir = _queries(tmp_path / "q", data_dir, webp=False)
    stream = Terminal() if terminal else io.StringIO()
    cli_logging(monkeypatch, stream)
    out = tmp_path / "poses.txt"
    images = data_dir / "lund" / "images"
    localize.main(CONF, reference / "sfm", images, qdir, out, model=fill_rule_model)
    text = stream.getvalue()
    ours = [s for line in text.split("\n") for s in line.split("\r") if "megaloc_sfm." in s]
    assert any("b.jpg: intrinsics from" in s for s in ours)
    # every log line starts a line of its own, in the CLI's format (no bar in front of it)
    assert ours and all(LOG_LINE.match(s) for s in ours), text
    if terminal:
        assert "localize: 100%" in text  # the bar is drawn, apart from the log lines
    else:
        assert "\r" not in text and "localize:" not in text  # no bar in a log file


# -- a query MegaLoc cannot describe fails alone; a run that poses no query exits 1 -----------


def _truncate(path: Path, source: Path) -> None:
    """``path``: the first third of the JPEG ``source`` (Pillow: "image file is truncated")."""
    data = source.read_bytes()
    path.write_bytes(data[: len(data) // 3])


def test_a_query_megaloc_cannot_describe_fails_alone(
    reference: Path,
    data_dir: Path,
    tmp_path: Path,
    fill_rule_model: object,
    caplog: pytest.LogCaptureFixture,
) -> None:
    qdir = _queries(tmp_path / "q", data_dir, webp=False)
    _truncate(qdir / "5_trunc.jpg", data_dir / "lund/images/05.jpg")
    out = tmp_path / "poses.txt"
    images = data_dir / "lund" / "images"
    with caplog.at_level(logging.INFO, logger="megaloc_sfm"):
        localize.main(CONF, reference / "sfm", images, qdir, out, model=fill_rule_model)
    log = json.loads(localize.log_path(out).read_text())
    assert log["summary"]["queries"] == 3 and log["summary"]["failed"] == ["5_trunc.jpg"]
    entry = log["queries"]["5_trunc.jpg"]
    assert entry["success"] is False and entry["retrieved"] == [] and entry["fallback"] is False
    assert entry["reason"].startswith("MegaLoc could not describe it: cannot read image ")
    assert "5_trunc.jpg" in entry["reason"] and "truncated" in entry["reason"]
    assert sorted(read_poses(out)) == ["b.jpg", "c.jpg"]  # the others were localized
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert any(m.startswith("5_trunc.jpg: failed, MegaLoc could not describe") for m in warned)

    # the only query: nothing to retrieve for, the outputs still written
    alone = tmp_path / "alone"
    alone.mkdir()
    (qdir / "5_trunc.jpg").rename(alone / "5_trunc.jpg")
    out2 = tmp_path / "alone.txt"
    localize.main(CONF, reference / "sfm", images, alone, out2, model=fill_rule_model)
    log = json.loads(localize.log_path(out2).read_text())
    assert log["summary"]["failed"] == ["5_trunc.jpg"] and out2.read_text() == ""


def test_a_reference_image_megaloc_cannot_describe_stops_the_run(
    reference: Path, data_dir: Path, tmp_path: Path, fill_rule_model: object
) -> None:
    """The reference images are the map: one that cannot be described is an error naming it,
    before any query is localized and with no output written."""
    from megaloc_sfm.errors import UserError

    ref = tmp_path / "ref"
    shutil.copytree(reference, ref)  # its descriptor cache is this copy's
    images = copy_images(tmp_path / "images", {n: f"lund/images/{n}" for n in REFERENCE})
    _truncate(images / "03.jpg", data_dir / "lund/images/03.jpg")
    qdir = _queries(tmp_path / "q", data_dir, webp=False)
    out = tmp_path / "poses.txt"
    with pytest.raises(UserError, match=r"could not describe 1 reference image\(s\) of .*03\.jpg"):
        localize.main(CONF, ref / "sfm", images, qdir, out, model=fill_rule_model)
    assert not out.exists() and not localize.log_path(out).exists()


def test_a_run_that_localizes_no_query_exits_1_after_its_outputs(
    reference: Path,
    data_dir: Path,
    tmp_path: Path,
    fill_rule_weights: Path,
    capsys: pytest.CaptureFixture[str],
    caplog: pytest.LogCaptureFixture,
) -> None:
    """--min-inliers above any count: each query's line says why it failed, the outputs are
    written (an empty poses.txt, every reason in the log), then one error line, exit 1."""
    from megaloc_sfm.cli import localize as localize_cli

    qdir = _queries(tmp_path / "q", data_dir, webp=False)
    _truncate(qdir / "5_trunc.jpg", data_dir / "lund/images/05.jpg")
    out = tmp_path / "poses.txt"
    argv = ["--reference", str(reference / "sfm"), "--reference-images"]
    argv += [str(data_dir / "lund" / "images"), "--queries", str(qdir), "--output", str(out)]
    argv += ["--num", "8", "--min-inliers", "100000", "--weights", str(fill_rule_weights)]
    argv += ["--set", "descriptors.preset=megaloc-max224", "descriptors.conf.device=cpu"]
    with caplog.at_level(logging.INFO, logger="megaloc_sfm"):
        assert localize_cli.main(argv) == 1
    err = capsys.readouterr().err
    line = "megaloc-localize: error: no query of 3 was localized (5_trunc.jpg: MegaLoc could"
    assert line in err and "Traceback" not in err, err
    assert "inliers < min_inliers 100000" in err and str(localize.log_path(out)) in err
    assert out.is_file() and out.read_text() == ""
    log = json.loads(localize.log_path(out).read_text())
    assert log["summary"]["localized"] == 0 and len(log["summary"]["failed"]) == 3
    for name in ("b.jpg", "c.jpg"):
        entry = log["queries"][name]
        assert entry["inliers"] > 0
        assert entry["reason"] == f"{entry['inliers']} inliers < min_inliers 100000"
        said = f"{entry['inliers']} inliers, failed: {entry['reason']}"
        assert any(r.getMessage().startswith(f"{name}: intrinsics from") and
                   r.getMessage().endswith(said) for r in caplog.records)  # fmt: skip
