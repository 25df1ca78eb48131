"""One megaloc-sfm run per outputs folder: the folder's lock (4 small Sacre Coeur photos).

The lock is held here with ``fcntl`` directly, as another process would hold it.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import SMALL_SFM_NAMES, copy_images
from conftest import run_small_sfm as _run

from megaloc_sfm.colmap.state import StageState

NAMES = SMALL_SFM_NAMES
LOCK = ".megaloc-sfm.lock"


@contextlib.contextmanager
def _held(folder: Path, shared: bool = False) -> Iterator[Path]:
    """The folder's lock, held by this (test) process as another run would hold it."""
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / LOCK
    with open(path, "ab") as f:
        fcntl.flock(f.fileno(), (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
        yield path


def _free(path: Path) -> bool:
    """Whether nobody holds the lock ``path``."""
    with open(path, "ab") as f:
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return False
    return True


def _one_line(err: str) -> str:
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    return err.strip()


def test_a_second_run_is_refused_before_it_writes(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The report's repro: a second run on a folder whose first run is past the descriptors
    stage rebuilt database.db under it. Now it is refused, on a new folder as on a done one,
    without writing anything; once the first ends, the same command goes on."""
    out = tmp_path / "out"
    with _held(out) as lock:
        assert _run(small_images, out) == 1
        err = _one_line(capsys.readouterr().err)
        assert (
            f"another megaloc-sfm is writing {out} (lock {lock}); wait for it to finish or "
            "choose another --outputs"
        ) in err
        assert sorted(p.name for p in out.iterdir()) == [LOCK]  # nothing written
    assert _run(small_images, out) == 0
    assert _free(out / LOCK)  # released when the run ended
    before = {p.name: p.stat().st_mtime_ns for p in out.iterdir()}
    with _held(out):
        assert _run(small_images, out) == 1
        assert "another megaloc-sfm is writing" in _one_line(capsys.readouterr().err)
    assert {p.name: p.stat().st_mtime_ns for p in out.iterdir()} == before
    for name in ("stages.json.tmp", "stages.json.12345.tmp"):  # killed writers' leftovers
        (out / name).write_text("{}")
    assert _run(small_images, out) == 0
    assert not list(out.glob("*.tmp"))  # removed once the run holds the lock
    skipped = json.loads((out / "summary.json").read_text())["skipped"]
    assert skipped == ["pairs", "features", "matching", "mapping"]


def test_a_run_is_refused_while_localize_reads_the_model(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    with _held(out, shared=True) as lock:
        assert _run(small_images, out) == 1
        err = _one_line(capsys.readouterr().err)
        assert f"a megaloc-localize (or megaloc-extend) is reading {out} (lock {lock})" in err
    assert sorted(p.name for p in out.iterdir()) == [LOCK]


def test_the_lock_is_released_when_a_run_fails(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A run that stops with an error (here no model: --min-registered too high) lets go."""
    out = tmp_path / "out"
    assert _run(small_images, out, "--min-registered", "9") == 1
    assert "fewer than --min-registered 9" in capsys.readouterr().err
    assert _free(out / LOCK)


def test_a_forked_child_does_not_keep_the_lock(tmp_path: Path) -> None:
    """DataLoader workers are forked while the lock is held; when the run ends (or is killed),
    a worker still alive must not keep the next run out."""
    from megaloc_sfm.colmap.folder_lock import hold_outputs

    started_r, started_w = os.pipe()  # the child says it runs
    release_r, release_w = os.pipe()  # the parent lets it end (EOF once closed)
    pid = -1
    try:
        with hold_outputs(tmp_path) as lock:
            pid = os.fork()
            if pid == 0:  # the child: alive until the parent has checked the lock
                try:
                    os.close(started_r)
                    os.close(release_w)
                    os.write(started_w, b"1")
                    os.read(release_r, 1)
                finally:
                    os._exit(0)
            os.close(started_w)
            os.close(release_r)
            # fork has returned in the child, so its at-fork handlers have run
            assert os.read(started_r, 1) == b"1"
            assert not _free(lock)  # the parent holds it
        assert _free(lock)  # the parent let go, and the child, still waiting, holds no copy
        assert os.waitpid(pid, os.WNOHANG) == (0, 0)  # still running
    finally:
        os.close(release_w)
        os.close(started_r)
        if pid > 0:
            os.waitpid(pid, 0)


def test_a_run_that_got_the_lock_late_reads_the_state_again(
    small_images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A run that checked the folder while another one finished must not write the other's
    record of stages.json over with what it read before."""
    from megaloc_sfm.colmap import folder_lock, sfm

    out = tmp_path / "out"
    real = folder_lock.hold_outputs

    @contextlib.contextmanager
    def late(folder: Path) -> Iterator[Path]:
        state = StageState(folder)  # the other run, ending while this one checked
        state.set_note("from_the_other_run", {"kept": True})
        with real(folder) as lock:
            yield lock

    monkeypatch.setattr(sfm, "hold_outputs", late)
    assert _run(small_images, out, "--min-registered", "3") == 0
    assert StageState(out).note("from_the_other_run") == {"kept": True}


def test_stages_json_is_written_through_a_file_of_its_own(tmp_path: Path) -> None:
    """Two processes once shared stages.json.tmp: one's rename could publish the other's
    half-written record. Another process's temporary file is left alone."""
    other = tmp_path / "stages.json.tmp"
    other.write_text("another process's half-written record")
    state = StageState(tmp_path)
    state.mark("pairs", "k1")
    assert other.read_text() == "another process's half-written record"
    assert StageState(tmp_path).is_done("pairs", "k1", [])
    assert sorted(p.name for p in tmp_path.iterdir()) == ["stages.json", "stages.json.tmp"]


def test_the_lock_file_is_neither_an_image_nor_a_foreign_output(
    small_images: Path, tmp_path: Path
) -> None:
    """A folder inside --images that holds a lock (a run killed before it wrote stages.json)
    is an outputs folder: its files are left out of the scan; the lock is no foreign file."""
    from megaloc_sfm.colmap.sfm import scan_images

    images = copy_images(tmp_path / "images", {n: f"sacre_coeur/{n}" for n in NAMES[:3]})
    killed = images / "killed-run"
    copy_images(killed, {"sfm-topdown.jpg": f"sacre_coeur/{NAMES[3]}"})
    (killed / LOCK).write_bytes(b"")
    names = scan_images(images, tmp_path / "elsewhere")
    assert names == sorted(NAMES[:3])
    out = tmp_path / "out"
    out.mkdir()
    (out / LOCK).write_bytes(b"")
    assert _run(small_images, out, "--min-registered", "3") == 0
