"""Shared fixtures: the bundled data and the fill-rule checkpoint."""

from __future__ import annotations

import hashlib
import io
import json
import os
import shutil
import socket
import tempfile
from collections.abc import Mapping
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
DATA = ROOT / "data"
PYCOLMAP_THREADS = os.environ.get("MEGALOC_TEST_THREADS", "2")
"""pycolmap threads in the reconstruction tests; COLMAP's results vary with the thread count
and from run to run with several threads, so the stress check (benchmarks/stress_sfm_tests.sh)
reruns them with other values."""


_DISK_KEY = pytest.StashKey[str]()
DISK_NEEDED_GB = 8
"""Free space the suite needs under its temporary folder at its peak (measured: 7.4 GB, the
session's checkpoints and the largest training test; each passing test's folder goes at its end)."""


def _disk_line(config: pytest.Config) -> str:
    """How much space the temporary folder has, with a warning when it is short."""
    tmp = Path(os.environ.get("PYTEST_DEBUG_TEMPROOT") or tempfile.gettempdir())
    if config.option.basetemp:
        tmp = Path(config.option.basetemp).resolve().parent
    free = shutil.disk_usage(tmp if tmp.exists() else Path.cwd()).free / 1e9
    line = f"temporary folder {tmp}: {free:.1f} GB free"
    if free < DISK_NEEDED_GB:
        line += (
            f"; WARNING: the suite needs about {DISK_NEEDED_GB} GB there (full-size checkpoints), "
            "so tests may fail with 'no space left': free some space or pass --basetemp DIR "
            "(pytest keeps that folder's files, but for the checkpoints, until the next run)"
        )
    return line


def pytest_report_header(config: pytest.Config) -> str:
    config.stash[_DISK_KEY] = line = _disk_line(config)
    return line


def pytest_terminal_summary(terminalreporter, exitstatus: int, config: pytest.Config) -> None:
    """Repeat a short-space warning after the results (``-q`` hides the header)."""
    line = config.stash.get(_DISK_KEY, None) or _disk_line(config)
    if "WARNING" in line:
        terminalreporter.write_line(line, yellow=True)


@pytest.fixture(scope="session", autouse=True)
def no_glog_files() -> None:
    """pycolmap called in this process writes no glog file in $TMPDIR (as the CLIs do), so
    that the suite leaves none there; tests of that set glog's destinations themselves."""
    from megaloc_sfm.colmap.runner import glog_files_off

    glog_files_off()


@pytest.fixture(scope="session", autouse=True)
def weights_hash_cache(tmp_path_factory: pytest.TempPathFactory):
    """The weights-hash cache of the session (its CLIs included), not the user's ~/.cache."""
    from megaloc_sfm.weights import CACHE_ENV

    before = os.environ.get(CACHE_ENV)
    os.environ[CACHE_ENV] = str(tmp_path_factory.mktemp("megaloc-cache"))
    yield Path(os.environ[CACHE_ENV])
    if before is None:
        os.environ.pop(CACHE_ENV, None)
    else:
        os.environ[CACHE_ENV] = before


@pytest.fixture(scope="session")
def data_dir() -> Path:
    """The photos and reference files shipped with the repo (see each SOURCE.txt)."""
    return DATA


@pytest.fixture(scope="session")
def fill_rule_weights(tmp_path_factory: pytest.TempPathFactory):
    """A full-size MegaLoc checkpoint (.safetensors, ~915 MB) filled by the reference fill rule,
    removed at the session's end (pytest keeps a --basetemp folder given to it)."""
    from megaloc_sfm.testing import write_fill_rule_checkpoint

    path = tmp_path_factory.mktemp("weights") / "megaloc_fill_rule.safetensors"
    yield write_fill_rule_checkpoint(path)
    path.unlink(missing_ok=True)


@pytest.fixture(scope="session")
def fill_rule_model(fill_rule_weights: Path):
    """The MegaLoc model loaded from the fill-rule checkpoint, in eval mode on the CPU."""
    from megaloc_sfm.weights import load_megaloc

    model, _ = load_megaloc(fill_rule_weights, device="cpu")
    return model


def hloc_names(path: Path) -> list[str]:
    """hloc's list_h5_names: every dataset's parent group, via visititems."""
    names = []
    with h5py.File(str(path), "r", libver="latest") as fd:

        def visit(_: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset):
                names.append(obj.parent.name.strip("/"))

        fd.visititems(visit)
    return sorted(set(names))


def copy_images(root: Path, sources: Mapping[str, str]) -> Path:
    """Copy bundled photos into ``root``: ``{name under root: path under data/}``."""
    for dst, src in sources.items():
        (root / dst).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy(DATA / src, root / dst)
    return root


def resaved_copy(src: Path, dst: Path, focal: float | None = None, size: int | None = None) -> Path:
    """A copy of the photo ``src`` with its EXIF, with another EXIF focal length (mm) or
    long side (px) if given."""
    from PIL import Image

    with Image.open(src) as im:
        exif = im.getexif()
        if focal is not None:
            exif.get_ifd(0x8769)[0x920A] = focal  # the Exif directory's FocalLength
        out = im.resize((size, size * im.height // im.width)) if size else im.copy()
    out.save(dst, exif=exif)
    return dst


def write_h5(path: Path, descs: dict[str, np.ndarray], half: bool = False) -> Path:
    """Descriptors in hloc's layout: one (nested) group per name, ``global_descriptor`` inside."""
    with h5py.File(path, "a") as f:
        for name, vec in descs.items():
            grp = f.require_group(name)
            grp.create_dataset(
                "global_descriptor", data=vec.astype(np.float16 if half else np.float32)
            )
            grp.create_dataset("image_size", data=np.array([640, 480]))
    return path


def unit(n: int, dim: int = 32, seed: int = 0) -> np.ndarray:
    x = np.random.default_rng(seed).standard_normal((n, dim)).astype(np.float32)
    return x / np.linalg.norm(x, axis=1, keepdims=True)


def tiny_model(value: float) -> torch.nn.Module:
    """A 3 -> 2 linear layer with every value ``value`` (checkpoint tests)."""
    model = torch.nn.Linear(3, 2)
    with torch.no_grad():
        model.weight.fill_(value)
        model.bias.fill_(value)
    return model


def tiny_state(step: int) -> dict:
    """A training state of iteration ``step`` for checkpoint tests."""
    return {"step": step, "optimizer": {"at": step}, "scheduler": {}, "best": None}


def train_cli_args(folders: Path, out: Path) -> list[str]:
    """megaloc-train on a folders dataset with a weights path that does not exist: every
    check must fire before the model loads."""
    return [
        "--dataset",
        f"folders:{folders}",
        "--output",
        str(out),
        "--weights",
        str(out.parent / "missing.safetensors"),
        "--device",
        "cpu",
    ]


def tiny_train_args(folders: Path, weights: Path) -> list[str]:
    """megaloc-train for 2 iterations of 2 places at 126 px on the CPU, no warm-up, no workers."""
    return [
        "--dataset", f"folders:{folders}", "--iterations", "2", "--places-per-batch", "2",
        "--image-size", "126", "--weights", str(weights), "--device", "cpu",
        "train.num_workers=0", "train.warmup=0", "train.lr=1e-4",
    ]  # fmt: skip


@pytest.fixture
def scene(tmp_path: Path):
    """12 unit 32-d descriptors of two sequences in hloc's layout: ``(tmp, names, x, h5)``."""
    names = [f"seq{s}/frame{i:03d}.jpg" for s in (1, 2) for i in range(6)]
    x = unit(len(names))
    return tmp_path, names, x, write_h5(tmp_path / "feats.h5", dict(zip(names, x, strict=True)))


SMALL_SFM_NAMES = [
    "02928139_3448003521.jpg",
    "10265353_3838484249.jpg",
    "71295362_4051449754.jpg",
    "93341989_396310999.jpg",
]
"""4 Sacre Coeur photos that register together at 640 px (the small megaloc-sfm runs)."""


@pytest.fixture(scope="module")
def small_images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A folder of the :data:`SMALL_SFM_NAMES` photos (a test file may define its own)."""
    root = tmp_path_factory.mktemp("small_images")
    return copy_images(root, {n: f"sacre_coeur/{n}" for n in SMALL_SFM_NAMES})


def run_small_sfm(images: Path | str, out: Path | str, *extra: str) -> int:
    """megaloc-sfm with exhaustive pairs, SIFT at 640 px and registration thresholds that
    take the 4 small photos in; returns the exit status."""
    from megaloc_sfm.cli import sfm as sfm_cli

    thresholds = Path(out).parent / "thresholds.yaml"
    thresholds.write_text(
        "mapping:\n  incremental:\n    mapper:\n"
        "      abs_pose_min_num_inliers: 15\n      abs_pose_min_inlier_ratio: 0.1\n"
    )
    argv = ["--images", str(images), "--outputs", str(out), "--config", str(thresholds)]
    argv += ["--retrieval", "exhaustive", "--max-image-size", "640", "--threads", PYCOLMAP_THREADS]
    return sfm_cli.main([*argv, *extra])


@pytest.fixture
def synthetic_reference(tmp_path: Path) -> Path:
    """A 3-view synthetic model in megaloc-sfm's layout (``sfm/`` beside ``database.db``)."""
    import pycolmap

    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_rigs, opts.num_cameras_per_rig, opts.num_frames_per_rig = 1, 1, 3
    opts.num_points3D = 50
    with pycolmap.Database.open(tmp_path / "database.db") as db:
        rec = pycolmap.synthesize_dataset(opts, db)
    (tmp_path / "sfm").mkdir()
    rec.write(tmp_path / "sfm")
    return tmp_path / "sfm"


def utm_name(east: float, north: float, zone: int = 33, letter: str = "U") -> str:
    """A VPR-style image name carrying UTM coordinates (``@east@north@zone@letter@lat@lon@...``)."""
    return f"@{east:.2f}@{north:.2f}@{zone}@{letter}@55.7@13.2@pano@@@@@@@.jpg"


def frame_spans(img: np.ndarray) -> tuple[int, int, list[tuple[int, int]]]:
    """``(top, bottom of the frames, [(x0, x1) of each frame])`` of a retrieval-row picture,
    found from its query frame (``viz.QUERY_COLOR``)."""
    from megaloc_sfm import viz

    query = np.all(img == viz.QUERY_COLOR, axis=-1)  # the frame, and the word "query"
    y0 = int(np.nonzero(query)[0].min())
    x = int(np.nonzero(query[y0])[0].min())
    y1 = y0 + int(np.argmin(query[y0:, x]))  # the frame's bottom edge
    framed = ~np.all(img[y0 + 1] == 255, axis=-1)
    edges = np.flatnonzero(np.diff(np.r_[0, framed.astype(int), 0]))
    return y0, y1, list(zip(edges[::2].tolist(), edges[1::2].tolist(), strict=True))


def free_port() -> int:
    """A TCP port free now on this machine (for torchrun's rendezvous: a fixed one fails
    when another test run, a CI run say, holds it)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def torchrun_env(tmp: Path, **extra: str) -> dict[str, str]:
    """The environment of a torchrun subprocess: its ``torchelastic_*`` folders in ``tmp``
    (torch makes them in $TMPDIR and leaves them), one thread per process."""
    (tmp / "tmpdir").mkdir(parents=True, exist_ok=True)
    return {**os.environ, "TMPDIR": str(tmp / "tmpdir"), "OMP_NUM_THREADS": "1", **extra}


class Terminal(io.StringIO):
    """A stderr that says it is a terminal, so that tqdm draws its bar there."""

    def isatty(self) -> bool:
        return True


def cli_logging(monkeypatch: pytest.MonkeyPatch, stream: io.StringIO) -> None:
    """The CLIs' log handler (cli.common.setup_logging) writing to ``stream`` as stderr."""
    import logging
    import sys

    from megaloc_sfm.cli import common

    monkeypatch.setattr(sys, "stderr", stream)
    monkeypatch.setattr(logging.root, "handlers", [])
    monkeypatch.setattr(logging.root, "level", logging.root.level)
    monkeypatch.setenv("HF_HUB_VERBOSITY", "error")
    common.setup_logging()


# megaloc-extend (tests/test_extend*.py): an 8-photo Sacre Coeur reference, the 2 others added
EXTEND_NEW = ("02928139_3448003521.jpg", "10265353_3838484249.jpg")
EXTEND_STAGES = ["descriptors", "pairs", "features", "matching", "mapping"]
EXTEND_SETTINGS = ["--max-image-size", "1600", "--threads", PYCOLMAP_THREADS]


def snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (the lock aside) -> SHA-1 of its bytes and its mtime."""
    return {
        str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
        + str(p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".megaloc-sfm.lock"
    }


@pytest.fixture(scope="session")
def extend_reference(
    tmp_path_factory: pytest.TempPathFactory, data_dir: Path, fill_rule_weights: Path
):
    """``(reference outputs folder, its image list)``: 8 photos, MegaLoc pairs (7 each)."""
    from megaloc_sfm.cli import sfm as sfm_cli

    root = tmp_path_factory.mktemp("extend_ref")
    names = sorted(p.name for p in (data_dir / "sacre_coeur").glob("*.jpg"))
    listed = root / "reference-images.txt"
    listed.write_text("".join(f"{n}\n" for n in names if n not in EXTEND_NEW))
    out = root / "ref"
    argv = ["--images", str(data_dir / "sacre_coeur"), "--outputs", str(out), "--image-list"]
    argv += [str(listed), "--num", "7", "--mapper", "global", "--weights", str(fill_rule_weights)]
    argv += [*EXTEND_SETTINGS, "--set", "descriptors.preset=megaloc-max224"]
    assert sfm_cli.main(argv) == 0
    assert json.loads((out / "summary.json").read_text())["registered"] == 8
    return out, listed


def run_extend(data_dir: Path, ref: Path, out: Path, weights: Path, *extra: str) -> int:
    """megaloc-extend of ``ref`` with the Sacre Coeur photos into ``out``; the exit status."""
    from megaloc_sfm.cli import extend as extend_cli

    argv = ["--reference", str(ref), "--images", str(data_dir / "sacre_coeur"), "--outputs"]
    argv += [str(out), "--weights", str(weights), "--threads", PYCOLMAP_THREADS, *extra]
    return extend_cli.main(argv)


@pytest.fixture(scope="session")
def extended(tmp_path_factory, data_dir: Path, extend_reference, fill_rule_weights: Path):
    """``(reference, extension outputs, the reference's files before)``."""
    ref, _ = extend_reference
    before = snapshot(ref)
    out = tmp_path_factory.mktemp("extended") / "out"
    assert run_extend(data_dir, ref, out, fill_rule_weights) == 0
    return ref, out, (before, snapshot(ref))


def read_database(path: Path) -> tuple[dict[str, tuple[int, int]], set[tuple[int, int]]]:
    """``({name: (image id, keypoints)}, {verified pair})`` of a database, read-only (pycolmap
    would write its schema into the reference's)."""
    from megaloc_sfm.colmap.checks import read_only_database

    with read_only_database(path) as con:
        images = {
            n: (int(i), int(k))
            for i, n, k in con.execute(
                "SELECT images.image_id, name, rows FROM images JOIN keypoints "
                "ON images.image_id = keypoints.image_id"
            )
        }
        pairs = {
            (int(p) // 2147483647, int(p) % 2147483647)
            for (p,) in con.execute("SELECT pair_id FROM two_view_geometries WHERE rows > 0")
        }
    return images, pairs
