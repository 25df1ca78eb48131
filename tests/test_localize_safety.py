"""megaloc-localize never loses the user's files, and never reads a reference being rebuilt.

The reference is a synthetic pycolmap model in megaloc-sfm's layout (no photos); a run that
gets past every check stops at the missing weights (exit status 2), which shows it was let
through. The weights file does not exist, so no model is ever loaded here.
"""

from __future__ import annotations

import contextlib
import fcntl
import json
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest
from conftest import write_h5

from megaloc_sfm.cli import localize as localize_cli
from megaloc_sfm.colmap import localize
from megaloc_sfm.colmap import pose_eval as pe

ROOT = Path(__file__).resolve().parents[1]
PHOTO = ROOT / "data" / "sacre_coeur" / "02928139_3448003521.jpg"
LOCK = ".megaloc-sfm.lock"


@pytest.fixture
def reference(synthetic_reference: Path) -> Path:
    """conftest's synthetic 3-view model (``sfm/`` beside ``database.db``)."""
    return synthetic_reference


def _localize(reference: Path, output: Path, *extra: str) -> int:
    return localize_cli.main(
        ["--reference", str(reference), "--reference-images", str(reference.parent),
         "--queries", str(PHOTO), "--output", str(output),
         "--weights", str(reference.parent / "nowhere.safetensors"), *extra]
    )  # fmt: skip


def _one_line(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    return err


def _let_through(capsys: pytest.CaptureFixture[str]) -> None:
    """The run got past every check, to the weights it would load."""
    err = capsys.readouterr().err
    assert "nowhere.safetensors" in err and "exists" not in err, err


# -- the reference folder that megaloc-sfm may be rebuilding (report item 2) -------------------


@pytest.mark.parametrize("via_db", [False, True])
def test_a_reference_megaloc_sfm_is_writing_is_refused(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], via_db: bool
) -> None:
    """The report: megaloc-localize read a model and database that a megaloc-sfm was
    rebuilding. While that run holds its folder's lock, localize refuses in one line."""
    folder = reference.parent
    out = tmp_path / "run" / "poses.txt"
    extra = ["--reference-db", str(folder / "database.db")] if via_db else []
    ref = reference
    if via_db:  # a copy of the model elsewhere, the database still in the outputs folder
        ref = tmp_path / "copy" / "model"
        ref.mkdir(parents=True)
        pycolmap.Reconstruction(reference).write(ref)
    with open(folder / LOCK, "ab") as lock:
        fcntl.flock(lock.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        assert _localize(ref, out, *extra) == 1
        err = _one_line(capsys)
    assert f"megaloc-sfm is writing {folder}" in err and f"(lock {folder / LOCK})" in err
    assert "wait for it to finish" in err
    assert not out.parent.exists()
    assert _localize(ref, out, *extra) == 2  # once it is done, the same command goes on
    _let_through(capsys)


def test_a_folder_without_a_lock_file_is_read_as_before(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert _localize(reference, tmp_path / "poses.txt") == 2
    _let_through(capsys)
    assert not (reference.parent / LOCK).exists()  # nothing written into the reference


# -- a user's descriptor file where localize keeps its caches (report item 7) ----------------


class ReachedError(Exception):
    """Raised where the run would retrieve: every descriptor cache was dealt with."""


@pytest.fixture
def extractions(monkeypatch: pytest.MonkeyPatch) -> list[tuple[str, bool]]:
    """megaloc_sfm.extract.run replaced by one that writes a descriptor per name (ones) and
    records ``(file name, overwrite)``; the run stops where it would retrieve."""
    from types import SimpleNamespace

    from megaloc_sfm import extract

    calls: list[tuple[str, bool]] = []

    def run(conf, image_dir, output, *, image_list, overwrite, **_):
        calls.append((Path(output).name, overwrite))
        if overwrite:
            Path(output).unlink(missing_ok=True)
        _descriptor_file(Path(output), conf, names=image_list)
        return SimpleNamespace(failed={})

    def stop(*_, **__):
        raise ReachedError

    monkeypatch.setattr(extract, "run", run)
    monkeypatch.setattr(localize, "retrieve", stop)
    return calls


def _descriptor_file(path: Path, preset, names=("image000001.png",), **extra: str) -> Path:
    """A descriptor file with the attributes megaloc-extract gives it for ``preset``."""
    from megaloc_sfm.extract_conf import get_conf
    from megaloc_sfm.extract_env import file_attrs

    write_h5(path, {n: np.ones(8448, np.float32) for n in names})
    with h5py.File(path, "a") as fd:
        for key, value in {**file_attrs(get_conf(preset), None), **extra}.items():
            fd.attrs[key] = value
    return path


def _localize_with(reference: Path, output: Path, preset: str, overwrite: bool = False) -> None:
    """megaloc-localize with a stand-in model (never called: extraction is replaced)."""
    conf = {"descriptors": {"preset": preset, "conf": {}}}
    localize.main(conf, reference, reference.parent, PHOTO, output, model=object(),
                  overwrite=overwrite)  # fmt: skip


@pytest.mark.parametrize("where", ["model folder", "beside --output"])
def test_a_users_descriptor_file_is_not_replaced_without_overwrite(
    reference: Path, tmp_path: Path, extractions: list, where: str
) -> None:
    """The report's repro: the user's own megaloc-extract file (another preset), kept as
    global-feats-megaloc.h5 with the model, was started anew without --overwrite (and so
    was a file named like the query cache beside --output)."""
    from megaloc_sfm.errors import UserError

    out = tmp_path / "run" / "poses.txt"
    if where == "model folder":
        mine = reference / "global-feats-megaloc.h5"
    else:
        mine = out.with_name("poses-queries-global-feats-megaloc.h5")
        mine.parent.mkdir()
    _descriptor_file(mine, "megaloc-168")
    before = mine.read_bytes()
    with pytest.raises(UserError) as err:
        _localize_with(reference, out, "megaloc-224")
    msg = str(err.value)
    assert len(msg.splitlines()) == 1
    assert f"{mine} was not written by megaloc-localize" in msg, msg
    assert "preprocessing.resize: 168 in the file, 224 now" in msg, msg
    assert "pass --overwrite to replace it, or move it away" in msg
    assert mine.read_bytes() == before and (mine.name, True) not in extractions
    with pytest.raises(ReachedError):  # --overwrite replaces it
        _localize_with(reference, out, "megaloc-224", overwrite=True)
    assert (mine.name, True) in extractions


def test_its_own_cache_is_still_started_anew(
    reference: Path, tmp_path: Path, extractions: list
) -> None:
    """A cache that megaloc-localize created (its attribute, or the mark of a creation that
    was cut short) is its own: made otherwise, it is started anew, as before."""
    from megaloc_sfm.io.h5 import read_attrs

    out = tmp_path / "poses.txt"
    with pytest.raises(ReachedError):  # both caches created, and marked as this command's
        _localize_with(reference, out, "megaloc-168")
    ref_cache = reference / "global-feats-megaloc.h5"
    q_cache = tmp_path / "poses-queries-global-feats-megaloc.h5"
    assert extractions == [(ref_cache.name, False), (q_cache.name, False)]
    for cache in (ref_cache, q_cache):
        assert read_attrs(cache)["created_for"] == "megaloc-localize"
    assert not list(tmp_path.rglob("*creating"))
    with pytest.raises(ReachedError):  # another preset: both started anew, no --overwrite needed
        _localize_with(reference, out, "megaloc-224")
    assert extractions[2:] == [(ref_cache.name, True), (q_cache.name, True)]
    q_cache.unlink()  # a creation cut short: the file is there, its mark beside it
    _descriptor_file(q_cache, "megaloc-224")
    q_cache.with_name(q_cache.name + ".megaloc-localize-creating").write_text("")
    with pytest.raises(ReachedError):
        _localize_with(reference, out, "megaloc-168")
    assert extractions[4:] == [(ref_cache.name, True), (q_cache.name, True)]


def test_a_cache_is_marked_once_it_exists(tmp_path: Path) -> None:
    """The mark of a cache being created becomes the file's attribute once the file exists."""
    from megaloc_sfm.colmap.localize_descriptors import _creating, _settle, created_here
    from megaloc_sfm.io.h5 import read_attrs

    cache = _descriptor_file(tmp_path / "c.h5", "megaloc-168")
    assert not created_here(cache)
    _creating(cache).write_text("")
    assert created_here(cache)
    _settle(cache)
    assert not _creating(cache).exists() and created_here(cache)
    assert read_attrs(cache)["created_for"] == "megaloc-localize"
    later = tmp_path / "not-yet.h5"  # cut short before the file was written: the mark stays
    _creating(later).write_text("")
    _settle(later)
    assert _creating(later).exists() and created_here(later)
    _descriptor_file(later, "megaloc-168")  # the next run's fold writes it
    _settle(later)
    assert not _creating(later).exists() and read_attrs(later)["created_for"] == "megaloc-localize"


# -- poses.txt and poses_log.json always from one run (report item 8) ------------------------


def _log(output: Path, run: str) -> dict:
    summary = {"queries": 1, "localized": 1, "failed": [], "conf_key": run, "poses": output.name}
    return {"summary": summary, "queries": {"q.jpg": {"success": True}}}


def test_a_log_left_without_its_poses_does_not_block_the_rerun(
    reference: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A run killed between its two files left one of them; the plain rerun was refused.
    A log of this command without its poses is an unfinished run's: the rerun replaces it."""
    out = tmp_path / "poses.txt"
    localize.log_path(out).write_text(json.dumps(_log(out, "killed")))
    assert _localize(reference, out) == 2
    _let_through(capsys)
    # what no run of this command left is still refused: another file named like its log...
    localize.log_path(out).write_text('{"my": "notes"}')
    assert _localize(reference, out) == 1
    assert f"{localize.log_path(out)} exists; pass --overwrite" in _one_line(capsys)
    # ... and poses, whatever stands beside them
    localize.log_path(out).unlink()
    pe.write_poses(out, {})
    assert _localize(reference, out) == 1
    assert f"{out} exists; pass --overwrite" in _one_line(capsys)


def test_poses_never_stand_beside_another_runs_log(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """--overwrite over an earlier run, stopped at each step of the writing: what is left is
    the earlier pair, or a log without poses, or the new pair; never poses of one run beside
    the log of another."""
    out = tmp_path / "poses.txt"
    new_poses = {"q.jpg": (np.array([1.0, 0, 0, 0]), np.array([1.0, 2, 3]))}
    real = Path.replace
    for stop in range(3):
        pe.write_poses(out, {})  # the earlier run: no pose, its log says "old"
        localize.log_path(out).write_text(json.dumps(_log(out, "old")))

        def replace(self: Path, target: Path, stop: int = stop, calls: list = []) -> Path:  # noqa: B006
            if not self.name.endswith(".tmp.tmp"):  # write_poses' own temporary file
                if len(calls) == stop:
                    raise KeyboardInterrupt
                calls.append(self)
            return real(self, target)

        monkeypatch.setattr(Path, "replace", replace)
        with contextlib.suppress(KeyboardInterrupt):
            localize.write_outputs(out, new_poses, _log(out, "new"))
        monkeypatch.undo()
        run = json.loads(localize.log_path(out).read_text())["summary"]["conf_key"]
        if out.exists():
            assert (run, list(pe.read_poses(out))) in (("old", []), ("new", ["q.jpg"])), stop
        if not out.exists():
            localize.check_outputs_free(out)  # what is left lets the plain rerun go on
        assert sorted(p.name for p in tmp_path.iterdir() if "tmp" in p.name) == []
    assert run == "new" and list(pe.read_poses(out)) == ["q.jpg"]
