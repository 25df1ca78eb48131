"""megaloc-pairs refusals: bad settings, files and selections get one line, nothing written."""

from __future__ import annotations

import logging
import shutil

import h5py
import pytest
from conftest import copy_images, unit, write_h5

from megaloc_sfm import pairs as stage
from megaloc_sfm.cli.pairs import main as cli
from megaloc_sfm.io.pairs import PairsFileError, read_pairs, write_pairs


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--query-prefix", "nothere/"], "starts with 'nothere/'"),
        (["--db-list", "MISSING"], "image list not found"),
        (["--min-score", "2"], "no pair found"),
        # FAISS computes in float32: bf16 would be silently ignored
        (["--index", "faiss", "--precision", "bf16"], "--index faiss computes in float32"),
    ],
)
def test_errors_are_one_line_user_errors(scene, capsys, extra, message):
    tmp, _, _, h5 = scene
    assert (
        cli(["--descriptors", str(h5), "--num", "2", "--output", str(tmp / "o.txt"), *extra]) == 1
    )
    assert message in capsys.readouterr().err
    assert not (tmp / "o.txt").exists()


def test_missing_file_and_empty_folder(tmp_path, capsys):
    assert cli(["--descriptors", str(tmp_path / "nope.h5"), "--num", "2"]) == 1
    assert "nope.h5" in capsys.readouterr().err
    (tmp_path / "imgs").mkdir()
    assert cli(["--images", str(tmp_path / "imgs"), "--num", "2"]) == 1
    assert "no image found" in capsys.readouterr().err


def test_whitespace_names_are_refused(tmp_path):
    h5 = write_h5(tmp_path / "f.h5", {"a b.jpg": unit(1)[0], "c.jpg": unit(1, seed=1)[0]})
    with pytest.raises(PairsFileError, match="whitespace"):
        stage.main({"num": 1}, h5, tmp_path / "p.txt")
    with pytest.raises(PairsFileError, match="whitespace"):
        write_pairs(tmp_path / "q.txt", [("a b", "c")])
    assert not (tmp_path / "p.txt").exists()


def test_names_a_pairs_file_would_lose_or_cannot_read_are_refused(tmp_path, capsys):
    """'#...' lines are comments to hloc and COLMAP; names that are not UTF-8 are no text."""
    names = {"#a.jpg": unit(1)[0], "b.jpg": unit(1, seed=1)[0], "c.jpg": unit(1, seed=2)[0]}
    h5 = write_h5(tmp_path / "hash.h5", names)
    assert cli(["--descriptors", str(h5), "--num", "1", "--output", str(tmp_path / "p.txt")]) == 1
    assert "start with '#'" in capsys.readouterr().err and not (tmp_path / "p.txt").exists()
    bad = tmp_path / "latin1.h5"
    with h5py.File(bad, "w") as fd:
        for name, value in ((b"lat\xe9.jpg", unit(1)[0]), (b"b.jpg", unit(1, seed=1)[0])):
            fd.create_group(name).create_dataset("global_descriptor", data=value)
    assert cli(["--descriptors", str(bad), "--num", "1", "--output", str(tmp_path / "p.txt")]) == 1
    err = capsys.readouterr().err
    assert "not UTF-8" in err and "lat\\xe9.jpg" in err and "Traceback" not in err


def test_non_finite_descriptors_are_named(tmp_path, capsys):
    vals = {f"{c}.jpg": unit(1, seed=i)[0] for i, c in enumerate("abcd")}
    vals["c.jpg"] = vals["c.jpg"] * float("nan")
    h5 = write_h5(tmp_path / "nan.h5", vals)
    assert cli(["--descriptors", str(h5), "--num", "1", "--output", str(tmp_path / "p.txt")]) == 1
    err = capsys.readouterr().err
    assert "1 image(s)" in err and "(c.jpg)" in err and "megaloc-extract --overwrite" in err


def test_faiss_ivf_larger_than_database_is_a_one_line_error(scene, capsys):
    pytest.importorskip("faiss")
    tmp, _, _, h5 = scene
    argv = ["--descriptors", str(h5), "--num", "3", "--output", str(tmp / "fa.txt")]
    assert cli([*argv, "--index", "faiss", "--faiss-factory", "IVF1024,Flat"]) == 1
    err = capsys.readouterr().err
    assert "IVF1024 needs at least 1024 database descriptors" in err and "Traceback" not in err
    assert cli([*argv, "--index", "faiss", "--faiss-factory", "IVF4,Nonsense"]) == 1
    assert "invalid --faiss-factory 'IVF4,Nonsense'" in capsys.readouterr().err
    assert not (tmp / "fa.txt").exists()


def test_resize_max_zero_is_refused(tmp_path, data_dir, capsys):
    images = tmp_path / "images"
    images.mkdir()
    shutil.copy(sorted((data_dir / "sacre_coeur").glob("*.jpg"))[0], images / "a.jpg")
    argv = ["--images", str(images), "--num", "2", "--resize-max", "0"]
    assert cli([*argv, "--weights", str(tmp_path / "no.safetensors")]) == 1
    assert "--resize-max 0" in capsys.readouterr().err


def test_descriptor_files_of_other_models_are_refused(scene, capsys):
    tmp, _, _, h5 = scene
    other = write_h5(tmp / "netvlad.h5", {"zz/other.jpg": unit(1, dim=16)[0]})
    smaller_first = write_h5(tmp / "first.h5", {"aa/first.jpg": unit(1, dim=16)[0]})
    out = tmp / "p.txt"
    for argv in (
        ["--descriptors", str(h5), "--db-descriptors", str(smaller_first), str(h5)],
        ["--descriptors", str(h5), "--db-descriptors", str(h5), str(other)],
        ["--descriptors", str(other), "--db-descriptors", str(h5)],
    ):
        assert cli([*argv, "--num", "2", "--output", str(out)]) == 1
        err = capsys.readouterr().err
        assert "has shape (" in err or "different models" in err, err
        assert "Traceback" not in err
    assert not out.exists()
    # files that record different weights are not compared
    import h5py

    copy = tmp / "copy.h5"
    shutil.copy(h5, copy)
    for path, sha in ((h5, "aa" * 32), (copy, "bb" * 32)):
        with h5py.File(path, "a") as fd:
            fd.attrs.update(model="megaloc", weights_sha256=sha)
    assert cli(["--descriptors", str(h5), "--db-descriptors", str(copy), "--num", "2"]) == 1
    assert "were made with different weights" in capsys.readouterr().err


def test_visualize_without_images_is_refused_before_writing(scene, capsys):
    tmp, _, _, h5 = scene
    out = tmp / "p.txt"
    argv = ["--descriptors", str(h5), "--num", "2", "--output", str(out)]
    assert cli([*argv, "--visualize", str(tmp / "viz")]) == 1
    assert "--visualize needs --images" in capsys.readouterr().err
    assert not out.exists()
    assert cli([*argv, "--min-score", "nan"]) == 1
    assert "--min-score must be a finite number" in capsys.readouterr().err
    assert not out.exists()
    for bad, message in (
        (["--set", "num=abc"], "num (from --set) must be an integer >= 0, not 'abc'"),
        (["--set", "num=2.5"], "num (from --set) must be an integer >= 0, not 2.5"),
        (["--set", "unique=maybe"], "unique (from --set) must be true, false or null"),
        (["--memory-budget", "nan"], "--memory-budget must be a finite number > 0"),
        (["--memory-budget", "0"], "--memory-budget must be a finite number > 0"),
        (["--num", "-1"], "--num must be an integer >= 0, not -1"),
        (["--num", "0"], "nothing to do: --num and --sequential are both 0"),
        (["--set", "foo=1"], "unknown option 'foo'; known options here"),
        (["--set", "min_score=abc"], "min_score (from --set) must be a finite number, not 'abc'"),
    ):
        assert cli([*argv, *bad]) == 1
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err
    assert not out.exists()


def test_a_file_still_being_extracted_is_flagged(scene, caplog):
    tmp, _, _, h5 = scene
    (tmp / "feats.h5.partial").mkdir()  # the journal of an interrupted megaloc-extract
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.pairs"):
        stage.main({"num": 2}, h5, tmp / "p.txt")
    assert "unfinished extraction" in caplog.text and "rerun the megaloc-extract" in caplog.text


def test_pairs_never_replace_descriptors_or_foreign_pictures(scene, tmp_path, capsys):
    tmp, _, _, h5 = scene
    before = h5.read_bytes()
    for out in (h5, tmp / "other.h5"):  # the input itself; any HDF5 name
        argv = ["--descriptors", str(h5), "--num", "2", "--output", str(out), "--overwrite"]
        assert cli(argv) == 1
        assert "--output" in capsys.readouterr().err
    assert h5.read_bytes() == before and not (tmp / "other.h5").exists()
    link = tmp / "feats.txt"
    link.symlink_to(h5)  # the same file under a text name
    assert cli(["--descriptors", str(h5), "--num", "2", "--output", str(link), "--overwrite"]) == 1
    assert "is the descriptor file" in capsys.readouterr().err and h5.read_bytes() == before
    # --visualize over files no run wrote: refused before any work unless --overwrite
    images = copy_images(tmp_path / "img", {"a.jpg": "lund/images/01.jpg"})
    viz = tmp_path / "viz"
    viz.mkdir()
    (viz / "pair_matrix.png").write_text("my own file")
    argv = ["--images", str(images), "--num", "1", "--output", str(tmp_path / "p.txt")]
    assert cli([*argv, "--visualize", str(viz), "--weights", str(tmp_path / "none")]) == 1
    err = capsys.readouterr().err
    assert "no megaloc run wrote (pair_matrix.png)" in err and "--overwrite" in err
    assert (viz / "pair_matrix.png").read_text() == "my own file"


def test_picture_folders_tell_a_runs_leftovers_from_the_users_files(tmp_path):
    from megaloc_sfm.io.pictures import (
        PictureFolderError,
        check_no_foreign_pictures,
        clear_pictures,
        interrupted_leftovers,
        start_pictures,
    )

    folder = tmp_path / "pred"
    start_pictures(folder, [folder / "0000_a.png", folder / "predictions.tsv"])
    (folder / "0000_a.png.tmp").write_bytes(b"half a picture")  # killed while writing it
    (folder / "predictions.tsv.4242.tmp").write_text("half a table")
    assert interrupted_leftovers(folder)  # the rerun may replace them
    (folder / "notes.txt").write_text("mine")
    assert not interrupted_leftovers(folder)
    with pytest.raises(PictureFolderError, match=r"1 file\(s\) that no megaloc run wrote"):
        check_no_foreign_pictures(folder, "--x")
    check_no_foreign_pictures(folder, "--x", ["rows", "pair_matrix.png"])  # cannot be drawn over
    (folder / "rows").mkdir()
    (folder / "rows" / "0000_a.png").write_text("mine too")
    with pytest.raises(PictureFolderError, match=r"rows/0000_a\.png"):
        check_no_foreign_pictures(folder, "--x", ["rows", "pair_matrix.png"])
    clear_pictures(folder)
    assert sorted(p.name for p in folder.iterdir()) == [
        ".megaloc-pictures.partial", "notes.txt", "rows",
    ]  # fmt: skip


def test_descriptor_files_that_disagree_on_a_name_are_refused(tmp_path, capsys):
    """--descriptors a.h5 b.h5 is one collection, as merged: a stale copy must not win."""
    v = unit(5, 16, seed=4)
    a = write_h5(tmp_path / "a.h5", {f"im{i}.jpg": v[i] for i in range(3)})
    same = write_h5(tmp_path / "same.h5", {"im2.jpg": v[2] + 5e-6, "im3.jpg": v[3]})
    stale = write_h5(tmp_path / "stale.h5", {"im2.jpg": -v[2], "im4.jpg": v[4]})
    out = tmp_path / "p.txt"
    base = ["--num", "2", "--output", str(out)]
    assert cli(["--descriptors", str(a), str(same), *base]) == 0  # equal copies are one image
    assert len(read_pairs(out)) == 4 * 2 - 3  # 4 images, unique pairs
    for files in ((a, stale), (stale, a)):
        assert cli(["--descriptors", *map(str, files), *base, "--overwrite"]) == 1
        err = capsys.readouterr().err
        assert "'im2.jpg' is in" in err and "different descriptors" in err, err
