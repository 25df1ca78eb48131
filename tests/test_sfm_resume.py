"""Stage skipping, reruns on changed inputs, explicit failures (4 small Sacre Coeur photos)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import PYCOLMAP_THREADS

from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap.state import StageState, fingerprint

NAMES = [
    "02928139_3448003521.jpg",
    "10265353_3838484249.jpg",
    "71295362_4051449754.jpg",
    "93341989_396310999.jpg",
]


@pytest.fixture(scope="module")
def small_images(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> Path:
    """Copies (not links: the tests touch them) of four photos."""
    d = tmp_path_factory.mktemp("small_images")
    for n in NAMES:
        (d / n).write_bytes((data_dir / "sacre_coeur" / n).read_bytes())
    return d


def _run(images: Path, out: Path, *extra: str) -> int:
    """megaloc-sfm on ``images`` (verification RANSAC is seeded by default: reproducible models)."""
    thresholds = out.parent / "thresholds.yaml"
    # registration thresholds that let all 4 photos in whatever the thread count (the default
    # 30 inliers leaves one photo out with 1 thread, not with 2)
    thresholds.write_text(
        "mapping:\n  incremental:\n    mapper:\n"
        "      abs_pose_min_num_inliers: 15\n      abs_pose_min_inlier_ratio: 0.1\n"
    )
    return sfm_cli.main(
        [
            "--images",
            str(images),
            "--outputs",
            str(out),
            "--config",
            str(thresholds),
            "--retrieval",
            "exhaustive",
            "--max-image-size",
            "800",
            "--threads",
            PYCOLMAP_THREADS,
            "--min-registered",
            "3",
            *extra,
        ]
    )


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_fingerprint_follows_conf_and_files(tmp_path: Path) -> None:
    f = tmp_path / "a.txt"
    f.write_text("x")
    k = fingerprint({"a": 1}, [f])
    assert k == fingerprint({"a": 1}, [f])
    assert k != fingerprint({"a": 2}, [f])
    f.write_text("xy")
    assert k != fingerprint({"a": 1}, [f])
    st = StageState(tmp_path)
    st.mark("s", "k1", info={"n": 1})
    assert StageState(tmp_path).is_done("s", "k1", [f])
    assert not StageState(tmp_path).is_done("s", "k2", [f])
    assert not StageState(tmp_path).is_done("s", "k1", [tmp_path / "gone"])
    # started (before writing): the files are the stage's, but it is not done
    st.start("s", [f])
    again = StageState(tmp_path)
    assert not again.is_done("s", "k1", [f]) and again.owns("s", f)
    assert not again.owns("s", tmp_path / "other.txt") and not again.owns("t", f)
    assert again.data["s"]["info"] == {"n": 1}  # the last finished run's info is kept
    again.mark("s", "k1", owns=[f], info={"n": 2})
    assert StageState(tmp_path).is_done("s", "k1", [f])


def test_resume_and_reruns(small_images: Path, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert _run(small_images, out) == 0
    first = _summary(out)
    assert first["registered"] == 4 and first["skipped"] == []
    assert first["pairs"]["listed"] == first["pairs"]["exhaustive"] == 6

    assert _run(small_images, out) == 0
    assert _summary(out)["skipped"] == ["pairs", "features", "matching", "mapping"]
    assert _run(small_images, out, "--threads", "1") == 0  # speed only: nothing reruns
    assert _summary(out)["skipped"] == ["pairs", "features", "matching", "mapping"]

    # another mapper option: only mapping reruns
    assert _run(small_images, out, "--set", "mapping.incremental.extract_colors=false") == 0
    assert _summary(out)["skipped"] == ["pairs", "features", "matching"]

    # a changed image file (mtime/size): SIFT and everything after it rerun
    img = small_images / NAMES[0]
    st = img.stat()
    os.utime(img, ns=(st.st_atime_ns, st.st_mtime_ns + 10**9))
    assert _run(small_images, out, "--set", "mapping.incremental.extract_colors=false") == 0
    assert _summary(out)["skipped"] == ["pairs"]

    # other matching options: matching and mapping rerun, on the same database
    assert (
        _run(
            small_images,
            out,
            "--set",
            "mapping.incremental.extract_colors=false",
            "matching.matching.max_num_matches=30000",
        )
        == 0
    )
    s = _summary(out)
    assert s["skipped"] == ["pairs", "features"]
    assert s["registered"] == 4 and s["pairs"]["matched"] == 6


def test_too_few_registered_fails_and_keeps_outputs(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "out"
    assert _run(small_images, out, "--min-registered", "5") == 1
    err = capsys.readouterr().err
    assert "fewer than --min-registered 5" in err and "Traceback" not in err
    assert (out / "sfm" / "images.bin").is_file() and (out / "database.db").is_file()
    assert _summary(out)["registered"] == 4
    # a too-strict verification leaves no model at all: exit 1, a clear message, files kept
    assert _run(small_images, out, "--set", "matching.verification.min_num_inliers=100000") == 1
    err = capsys.readouterr().err
    assert "no model could be built" in err
    assert (out / "database.db").is_file() and _summary(out)["registered"] == 0


def test_foreign_outputs_are_not_replaced(small_images: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "out"
    out.mkdir()
    (out / "database.db").write_bytes(b"the user's own database")
    assert _run(small_images, out) == 1
    assert "--overwrite" in capsys.readouterr().err
    assert (out / "database.db").read_bytes() == b"the user's own database"
    assert _run(small_images, out, "--overwrite") == 0
    assert _summary(out)["registered"] == 4


@pytest.mark.parametrize(("mode", "cameras"), [("single", 1), ("per_image", 3)])
def test_camera_modes(data_dir: Path, tmp_path: Path, mode: str, cameras: int) -> None:
    import pycolmap

    from megaloc_sfm.colmap import features
    from megaloc_sfm.config import merge_conf

    conf = merge_conf(
        features.default_conf, {"camera_mode": mode, "max_image_size": 200, "num_threads": 2}
    )
    lund = data_dir / "lund" / "images"
    names = sorted(p.name for p in lund.iterdir())[:3]  # all 1024x768
    db = features.extract_database(conf, lund, tmp_path / "database.db", names)
    with pycolmap.Database.open(db) as d:
        assert d.num_cameras() == cameras and d.num_images() == 3
        assert all(d.num_keypoints_for_image(im.image_id) > 50 for im in d.read_all_images())


def test_image_ids_follow_the_names_whatever_the_threads(data_dir: Path, tmp_path: Path) -> None:
    """pycolmap alone numbers images as its threads finish; the mapper breaks ties by id."""
    import pycolmap

    from megaloc_sfm.colmap import features
    from megaloc_sfm.config import merge_conf

    conf = merge_conf(features.default_conf, {"num_threads": 4, "max_image_size": 320})
    lund = data_dir / "lund" / "images"
    names = sorted(p.name for p in lund.iterdir())[:8]
    for run in range(2):
        db = features.extract_database(conf, lund, tmp_path / f"db{run}.db", names)
        with pycolmap.Database.open(db) as d:
            ids = {im.name: im.image_id for im in d.read_all_images()}
            assert all(d.num_keypoints_for_image(i) > 20 for i in ids.values())
        assert [ids[n] for n in names] == list(range(1, 9)), ids


def test_single_camera_needs_one_size(small_images: Path, tmp_path: Path) -> None:
    from megaloc_sfm.colmap import features
    from megaloc_sfm.config import merge_conf

    conf = merge_conf(features.default_conf, {"camera_mode": "single"})
    with pytest.raises(features.FeatureError, match="per_image"):
        features.extract_database(conf, small_images, tmp_path / "database.db", NAMES)
    assert not (tmp_path / "database.db").exists()


def test_missing_weights_exit_2(small_images: Path, tmp_path: Path, capsys) -> None:
    rc = sfm_cli.main(
        [
            "--images",
            str(small_images),
            "--outputs",
            str(tmp_path / "o"),
            "--weights",
            str(tmp_path / "nowhere.safetensors"),
        ]
    )
    assert rc == 2
    err = capsys.readouterr().err
    assert "nowhere.safetensors" in err and "MEGALOC_WEIGHTS" in err


def test_no_weights_anywhere_exit_2_before_anything_is_written(
    small_images: Path, tmp_path: Path, capsys, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("MEGALOC_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    monkeypatch.setenv("HF_HOME", str(tmp_path / "hf"))  # an empty Hugging Face cache
    out = tmp_path / "o"
    assert sfm_cli.main(["--images", str(small_images), "--outputs", str(out)]) == 2
    assert "no MegaLoc weights found" in capsys.readouterr().err
    assert not out.exists()  # no config.yaml or stages.json left behind


def test_interrupted_sift_is_redone_without_overwrite(
    small_images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C while pycolmap writes the database: the rerun redoes SIFT, no --overwrite."""
    import pycolmap

    from megaloc_sfm.colmap import features

    real = features.extract_database

    def interrupted(conf, image_dir, database, names):
        real(conf, image_dir, database, names[:2])  # part of the database is written
        raise KeyboardInterrupt

    out = tmp_path / "out"
    monkeypatch.setattr(features, "extract_database", interrupted)
    assert _run(small_images, out) == 130
    assert (out / "database.db").is_file()
    assert StageState(out).data["features"]["started"] is True
    monkeypatch.undo()
    assert _run(small_images, out) == 0
    s = _summary(out)
    assert s["skipped"] == ["pairs"] and s["registered"] == 4
    with pycolmap.Database.open(out / "database.db") as db:
        assert db.num_images() == 4


@pytest.mark.parametrize("swallowed", [False, True])
def test_interrupted_matching_is_redone(
    small_images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, swallowed: bool
) -> None:
    """Matching stopped after 2 of 6 pairs (by KeyboardInterrupt, or pycolmap returning
    early): the stage is not recorded as done and the rerun matches every pair afresh."""
    import pycolmap

    real = pycolmap.match_image_pairs

    def partial(database, **kw):
        part = tmp_path / "two-pairs.txt"
        lines = kw["pairing_options"].match_list_path.read_text().splitlines()
        part.write_text("\n".join(lines[:2]) + "\n")
        kw["pairing_options"].match_list_path = part
        real(database, **kw)
        if not swallowed:
            raise KeyboardInterrupt

    out = tmp_path / "out"
    monkeypatch.setattr(pycolmap, "match_image_pairs", partial)
    assert _run(small_images, out) == (1 if swallowed else 130)
    with pycolmap.Database.open(out / "database.db") as db:
        assert db.num_matched_image_pairs() == 2
    assert "key" not in StageState(out).data["matching"]
    monkeypatch.undo()
    assert _run(small_images, out) == 0
    s = _summary(out)
    assert s["skipped"] == ["pairs", "features"]
    assert s["pairs"]["matched"] == s["pairs"]["verified"] == 6 and s["registered"] == 4


def test_matching_incomplete_message(
    small_images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    import pycolmap

    monkeypatch.setattr(pycolmap, "match_image_pairs", lambda database, **kw: None)
    assert _run(small_images, tmp_path / "out") == 1
    err = capsys.readouterr().err
    assert "6 of 6 pairs of pairs-exhaustive.txt" in err and "rerun" in err


@pytest.mark.parametrize(
    "foreign", ["pairs-megaloc.txt", "config.yaml", "global-feats-megaloc.h5", "sfm/images.bin"]
)
def test_foreign_files_of_later_stages_are_refused_first(
    small_images: Path, tmp_path: Path, capsys, foreign: str
) -> None:
    """Nothing is written (no descriptors, no config, no weights loaded) when any stage's
    file is the user's."""
    out = tmp_path / "out"
    (out / foreign).parent.mkdir(parents=True)
    (out / foreign).write_text("the user's own file")
    argv = ["--images", str(small_images), "--outputs", str(out)]
    rc = sfm_cli.main([*argv, "--weights", str(tmp_path / "nowhere.safetensors")])
    assert rc == 1  # not 2: refused before the weights are looked for
    err = capsys.readouterr().err
    assert f"{out / foreign.split('/')[0]} exists" in err and "--overwrite" in err
    assert (out / foreign).read_text() == "the user's own file"
    assert sorted(p.relative_to(out).as_posix() for p in out.rglob("*")) == sorted(
        {foreign, foreign.split("/")[0]}
    )
