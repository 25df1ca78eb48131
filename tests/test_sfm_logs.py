"""What megaloc-sfm logs: pycolmap's log files across reruns, and the outputs folders it skips."""

from __future__ import annotations

import json
import logging
import uuid
from pathlib import Path

import pycolmap
import pytest
from conftest import SMALL_SFM_NAMES, copy_images
from conftest import run_small_sfm as _run

from megaloc_sfm.colmap.sfm import scan_images
from megaloc_sfm.io.images import ImageListError

NAMES = SMALL_SFM_NAMES


def _logs(out: Path) -> set[str]:
    return {p.name for p in out.glob("pycolmap-*")}


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def _log_elsewhere(folder: Path) -> None:
    """What other pycolmap work in this process may do: send glog's log to another folder
    (a new one each time: glog cannot reopen a file name of the same second)."""
    folder.mkdir(parents=True, exist_ok=True)
    pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(folder / "glog-"))
    pycolmap.logging.info("some other pycolmap work")


def test_reruns_keep_the_log_each_stage_was_built_with(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A rerun that skips every stage writes no pycolmap log, and summary.json still names
    the log of the run that built the model; a rerun of mapping alone adds one log, named
    for mapping only."""
    images = copy_images(tmp_path / "photos", {n: f"sacre_coeur/{n}" for n in NAMES})
    out = tmp_path / "out"
    assert _run(images, out) == 0, capsys.readouterr().err
    (first,) = _logs(out)
    assert "Feature extraction" in (out / first).read_text()
    assert _summary(out)["pycolmap_log"] == first

    _log_elsewhere(tmp_path / "other1")  # so that a new log in out would get a new file
    assert _run(images, out) == 0
    s = _summary(out)
    assert s["skipped"] == ["pairs", "features", "matching", "mapping"]
    assert _logs(out) == {first}, "a rerun that did nothing left a pycolmap log"
    assert s["pycolmap_log"] == first
    built = {"features": first, "matching": first, "mapping": first}
    assert s["pycolmap_logs"] == built

    _log_elsewhere(tmp_path / "other2")
    assert _run(images, out, "--set", "mapping.seed=1") == 0
    s = _summary(out)
    assert s["skipped"] == ["pairs", "features", "matching"]
    (second,) = _logs(out) - {first}
    assert s["pycolmap_logs"] == {**built, "mapping": second}
    assert s["pycolmap_log"] == second  # the run that built the model
    text = (out / second).read_text()
    assert "Loading database" in text and "Feature extraction" not in text


def test_scan_names_the_outputs_folders_it_leaves_out(
    tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """The log names the outputs folders found inside --images, not --outputs elsewhere."""
    images = copy_images(tmp_path / "photos", {n: f"sacre_coeur/{n}" for n in NAMES[:2]})
    old = images / "old_run"  # an earlier run's outputs folder: it holds a stages.json
    old.mkdir()
    (old / "stages.json").write_text("{}")
    (old / "sfm-topdown.png").write_bytes((images / NAMES[0]).read_bytes())
    elsewhere = tmp_path / "elsewhere"
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.colmap.sfm"):
        assert scan_images(images, elsewhere) == NAMES[:2]
    (message,) = [r.getMessage() for r in caplog.records if "out of the images" in r.getMessage()]
    assert f"outputs folder(s) {old} out of the images: old_run/sfm-topdown.png" in message
    assert str(elsewhere) not in message

    # --outputs inside --images: both it and the earlier run's folder are named
    mine = images / "mine"
    mine.mkdir()
    (mine / "sfm-topdown.png").write_bytes((images / NAMES[0]).read_bytes())
    caplog.clear()
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.colmap.sfm"):
        assert scan_images(images, mine) == NAMES[:2]
    (message,) = [r.getMessage() for r in caplog.records if "out of the images" in r.getMessage()]
    assert f"leaving 2 file(s) in megaloc-sfm outputs folder(s) {mine}, {old} out of" in message

    # nothing but outputs: the error names the folder, not --outputs
    only = copy_images(tmp_path / "only", {"run/a.jpg": f"sacre_coeur/{NAMES[0]}"})
    (only / "run" / "stages.json").write_text("{}")
    with pytest.raises(ImageListError, match=rf"outputs folder \({only / 'run'}\)"):
        scan_images(only, elsewhere)


def glog_elsewhere(folder: Path) -> None:
    """Point glog's WARNING and ERROR files at ``folder`` (as its default does at $TMPDIR)."""
    folder.mkdir(parents=True, exist_ok=True)
    for level in (pycolmap.logging.WARNING, pycolmap.logging.ERROR):
        pycolmap.logging.set_log_destination(level, str(folder / f"glog-{int(level)}-"))


def glog_text(folder: Path) -> str:
    return "".join(p.read_text(errors="replace") for p in sorted(folder.glob("glog-*")))


def test_pycolmap_warnings_go_to_the_outputs_log_alone(tmp_path: Path) -> None:
    """glog writes each WARNING and ERROR into per-level files too (by default in $TMPDIR);
    while megaloc-sfm's log is open, they go to the outputs log alone (a run left three
    files in /tmp before)."""
    from megaloc_sfm.colmap.runner import ColmapLog, glog_files_off

    out, elsewhere = tmp_path / "out", tmp_path / "elsewhere"
    out.mkdir()
    glog_elsewhere(elsewhere)
    message = f"megaloc-sfm test warning {uuid.uuid4().hex}"
    try:
        with ColmapLog(out):
            pycolmap.logging.warning(message)
            pycolmap.logging.error(message)
    finally:
        glog_files_off()
    assert message not in glog_text(elsewhere)
    (log,) = out.glob("pycolmap-*")
    assert log.read_text().count(message) == 2


def test_pycolmap_work_from_python_leaves_no_glog_file(tmp_path: Path) -> None:
    """sfm.main and localize.main run pycolmap under PycolmapStderr, which turns glog's
    per-level files off too: a library caller's $TMPDIR gets none."""
    from megaloc_sfm.colmap.runner import PycolmapStderr, glog_files_off

    glog_elsewhere(tmp_path / "elsewhere")
    message = f"megaloc-sfm test warning {uuid.uuid4().hex}"
    try:
        with PycolmapStderr():
            pycolmap.logging.warning(message)
    finally:
        glog_files_off()
    assert message not in glog_text(tmp_path / "elsewhere")
