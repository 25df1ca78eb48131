"""What makes megaloc-sfm rerun a stage, and what must not (4 small Sacre Coeur photos, 640 px)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pycolmap
import pytest
from conftest import SMALL_SFM_NAMES, copy_images
from conftest import run_small_sfm as _run

from megaloc_sfm.colmap import features, matching
from megaloc_sfm.config import merge_conf

NAMES = SMALL_SFM_NAMES
ALL_STAGES = ["pairs", "features", "matching", "mapping"]


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_switching_retrieval_back_keeps_its_own_pairs_file(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """exhaustive -> sequential -> exhaustive: the first pairs file is still the pipeline's."""
    out = tmp_path / "out"
    for retrieval in ("exhaustive", "sequential", "exhaustive"):
        rc = _run(small_images, out, "--retrieval", retrieval, "--set", "sequential_overlap=3")
        err = capsys.readouterr().err
        assert rc == 0, err
        assert "no earlier megaloc-sfm run" not in err
        assert _summary(out)["retrieval"] == retrieval
    assert _summary(out)["registered"] == 4
    assert (out / "pairs-exhaustive.txt").is_file() and (out / "pairs-sequential.txt").is_file()


def test_outputs_inside_the_images_folder_are_no_images(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """The top-down plot a run leaves in its outputs is not taken for a photo by the next."""
    images = copy_images(tmp_path / "photos", {n: f"sacre_coeur/{n}" for n in NAMES})
    out = images / "reconstruction"
    assert _run(images, out) == 0
    printed = capsys.readouterr().out
    assert f"plot: {out / 'sfm-topdown.png'}" in printed  # where the demo's picture is
    assert (out / "sfm-topdown.png").is_file()
    assert _run(images, out) == 0
    s = _summary(out)
    assert s["images"] == 4 and s["skipped"] == ALL_STAGES
    # nor by a second run with its outputs elsewhere in the images folder
    assert _run(images, images / "second") == 0
    assert _summary(images / "second")["images"] == 4


def test_same_files_spelled_otherwise_or_moved_rerun_nothing(
    small_images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.chdir(tmp_path)
    relative = os.path.relpath(small_images, tmp_path)
    assert _run(relative, "out") == 0
    assert _run(small_images, tmp_path / "out") == 0  # absolute paths
    assert _summary(tmp_path / "out")["skipped"] == ALL_STAGES
    (tmp_path / "out").rename(tmp_path / "moved")
    assert _run(small_images, tmp_path / "moved") == 0
    assert _summary(tmp_path / "moved")["skipped"] == ALL_STAGES
    # an option of the mapper that is not in use changes nothing either
    assert _run(small_images, tmp_path / "moved", "--set", "mapping.global.min_num_matches=30") == 0
    s = _summary(tmp_path / "moved")
    assert s["skipped"] == ALL_STAGES and s["registered"] == 4


def test_pairs_without_matches_are_not_counted(tmp_path: Path) -> None:
    """summary.json's matched/verified count pairs with matches / inliers, not rows."""
    from PIL import Image

    images = copy_images(tmp_path / "photos", {n: f"sacre_coeur/{n}" for n in NAMES[2:]})
    Image.new("RGB", (400, 300), (128, 128, 128)).save(images / "blank.png")  # no keypoints
    names = sorted(p.name for p in images.iterdir())
    conf = merge_conf(features.default_conf, {"max_image_size": 400, "num_threads": 2})
    db_path = features.extract_database(conf, images, tmp_path / "database.db", names)
    pairs_path = matching.write_pairs(tmp_path / "pairs.txt", matching.exhaustive_pairs(names))
    info = matching.match_database(matching.default_conf, db_path, pairs_path)
    with pycolmap.Database.open(db_path) as db:
        ids = {im.name: im.image_id for im in db.read_all_images()}
        pairs = [(ids[a], ids[b]) for a, b in matching.exhaustive_pairs(names)]
        with_matches = [p for p in pairs if len(db.read_matches(*p)) > 0]
        with_inliers = [p for p in pairs if len(db.read_two_view_geometry(*p).inlier_matches) > 0]
    assert info["pairs"] == 3
    assert info["matched"] == len(with_matches) == 1  # the two photos; none with the blank
    assert info["verified"] == len(with_inliers) <= 1


def test_stage_state_keeps_every_file_a_stage_wrote(tmp_path: Path) -> None:
    from megaloc_sfm.colmap.state import StageState

    st = StageState(tmp_path)
    st.start("pairs", [tmp_path / "pairs-exhaustive.txt"])
    st.mark("pairs", "k1")
    st.start("pairs", [tmp_path / "pairs-sequential.txt"])
    st.mark("pairs", "k2", owns=[tmp_path / "pairs-sequential.txt"])
    again = StageState(tmp_path)
    assert again.owns("pairs", tmp_path / "pairs-exhaustive.txt")
    assert again.owns("pairs", tmp_path / "pairs-sequential.txt")
    assert not again.owns("pairs", tmp_path / "pairs-megaloc.txt")


def test_a_stage_run_again_says_why(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    from megaloc_sfm.colmap.runner import Runner

    out = tmp_path / "pairs.txt"

    def body() -> dict:
        out.write_text("a b\n")
        return {}

    caplog.set_level("INFO", logger="megaloc_sfm.colmap.runner")
    for key, expected in [
        ("k1", "stage pairs ...\n"),  # the first run: nothing to explain
        ("k1", "stage pairs: up to date, skipped\n"),
        ("k2", "stage pairs ... (again: its settings or inputs changed since it was built)\n"),
    ]:
        caplog.clear()
        Runner(tmp_path, overwrite=False).stage("pairs", key, [out], body)
        assert caplog.text.endswith(expected), caplog.text
    out.unlink()
    caplog.clear()
    Runner(tmp_path, overwrite=False).stage("pairs", "k2", [out], body)
    assert "stage pairs ... (again: pairs.txt missing)" in caplog.text
    run = Runner(tmp_path, overwrite=False)
    run.state.start("pairs", [out])  # as a run killed in the stage leaves it
    caplog.clear()
    Runner(tmp_path, overwrite=False).stage("pairs", "k2", [out], body)
    assert "(again: an earlier run was cut short in it)" in caplog.text


def test_database_size_estimate() -> None:
    """Per image the features at the cap and a quarter more (keypoints with a second
    orientation), 152 bytes each; per pair an eighth of the cap as matches, 16 bytes each."""
    from megaloc_sfm.colmap.features import database_bytes

    per_image = 10240 * (128 + 24) + 4096
    per_pair = 1024 * 16 + 1024
    raw = 10 * per_image + 34 * per_pair
    assert database_bytes(10, 34, 8192, 32768) == raw + raw // 20
    assert database_bytes(0, 0, 8192, 32768) == 0
    # fewer matches allowed than an eighth of the features: that many
    assert database_bytes(0, 1, 8192, 100) == (100 * 16 + 1024) * 21 // 20
    # the databases of this repository's tests stay under it (a Sacre Coeur run of 10 photos
    # at 1000 px, 34 pairs: 13.6 MB, with 13309 keypoints in one photo, 8713 on average)
    assert database_bytes(10, 34, 8192, 32768) > 13_570_048
    # small images give fewer features than the cap (4 photos at 400 px: 3.2 MB written)
    from megaloc_sfm.colmap.features import features_bound

    assert features_bound(8192, 400) == 5120 and features_bound(8192, 100) == 1024
    assert features_bound(8192, 1600) == features_bound(8192, -1) == 8192
    assert 3.2 * 2**20 < database_bytes(4, 6, 5120, 32768) < 4.2 * 2**20


def test_a_full_disk_is_refused_before_sift(
    small_images: Path,
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
) -> None:
    """The report's repro: pycolmap aborted (SIGABRT, a C++ stack trace) when the disk filled
    during SIFT. The free space is checked first: one line naming the folder and the estimate,
    and the rerun with room goes on from there."""
    import shutil
    from types import SimpleNamespace

    out = tmp_path / "out"
    real, room = shutil.disk_usage, {"free": 3 * 2**20}

    def little_room(path: str | Path) -> object:
        usage = real(path)
        if Path(os.path.realpath(path)).is_relative_to(os.path.realpath(out)):
            return SimpleNamespace(total=usage.total, used=usage.used, free=room["free"])
        return usage

    monkeypatch.setattr(shutil, "disk_usage", little_room)
    assert _run(small_images, out) == 1
    err = capsys.readouterr().err.strip()
    assert "Traceback" not in err and len(err.splitlines()) == 1, err
    assert f"not enough free space in {out} for the COLMAP database database.db" in err, err
    assert "of 4 images' SIFT (up to 8192 features each) and the matches of 6 pairs" in err
    assert "about 7.4 MB needed, 3.0 MB free" in err, err  # 1 MB kept free on top
    assert "--set check_disk_space=false runs anyway" in err
    assert not (out / "database.db").exists()
    room["free"] = 10 * 2**20
    assert _run(small_images, out) == 0
    assert _summary(out)["skipped"] == ["pairs"]

    # the database that SIFT replaces counts as free space
    from megaloc_sfm.colmap.features import database_bytes
    from megaloc_sfm.io.space import MARGIN

    size = sum(p.stat().st_size for p in out.glob("database.db*"))
    need = database_bytes(4, 6, 2000, 32768) + MARGIN
    assert need - size > 0
    room["free"] = need - size + 4096
    argv = ["--set", "features.extraction.sift.max_num_features=2000"]
    assert _run(small_images, out, *argv) == 0, capsys.readouterr().err
    size = sum(p.stat().st_size for p in out.glob("database.db*"))
    assert database_bytes(4, 6, 1999, 32768) + MARGIN > size
    room["free"] = 0  # too little even with it
    argv = ["--set", "features.extraction.sift.max_num_features=1999"]
    assert _run(small_images, out, *argv) == 1
    assert "up to 1999 features each" in capsys.readouterr().err
    # the estimate is an upper bound: the check can be switched off
    assert _run(small_images, out, *argv, "check_disk_space=false") == 0


def test_settings_the_retrieval_does_not_read_rerun_nothing(
    small_images: Path, tmp_path: Path
) -> None:
    """--num and sequential_overlap mean nothing to exhaustive pairs: no stage reruns."""
    out = tmp_path / "out"
    assert _run(small_images, out) == 0
    assert _run(small_images, out, "--num", "3", "--set", "sequential_overlap=2") == 0
    assert _summary(out)["skipped"] == ALL_STAGES


def test_a_rerun_without_a_model_leaves_no_plot_of_the_old_one(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert _run(small_images, out) == 0 and (out / "sfm-topdown.png").is_file()
    no_model = "matching.verification.min_num_inliers=100000"  # no pair is verified
    assert _run(small_images, out, "--set", no_model) == 1
    assert "no model could be built" in capsys.readouterr().err
    assert _summary(out)["models"] == [] and "plot" not in _summary(out)
    assert not (out / "sfm-topdown.png").exists()


def test_a_folder_keyed_the_old_way_reruns_nothing(
    small_images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Folders made when the pairs stage was keyed on every pairs setting (whatever the
    retrieval read) keep their record: the unchanged rerun matches nothing again."""
    from megaloc_sfm.colmap import sfm

    out = tmp_path / "out"
    every = ("num_pairs", "sequential_overlap", "pairs")
    with monkeypatch.context() as m:  # the earlier key
        m.setattr(sfm, "PAIR_KEYS", dict.fromkeys(sfm.PAIR_KEYS, every))
        assert _run(small_images, out) == 0
    assert _run(small_images, out) == 0
    assert _summary(out)["skipped"] == ALL_STAGES
