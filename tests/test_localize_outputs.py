"""megaloc-localize's outputs agree with each other: no stale evaluation beside new poses, fallback
poses counted apart from localized ones, and no setting accepted that it would ignore.

The runs use conftest's synthetic 3-view reference; the descriptors and the query SIFT are
replaced by stand-ins (no weights, no photos of the reference), so every query fails and, with
``--fallback top1``, gets the pose of its top-1 reference image.
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from megaloc_sfm.cli import localize as localize_cli
from megaloc_sfm.colmap import features, localize
from megaloc_sfm.colmap import pose_eval as pe
from megaloc_sfm.config import ConfigError

ROOT = Path(__file__).resolve().parents[1]
PHOTOS = ("02928139_3448003521.jpg", "03903474_1471484089.jpg")
SFM_ONLY = "megaloc-localize does not take it: query intrinsics come from an hloc query list"


@pytest.fixture
def stand_ins(monkeypatch: pytest.MonkeyPatch) -> None:
    """Descriptors: one unit vector per image; query SIFT: no keypoint (so no 2D-3D match)."""

    def describe_both(_conf, _ref, _images, db_names, _qdir, qnames, *_, **__):
        return np.ones((len(db_names), 4), np.float32) / 2, np.ones((len(qnames), 4), np.float32)

    def extract_image(path, _conf, _extractor=None):
        return np.zeros((0, 2)), np.zeros((0, 128), np.uint8), (640, 480)

    monkeypatch.setattr(localize, "describe_both", describe_both)
    monkeypatch.setattr(features, "extract_image", extract_image)
    monkeypatch.setattr(features, "make_extractor", lambda _conf: None)


@pytest.fixture
def run(synthetic_reference: Path, tmp_path: Path, stand_ins: None):
    """``run(*extra)``: megaloc-localize of two photos against the synthetic reference,
    ``--min-inliers 1000 --fallback top1`` (the report's repro), into ``tmp_path/out``."""
    qdir = tmp_path / "queries"
    qdir.mkdir()
    for name in PHOTOS:
        shutil.copy(ROOT / "data" / "sacre_coeur" / name, qdir / name)
    base = ["--reference", str(synthetic_reference), "--reference-images", str(tmp_path)]
    base += ["--queries", str(qdir), "--output", str(tmp_path / "out" / "poses.txt")]
    base += ["--num", "2", "--min-inliers", "1000", "--fallback", "top1"]
    return lambda *extra: localize_cli.main([*base, *extra])


def _gt(path: Path, centre_x: float) -> Path:
    """Ground-truth poses of both photos, cameras at ``(centre_x, 0, 0)``."""
    q = np.array([1.0, 0, 0, 0])
    return pe.write_poses(path, {n: (q, np.array([-centre_x, 0, 0])) for n in PHOTOS})


# -- J2: --overwrite left the previous run's poses_eval.json beside the new poses -------------


def test_overwrite_removes_the_earlier_evaluation(run, tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert run("--evaluate", str(_gt(tmp_path / "gt.txt", 1000.0))) == 0
    assert (out / "poses_eval.json").is_file()
    assert run("--overwrite") == 0  # the same run, without --evaluate
    assert (out / "poses.txt").is_file() and (out / "poses_log.json").is_file()
    assert not (out / "poses_eval.json").exists()
    # with --evaluate, the evaluation is rewritten for the new poses
    assert run("--overwrite", "--evaluate", str(_gt(tmp_path / "gt.txt", 1000.0))) == 0
    far = json.loads((out / "poses_eval.json").read_text())["errors"]
    assert run("--overwrite", "--evaluate", str(_gt(tmp_path / "gt.txt", 2000.0))) == 0
    farther = json.loads((out / "poses_eval.json").read_text())["errors"]
    poses, gt = pe.read_poses(out / "poses.txt"), pe.read_poses(tmp_path / "gt.txt")
    for name in PHOTOS:
        assert farther[name] != far[name]
        assert farther[name] == pytest.approx(list(pe.pose_error(poses[name], gt[name])))


def test_a_users_file_named_like_the_evaluation_is_kept(
    run, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Not this command's (no counts, recall and errors): refused without --overwrite; this
    command's, without poses beside it (a run cut short), replaced."""
    mine = tmp_path / "out" / "poses_eval.json"
    mine.parent.mkdir()
    mine.write_text('{"my": "notes"}')
    assert run() == 1
    err = capsys.readouterr().err.strip()
    assert f"{mine} exists; pass --overwrite" in err and len(err.splitlines()) == 1, err
    assert mine.read_text() == '{"my": "notes"}' and not (mine.parent / "poses.txt").exists()
    mine.write_text(json.dumps({"evaluated": 1, "recall": {}, "errors": {}}))
    assert run() == 0
    assert not mine.exists() and (mine.parent / "poses.txt").is_file()


def test_write_outputs_removes_the_evaluation_of_the_poses_it_replaces(tmp_path: Path) -> None:
    out, evaluation = tmp_path / "poses.txt", tmp_path / "poses_eval.json"
    pe.write_poses(out, {})
    evaluation.write_text("{}")
    localize.write_outputs(out, {}, {"summary": {"conf_key": "x"}, "queries": {}})
    assert not evaluation.exists() and out.is_file()
    assert localize.eval_path(out) == evaluation  # the name --evaluate writes


# -- J7: --evaluate counted fallback poses as localized -----------------------------------------


def test_fallback_poses_are_not_counted_as_localized(
    run, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert run("--evaluate", str(_gt(tmp_path / "gt.txt", 0.0))) == 0
    printed = capsys.readouterr().out
    assert "localized 0 of 2 queries (2 more with a fallback pose)" in printed, printed
    assert (
        "evaluated 2 query(ies) with a ground-truth pose: 0 localized, 2 fallback pose(s), "
        "0 without a pose" in printed
    ), printed
    assert "(fallback poses counted as estimates)" in printed
    res = json.loads((tmp_path / "out" / "poses_eval.json").read_text())
    assert (res["localized"], res["fallback"], res["failed"]) == (0, 2, 0)
    assert res["fallback_queries"] == sorted(PHOTOS)
    assert set(res["recall_localized"].values()) == {0.0}
    assert "fallback poses counted as estimates" in res["recall_note"]
    log = json.loads((tmp_path / "out" / "poses_log.json").read_text())["summary"]
    assert log["localized"] == 0 and log["fallback_poses"] == sorted(PHOTOS)


def test_the_log_says_which_estimates_are_fallback_poses(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """--evaluate on an existing run: successes from its poses_log.json; without one, every
    estimate counts as localized (nothing tells a fallback pose apart)."""
    q = np.array([1.0, 0, 0, 0])
    gt = {n: (q, np.zeros(3)) for n in ("a.jpg", "b.jpg", "c.jpg")}
    pe.write_poses(tmp_path / "gt.txt", gt)
    pe.write_poses(tmp_path / "poses.txt", {"a.jpg": gt["a.jpg"], "b.jpg": gt["b.jpg"]})
    ev = ["--output", str(tmp_path / "poses.txt"), "--evaluate", str(tmp_path / "gt.txt")]
    assert localize_cli.main(ev) == 0
    res = json.loads((tmp_path / "poses_eval.json").read_text())
    assert (res["localized"], res["fallback"], res["failed"]) == (2, 0, 1)
    log = {"a.jpg": {"success": True, "fallback": False}}
    log |= {"b.jpg": {"success": False, "fallback": True}, "c.jpg": {"success": False}}
    (tmp_path / "poses_log.json").write_text(json.dumps({"summary": {}, "queries": log}))
    assert localize_cli.main([*ev, "--overwrite"]) == 0
    assert "1 localized, 1 fallback pose(s), 1 without a pose" in capsys.readouterr().out
    res = json.loads((tmp_path / "poses_eval.json").read_text())
    assert (res["localized"], res["fallback"], res["failed"]) == (1, 1, 1)
    assert res["fallback_queries"] == ["b.jpg"]
    assert res["recall"]["0.25m_2deg"] == pytest.approx(2 / 3)  # b's pose is an estimate here
    assert res["recall_localized"]["0.25m_2deg"] == pytest.approx(1 / 3)  # and a failure here


# -- J4: megaloc-sfm's camera settings were accepted and ignored --------------------------------


@pytest.mark.parametrize(
    ("key", "value"),
    [("camera_model", "NOT_A_MODEL"), ("camera_mode", "bogus"), ("reader", {"camera_params": "1"})],
)
def test_sfm_camera_settings_are_refused(
    key: str, value, synthetic_reference: Path, tmp_path: Path, capsys
) -> None:
    with pytest.raises(ConfigError, match=f"option 'features.{key}' is megaloc-sfm's"):
        features = {**localize.default_conf["features"], key: value}
        localize.check_conf({**localize.default_conf, "features": features})
    assert key not in localize.default_conf["features"]
    base = ["--reference", str(synthetic_reference), "--reference-images", str(tmp_path)]
    base += ["--queries", str(tmp_path), "--output", str(tmp_path / "out" / "poses.txt")]
    cfg = tmp_path / "mine.yaml"
    cfg.write_text(json.dumps({"features": {key: value}}))
    for extra, source in (
        (["--set", f"features.{key}={json.dumps(value)}"], " (from --set)"),
        (["--config", str(cfg)], f" in {cfg}"),
    ):
        assert localize_cli.main([*base, *extra]) == 1
        err = capsys.readouterr().err.strip()
        assert f"option 'features.{key}'{source} is megaloc-sfm's" in err, err
        assert SFM_ONLY in err and len(err.splitlines()) == 1, err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("folder", ["configs", "megaloc_sfm/configs"])
def test_the_bundled_localize_config_sets_no_sfm_camera_setting(folder: str) -> None:
    from megaloc_sfm.config import load_yaml, merge_conf

    path = ROOT / folder / "localize.yaml"
    if not path.is_file():
        pytest.skip(f"no {path}")
    conf = load_yaml(path)
    localize.refuse_sfm_only(conf)
    localize.check_conf(merge_conf(localize.default_conf, conf, path.name))


# -- W5: a run that poses no query exited 0 ------------------------------------------------------


def test_a_run_that_poses_no_query_exits_1_after_writing_its_outputs(
    run, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """Every query fails and no fallback is asked for: the poses (none), the log with each
    reason and the asked-for evaluation are all written, then one error line and exit 1.
    With --fallback top1 every query has a pose: exit 0."""
    out = tmp_path / "out"
    gt = _gt(tmp_path / "gt.txt", 1000.0)
    assert run("--fallback", "none", "--evaluate", str(gt)) == 1
    err = capsys.readouterr().err.strip()
    assert err.splitlines()[-1].startswith(
        f"megaloc-localize: error: no query of 2 was localized ({PHOTOS[0]}: fewer than 4 "
        f"2D-3D matches; {PHOTOS[1]}: fewer than 4 2D-3D matches); {out / 'poses.txt'} holds "
        f"no pose and {out / 'poses_log.json'} every query's reason"
    ), err
    assert (out / "poses.txt").read_text() == ""
    log = json.loads((out / "poses_log.json").read_text())
    assert log["summary"]["localized"] == 0 and log["summary"]["failed"] == sorted(PHOTOS)
    evaluation = json.loads((out / "poses_eval.json").read_text())
    assert evaluation["evaluated"] == 2 and evaluation["failed"] == 2

    assert run("--overwrite") == 0  # --fallback top1: two poses, none localized
    assert sorted(pe.read_poses(out / "poses.txt")) == sorted(PHOTOS)


def test_the_no_pose_error_advises_what_can_help(tmp_path: Path) -> None:
    """Unreadable queries: replace the files (no setting helps); otherwise the settings, and
    --fallback top1 only when it was not given."""
    from megaloc_sfm.cli.localize import _unposed_line

    def log(fallback: str, *reasons: str) -> dict:
        queries = {f"q{i}.jpg": {"reason": r} for i, r in enumerate(reasons)}
        return {"queries": queries, "summary": {"fallback": fallback}}

    out = tmp_path / "poses.txt"
    unread = log("top1", "MegaLoc could not describe it: cannot read image", "SIFT could not run")
    assert "replace those files with readable JPEG or PNG" in _unposed_line(out, unread)
    weak = log("none", "6 inliers < min_inliers 12", "SIFT could not run: x")
    assert _unposed_line(out, weak).endswith("raise --num, or pass --fallback top1")
    assert "--fallback" not in _unposed_line(out, log("top1", "RANSAC found no pose"))
