"""megaloc-localize refuses bad inputs before any work, and leaves them as they are: a
--reference-db that is not the model's COLMAP database (pycolmap would write its schema into
any file), an empty --output, a ground-truth file that does not exist or is not text."""

from __future__ import annotations

from pathlib import Path

import pycolmap
import pytest

from megaloc_sfm.cli import localize as localize_cli
from megaloc_sfm.colmap import localize
from megaloc_sfm.colmap import pose_eval as pe


def _names(reference: Path) -> list[str]:
    return sorted(im.name for im in pycolmap.Reconstruction(reference).images.values())


def test_only_the_models_own_database_is_accepted(synthetic_reference: Path, tmp_path: Path):
    names = _names(synthetic_reference)
    database = synthetic_reference.parent / "database.db"
    localize.check_reference_database(database, names)  # megaloc-sfm's layout: accepted
    empty, text = tmp_path / "e.db", tmp_path / "pairs.txt"
    empty.write_bytes(b"")
    text.write_text("a.jpg b.jpg\n")
    for path in (empty, text):
        with pytest.raises(localize.LocalizationError, match="is not a COLMAP database"):
            localize.check_reference_database(path, names)
    assert empty.read_bytes() == b"" and text.read_text() == "a.jpg b.jpg\n"  # untouched
    with pytest.raises(localize.LocalizationError, match=r"1 registered image\(s\) .* other\.jpg"):
        localize.check_reference_database(database, [*names, "other.jpg"])


def test_empty_database_file_is_refused_before_any_work(
    synthetic_reference: Path, tmp_path: Path, capsys
):
    empty = tmp_path / "e.db"
    empty.write_bytes(b"")
    queries = tmp_path / "queries"
    queries.mkdir()
    out = tmp_path / "loc" / "poses.txt"
    argv = ["--reference", str(synthetic_reference), "--reference-images", str(tmp_path)]
    argv += ["--queries", str(queries), "--output", str(out), "--reference-db", str(empty)]
    assert localize_cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "e.db is not a COLMAP database" in err and err.count("\n") == 1, err
    assert empty.stat().st_size == 0 and not out.parent.exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--output", ""], "--output must be a pose file (e.g. poses.txt), not '.'"),
        (["--output", "p.txt", "--evaluate", "nothere.txt"], "ground-truth pose file not found"),
    ],
)
def test_outputs_and_ground_truth_checked_up_front(tmp_path, monkeypatch, capsys, extra, message):
    monkeypatch.chdir(tmp_path)
    argv = ["--reference", "ref", "--reference-images", "img", "--queries", "q", *extra]
    assert localize_cli.main(argv) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not any(tmp_path.iterdir())


def test_a_pose_file_that_is_not_text_is_named(tmp_path: Path):
    binary = tmp_path / "gt.txt"
    binary.write_bytes(b"\x89HDF\r\n\x1a\n\xff\xfe")
    with pytest.raises(pe.PoseFileError, match=r"cannot read the pose file .*gt\.txt .*UTF-8"):
        pe.read_poses(binary)
