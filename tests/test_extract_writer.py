"""The crash-safe descriptor writer alone (no model: fast): SIGKILL at random moments,
an interrupted fold, a second writer, a file that is not HDF5, replaced names."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import hloc_names

from megaloc_sfm.extract_io import journal_dir
from megaloc_sfm.io.h5 import read_descriptors

ROOT = Path(__file__).resolve().parents[1]


# --- the crash-safe writer, killed for real at random moments (no model: fast) ----------------

WRITER_SCRIPT = """
import sys, numpy as np
from pathlib import Path
from megaloc_sfm.extract_io import DescriptorWriter

DIM = 2048
out, n = Path(sys.argv[1]), int(sys.argv[2])
names = [f"d{i // 10}/img{i:03d}.jpg" for i in range(n)]
writer = DescriptorWriter(out, {"model": "megaloc", "preprocessing": "{}"}, fold_every=3)
done = writer.open()
print("opened", flush=True)
todo = [x for x in names if x not in done]
for s in range(0, len(todo), 2):
    batch = todo[s : s + 2]
    desc = np.stack([np.random.default_rng(names.index(x)).standard_normal(DIM) for x in batch])
    writer.add(batch, desc.astype(np.float32), np.array([[names.index(x), 1] for x in batch]))
writer.close()
print("finished")
"""


def _expected(name: str) -> np.ndarray:
    i = int(name.rsplit("img", 1)[1][:3])
    return np.random.default_rng(i).standard_normal(2048).astype(np.float32)


def _check_consistent(out: Path) -> list[str]:
    if not out.exists():
        return []
    names, desc = read_descriptors(out)  # a readable file, whole descriptors only
    for n, d in zip(names, desc, strict=True):
        np.testing.assert_array_equal(d, _expected(n))
    return names


def test_writer_survives_sigkill_at_random_moments(tmp_path: Path) -> None:
    script = tmp_path / "writer.py"
    script.write_text(WRITER_SCRIPT)
    out, n = tmp_path / "w.h5", 400
    rng = np.random.default_rng(0)
    kills = 0
    for _ in range(6):
        proc = subprocess.Popen(
            [sys.executable, str(script), str(out), str(n)],
            cwd=ROOT,
            stdout=subprocess.PIPE,
            text=True,
        )
        assert proc.stdout.readline().startswith("opened")
        time.sleep(float(rng.uniform(0.0, 0.3)))
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
            kills += 1
        proc.wait()
        _check_consistent(out)
    assert kills >= 3  # most runs were interrupted
    done = subprocess.run(
        [sys.executable, str(script), str(out), str(n)], cwd=ROOT, capture_output=True, text=True
    )
    assert done.returncode == 0 and "finished" in done.stdout, done.stderr
    names = _check_consistent(out)
    assert len(names) == n and not journal_dir(out).exists()
    with h5py.File(out, "r") as fd:
        assert fd["d3/img031.jpg/image_size"][()].tolist() == [31, 1]


def test_writer_interrupted_inside_a_fold(tmp_path: Path, monkeypatch) -> None:
    from megaloc_sfm import extract_io
    from megaloc_sfm.extract_io import DescriptorWriter

    out = tmp_path / "w.h5"
    attrs = {"model": "megaloc", "preprocessing": "{}"}
    w = DescriptorWriter(out, attrs, fold_every=10**6)
    assert w.open() == set()
    names = [f"d0/img{i:03d}.jpg" for i in range(4)]
    w.add(names[:2], np.stack([_expected(x) for x in names[:2]]), np.zeros((2, 2)))
    w.fold()
    w.add(names[2:], np.stack([_expected(x) for x in names[2:]]), np.zeros((2, 2)))
    real_replace = os.replace

    def dying_replace(src, dst):  # the process "dies" just before the rename of the fold
        if str(src).endswith("fold.h5.tmp"):
            raise KeyboardInterrupt
        real_replace(src, dst)

    monkeypatch.setattr(extract_io.os, "replace", dying_replace)
    with pytest.raises(KeyboardInterrupt):
        w.fold()
    w._release_lock()
    monkeypatch.setattr(extract_io.os, "replace", real_replace)
    assert _check_consistent(out) == names[:2]  # the old file, intact
    assert (journal_dir(out) / "fold.h5.tmp").exists()
    # also: a torn journal temp file, and journals left after a fold that was renamed
    (journal_dir(out) / "batch-00000099.npz.tmp").write_bytes(b"torn")
    kept = {p.name: p.read_bytes() for p in journal_dir(out).glob("batch-*.npz")}
    w2 = DescriptorWriter(out, attrs)
    assert w2.open() == set(names)
    for name, data in kept.items():  # journals already folded, as after a kill before unlink
        (journal_dir(out) / name).write_bytes(data)
    w2.close()
    w3 = DescriptorWriter(out, attrs)
    assert w3.open() == set(names)
    w3.close()
    assert _check_consistent(out) == names and not journal_dir(out).exists()


def test_second_writer_is_refused(tmp_path: Path) -> None:
    from megaloc_sfm.extract_io import DescriptorWriter, FileBusyError

    out = tmp_path / "w.h5"
    w = DescriptorWriter(out, {"model": "megaloc"})
    w.open()
    with pytest.raises(FileBusyError, match="another process"):
        DescriptorWriter(out, {"model": "megaloc"}).open()
    w.close()
    assert journal_dir(out).exists() is False


def test_writer_refuses_a_file_that_is_not_hdf5(tmp_path: Path) -> None:
    from megaloc_sfm.extract_io import DescriptorWriter
    from megaloc_sfm.io.h5 import DescriptorFileError

    out = tmp_path / "notes.h5"
    out.write_text("my notes\n")
    with pytest.raises(DescriptorFileError, match=r"not a readable HDF5 file \(.+\)\. Delete it"):
        DescriptorWriter(out, {"model": "megaloc"}).open()
    assert out.read_text() == "my notes\n" and not journal_dir(out).exists()


# --- QA findings -----------------------------------------------------------------------------


def test_writer_replaces_a_name_on_fold(tmp_path: Path) -> None:
    from megaloc_sfm.extract_io import DescriptorWriter

    out = tmp_path / "w.h5"
    attrs = {"model": "megaloc", "preprocessing": "{}"}
    w = DescriptorWriter(out, attrs)
    w.open()
    w.add(["a/x.jpg", "y.jpg"], np.ones((2, 4), np.float32), np.ones((2, 2)), np.ones((2, 2)))
    w.close()
    w = DescriptorWriter(out, attrs)
    assert w.open() == {"a/x.jpg", "y.jpg"}
    w.add(["a/x.jpg"], np.full((1, 4), 2, np.float32), [[5, 6]], np.array([[7, 8]]))
    w.close()
    names, desc = read_descriptors(out)
    assert names == hloc_names(out) == ["a/x.jpg", "y.jpg"]
    np.testing.assert_array_equal(desc, [[2, 2, 2, 2], [1, 1, 1, 1]])
    with h5py.File(out, "r") as fd:
        assert fd["a/x.jpg/image_size"][()].tolist() == [5, 6]
        assert dict(fd["a/x.jpg"].attrs) == {"source_size": 7, "source_mtime_ns": 8}


ATTRS = {"model": "megaloc", "preprocessing": "{}"}
NAMES3 = [f"d0/img{i:03d}.jpg" for i in range(3)]


def _journaled_writer(out: Path):
    """An open writer whose journal holds NAMES3, not yet folded."""
    from megaloc_sfm.extract_io import DescriptorWriter

    w = DescriptorWriter(out, ATTRS, fold_every=10**6)
    w.open()
    w.add(NAMES3, np.stack([_expected(x) for x in NAMES3]), np.zeros((3, 2)))
    return w


def test_a_failed_write_keeps_the_journal(tmp_path: Path, monkeypatch) -> None:
    """A disk fault while folding is an error, never "unreadable journal, redone" (data lost)."""
    from megaloc_sfm import extract_io
    from megaloc_sfm.extract_io import DescriptorWriter

    out, attrs, names = tmp_path / "w.h5", ATTRS, NAMES3
    w = _journaled_writer(out)
    real = extract_io.write_entries

    def disk_full(*args, **kwargs):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(extract_io, "write_entries", disk_full)
    with pytest.raises(OSError, match="No space left"):
        w.close()
    assert len(list(journal_dir(out).glob("batch-*.npz"))) == 1  # kept for the next run
    monkeypatch.setattr(extract_io, "write_entries", real)
    w2 = DescriptorWriter(out, attrs)
    assert w2.open() == set(names)
    w2.close()
    assert _check_consistent(out) == names


def test_overwrite_waits_for_the_lock(tmp_path: Path) -> None:
    """--overwrite deletes nothing while another run holds the file."""
    from megaloc_sfm.extract_io import DescriptorWriter, FileBusyError

    out = tmp_path / "w.h5"
    attrs = {"model": "megaloc", "preprocessing": "{}"}
    w = DescriptorWriter(out, attrs)
    w.open()
    w.add(["a.jpg"], _expected("img001.jpg")[None], np.zeros((1, 2)))
    w.fold()
    with pytest.raises(FileBusyError):
        DescriptorWriter(out, {**attrs, "preprocessing": "{1}"}, overwrite=True).open()
    assert read_descriptors(out)[0] == ["a.jpg"] and (journal_dir(out) / "lock").exists()
    w.close()
    w2 = DescriptorWriter(out, {**attrs, "preprocessing": "{1}"}, overwrite=True)
    assert w2.open() == set()  # other settings: no refusal, the old entries gone
    w2.add(["b.jpg"], _expected("img002.jpg")[None], np.zeros((1, 2)))
    w2.close()
    assert read_descriptors(out)[0] == ["b.jpg"]


def test_a_killed_runs_journal_is_folded_without_weights(tmp_path: Path, monkeypatch) -> None:
    """Resuming needs no model when the killed run had journaled every image."""
    from conftest import copy_images

    from megaloc_sfm.extract import get_conf, run
    from megaloc_sfm.extract_env import file_attrs, fingerprint
    from megaloc_sfm.extract_io import DescriptorWriter, FileBusyError

    images = copy_images(tmp_path / "images", {"a/x.jpg": "lund/images/01.jpg",
                                               "y.jpg": "lund/images/02.jpg"})  # fmt: skip
    names, out = ["a/x.jpg", "y.jpg"], tmp_path / "d.h5"
    conf = get_conf("megaloc-max224")
    desc = np.random.default_rng(0).standard_normal((2, 8448)).astype(np.float32)
    w = DescriptorWriter(out, file_attrs(conf, None), fold_every=10**6)
    w.open()
    stamps = np.array([fingerprint(images / n) for n in names])
    w.add(names, desc, np.array([[1024, 768]] * 2), stamps)
    with pytest.raises(FileBusyError):  # the killed run still holds its lock: nothing is touched
        run(conf, images, out)
    w._release_lock()  # ... and now it is gone, its journal never folded (as after SIGKILL)
    assert not _check_consistent(out) and list(journal_dir(out).glob("batch-*.npz"))
    monkeypatch.delenv("MEGALOC_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))  # no weights anywhere
    report = run(conf, images, out)
    assert report.skipped == names and not report.extracted and not report.failed
    assert not journal_dir(out).exists()
    got_names, got = read_descriptors(out)
    assert got_names == names
    np.testing.assert_array_equal(got, desc)


def test_a_full_disk_is_one_line_before_hdf5_writes(tmp_path: Path, monkeypatch) -> None:
    """HDF5 floods tracebacks (or segfaults) when the disk fills mid-write: refuse first."""
    from collections import namedtuple

    from megaloc_sfm.extract_io import DescriptorWriter
    from megaloc_sfm.io import space
    from megaloc_sfm.merge import main as merge

    out, attrs, names = tmp_path / "w.h5", ATTRS, NAMES3
    w = _journaled_writer(out)
    usage = namedtuple("usage", "total used free")
    real = space.shutil.disk_usage
    monkeypatch.setattr(space.shutil, "disk_usage", lambda p: usage(10**9, 10**9, 10_000))
    with pytest.raises(space.NoSpaceError, match=r"not enough free space in .* folding into"):
        w.close()
    assert len(list(journal_dir(out).glob("batch-*.npz"))) == 1  # kept: nothing is lost
    monkeypatch.setattr(space.shutil, "disk_usage", real)
    w2 = DescriptorWriter(out, attrs)
    assert w2.open() == set(names)  # the next run, with room, folds it
    w2.close()
    monkeypatch.setattr(space.shutil, "disk_usage", lambda p: usage(10**9, 10**9, 10_000))
    with pytest.raises(space.NoSpaceError, match="merging into"):
        merge(None, [out], tmp_path / "m.h5")
    assert not list(tmp_path.glob("m.h5*"))


def test_a_system_without_fcntl_still_gets_its_descriptors(
    tmp_path: Path, monkeypatch, caplog
) -> None:
    """Windows has no fcntl: the writer runs unlocked (with a warning) and still folds."""
    from megaloc_sfm.extract_io import DescriptorWriter

    monkeypatch.setitem(sys.modules, "fcntl", None)  # `import fcntl` raises ImportError
    out = tmp_path / "w.h5"
    w = DescriptorWriter(out, ATTRS, fold_every=10**6)
    with caplog.at_level("WARNING"):
        w.open()
    assert "no file locks here (fcntl)" in caplog.text
    w.add(NAMES3, np.stack([_expected(x) for x in NAMES3]), np.zeros((3, 2)))
    w.close()
    assert read_descriptors(out)[0] == NAMES3 and not journal_dir(out).exists()
