"""megaloc-localize refuses bad settings and inputs with one line, before any work.

The reference here is a synthetic pycolmap model (no photos); every error is
expected before descriptors are computed, so the weights are never looked for
(a missing weights file would give exit status 2 instead of 1).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from megaloc_sfm.cli import localize as localize_cli
from megaloc_sfm.colmap import pose_eval as pe

ROOT = Path(__file__).resolve().parents[1]
PHOTO = ROOT / "data" / "sacre_coeur" / "02928139_3448003521.jpg"


def _localize(reference: Path, queries: Path, output: Path, *extra: str) -> int:
    return localize_cli.main(
        ["--reference", str(reference), "--reference-images", str(reference.parent),
         "--queries", str(queries), "--output", str(output),
         "--weights", str(reference.parent / "nowhere.safetensors"), *extra]
    )  # fmt: skip


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--num", "0"], "option 'num' must be an integer >= 1 (--num); got 0"),
        (["--num", "0", "--fallback", "top1"], "option 'num' must be an integer >= 1"),
        (["--num", "-3"], "option 'num' must be an integer >= 1"),
        (["--ransac-threshold", "-1"], "option 'ransac_threshold' must be a finite number > 0"),
        (["--set", "min_inliers=abc"], "option 'min_inliers' must be an integer"),
        (["--set", "max_ratio=2"], "option 'max_ratio' must be a finite number > 0 and <= 1"),
        (["--set", "refine_focal=1"], "option 'refine_focal' must be true or false"),
        (["--set", "features.max_image_size=abc"], "'features.max_image_size' must be an integer"),
        (["--set", "features.num_threads=x"], "option 'features.num_threads' must be an integer"),
        (["--set", "features=3"], "option 'features' is a group of options"),
        (["--set", "features.extraction.bogus=1"], "unknown pycolmap option 'features.extraction."),
        (["--set", "features.extraction.sift.max_num_features=-5"], "max_num_features > 0"),
        (["--set", "descriptors.conf.batch_size=abc"], "'descriptors.conf.batch_size' must be"),
        (["--set", "descriptors.conf.foo=1"], "unknown option 'descriptors.conf.foo' (from --set)"),
    ],
)
def test_bad_settings_are_one_line_before_any_work(
    synthetic_reference: Path, tmp_path: Path, capsys, extra: list[str], message: str
) -> None:
    out = tmp_path / "run" / "poses.txt"
    assert _localize(synthetic_reference, PHOTO.parent, out, *extra) == 1
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not out.parent.exists()


def test_repeated_set_keeps_every_item() -> None:
    args = localize_cli.build_parser().parse_args(
        ["--set", "num=3", "--set", "features.max_image_size=500", "seed=4"]
    )
    conf = localize_cli.conf_from_args(args)
    assert (conf["num"], conf["features"]["max_image_size"], conf["seed"]) == (3, 500, 4)


def test_output_under_a_file_is_refused(synthetic_reference: Path, tmp_path: Path, capsys) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("the user's file")
    assert _localize(synthetic_reference, PHOTO.parent, blocker / "poses.txt") == 1
    err = capsys.readouterr().err
    assert f"{blocker} is a file, not a folder" in err and "Traceback" not in err
    assert blocker.read_text() == "the user's file"


def test_queries_that_are_no_list_are_refused(
    synthetic_reference: Path, tmp_path: Path, capsys
) -> None:
    binary = tmp_path / "queries.dat"
    binary.write_bytes(bytes(range(256)) * 4)
    assert _localize(synthetic_reference, binary, tmp_path / "poses.txt") == 1
    err = capsys.readouterr().err
    assert "is neither a folder, an image nor a text query list" in err, err
    assert "Traceback" not in err


def test_one_image_as_queries_is_one_query(
    synthetic_reference: Path, tmp_path: Path, capsys
) -> None:
    """An image file given as --queries is read as that one query, not as a list; here the
    run gets as far as the weights (exit status 2), past reading the queries."""
    assert _localize(synthetic_reference, PHOTO, tmp_path / "poses.txt") == 2
    err = capsys.readouterr().err
    assert "nowhere.safetensors" in err and "UnicodeDecodeError" not in err, err


def test_query_list_sizes_are_checked_first(
    synthetic_reference: Path, tmp_path: Path, capsys
) -> None:
    qdir = tmp_path / "queries"
    qdir.mkdir()
    shutil.copy(PHOTO, qdir / "right.jpg")
    shutil.copy(PHOTO, qdir / "wrong.jpg")
    from PIL import Image

    with Image.open(PHOTO) as im:
        w, h = im.size
    qlist = qdir / "list.txt"
    qlist.write_text(
        f"right.jpg SIMPLE_RADIAL {w} {h} 900 {w / 2} {h / 2} 0\n"
        "wrong.jpg SIMPLE_RADIAL 640 480 500 320 240 0\n"
    )
    assert _localize(synthetic_reference, qlist, tmp_path / "poses.txt") == 1
    err = capsys.readouterr().err
    assert f"1 query(ies) of {qlist} are not the size the list gives" in err, err
    assert f"wrong.jpg (640x480 listed, {w}x{h} image)" in err and "right.jpg" not in err


def test_evaluation_file_is_valid_json_with_missing_poses(tmp_path: Path) -> None:
    """A ground-truth query without an estimate has no finite error: null, not Infinity."""
    gt = {n: (np.array([1.0, 0, 0, 0]), np.zeros(3)) for n in ("a.jpg", "b.jpg", "c.jpg")}
    pe.write_poses(tmp_path / "gt.txt", gt)
    pe.write_poses(tmp_path / "poses.txt", {"a.jpg": gt["a.jpg"]})
    argv = ["--output", str(tmp_path / "poses.txt"), "--evaluate", str(tmp_path / "gt.txt")]
    assert localize_cli.main(argv) == 0
    text = (tmp_path / "poses_eval.json").read_text()
    res = json.loads(text, parse_constant=lambda c: pytest.fail(f"non-JSON constant {c}"))
    assert res["errors"]["b.jpg"] == [None, None] and res["errors"]["a.jpg"] == [0.0, 0.0]
    assert res["median_translation_error"] is None and res["localized"] == 1


def test_evaluation_counts_only_the_queries(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], caplog: pytest.LogCaptureFixture
) -> None:
    """--evaluate GT leaves out ground-truth poses of images that were not queried (the
    queries are those of poses_log.json beside --output) and says how many it evaluated."""
    gt = {f"ref{i}.jpg": (np.array([1.0, 0, 0, 0]), np.array([float(i), 0, 0])) for i in range(8)}
    pe.write_poses(tmp_path / "gt.txt", gt)
    pe.write_poses(tmp_path / "poses.txt", {"ref3.jpg": gt["ref3.jpg"]})
    log = {"summary": {}, "queries": {"ref3.jpg": {"success": True}, "new.jpg": {}}}
    (tmp_path / "poses_log.json").write_text(json.dumps(log))
    argv = ["--output", str(tmp_path / "poses.txt"), "--evaluate", str(tmp_path / "gt.txt")]
    assert localize_cli.main(argv) == 0
    out = capsys.readouterr().out
    assert "evaluated 1 query(ies) with a ground-truth pose" in out, out
    assert "(7 ground-truth pose(s) of no query and 1 query(ies) without ground truth" in out
    assert "0.25m, 2deg: 100.0%" in out, out
    warned = [r.getMessage() for r in caplog.records if r.levelname == "WARNING"]
    assert len(warned) == 2, warned
    assert (
        "leaving out 7 ground-truth pose(s) of images that were not among the queries" in warned[0]
    )
    assert "leaving out 1 query(ies) without a ground-truth pose: new.jpg" in warned[1]
    res = json.loads((tmp_path / "poses_eval.json").read_text())
    assert res["evaluated"] == 1 and res["localized"] == 1 and res["not_queried"] == 7
    assert res["without_ground_truth"] == ["new.jpg"] and list(res["errors"]) == ["ref3.jpg"]
    assert res["recall"]["0.25m_2deg"] == 1.0 and res["median_translation_error"] == 0.0
    # an unreadable log is one line, not a traceback
    (tmp_path / "poses_log.json").write_text("{not json")
    assert localize_cli.main([*argv, "--overwrite"]) == 1
    err = capsys.readouterr().err
    assert "cannot read the query names from" in err and "Traceback" not in err


def test_query_paths_are_read_as_hloc_reads_them(tmp_path: Path) -> None:
    """A query list pattern reads every list it matches (hloc's parse_image_lists); a path
    that is none of folder, image or list is refused, not taken as a folder."""
    from PIL import Image

    from megaloc_sfm.colmap.queries import QueryListError, find_queries
    from megaloc_sfm.io.images import ImageListError, list_images
    from megaloc_sfm.io.pairs import PairsFileError, read_image_list

    qdir = tmp_path / "imgs"
    qdir.mkdir()
    with Image.open(PHOTO) as im:
        w, h = im.size
    for name, part in (("a.jpg", "day"), ("b.jpg", "night")):
        shutil.copy(PHOTO, qdir / name)
        line = f"{name} SIMPLE_RADIAL {w} {h} 900 {w / 2} {h / 2} 0\n"
        (qdir / f"{part}_queries_with_intrinsics.txt").write_text(line)
    pattern = qdir / "*_queries_with_intrinsics.txt"
    folder, names, cams = find_queries(pattern)
    assert folder == qdir and names == ["a.jpg", "b.jpg"] and set(cams) == {"a.jpg", "b.jpg"}
    assert cams["b.jpg"].width == w and cams["b.jpg"].model == "SIMPLE_RADIAL"
    with pytest.raises(QueryListError, match=r"NO_SUCH\.txt not found: give a folder"):
        find_queries(qdir / "NO_SUCH.txt", qdir)  # was: every image of qdir, silently
    with pytest.raises(QueryListError, match="--query-images goes with a query list only"):
        find_queries(qdir, tmp_path)
    with pytest.raises(PairsFileError, match="no query list matches"):
        find_queries(qdir / "*_nothing.txt")
    # the same files as image lists: the first token of 'name MODEL W H params...' lines
    assert list_images(qdir, qdir / "day_queries_with_intrinsics.txt") == ["a.jpg"]
    assert sorted(list_images(qdir, pattern)) == ["a.jpg", "b.jpg"]
    assert read_image_list(pattern) == ["a.jpg", "b.jpg"]
    for line in ("my photo.jpg", "Paris DSC 0001 copy.jpg"):  # names with spaces stay whole
        (qdir / "spaced.txt").write_text(line + "\n")
        with pytest.raises(ImageListError, match="contain whitespace"):
            list_images(qdir, qdir / "spaced.txt")


def test_pycolmap_leaves_no_log_file(synthetic_reference: Path, tmp_path: Path, capsys) -> None:
    """pycolmap's error for a bad SIFT setting is in no glog file (by default one per level
    in $TMPDIR: it left three per run there)."""
    from test_sfm_logs import glog_elsewhere, glog_text

    from megaloc_sfm.colmap.runner import glog_files_off

    elsewhere = tmp_path / "elsewhere"
    glog_elsewhere(elsewhere)
    bad = ["--set", "features.extraction.sift.max_num_features=-5"]
    try:
        assert _localize(synthetic_reference, PHOTO, tmp_path / "poses.txt", *bad) == 1
    finally:
        glog_files_off()
    assert "max_num_features > 0" in capsys.readouterr().err
    assert "max_num_features" not in glog_text(elsewhere)
