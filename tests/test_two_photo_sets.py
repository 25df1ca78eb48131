"""Queries and database of two folders whose names repeat (data/corridor's query/ and ref/):
a name of one is another photo than the same name of the other."""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import unit, write_h5

from megaloc_sfm import viz
from megaloc_sfm.cli.pairs import main as pairs_cli
from megaloc_sfm.cli.viz import main as viz_cli
from megaloc_sfm.errors import UserError
from megaloc_sfm.io.h5 import DescriptorFileError, read_descriptors
from megaloc_sfm.io.pairs import read_pairs
from megaloc_sfm.io.pixels import max_pixels

NAMES = [f"{i:07d}.jpg" for i in range(6)]


def _rooted(path: Path, vectors: np.ndarray, root: Path) -> Path:
    write_h5(path, dict(zip(NAMES, vectors, strict=True)))
    with h5py.File(path, "a") as fd:  # as megaloc-extract records it
        fd.attrs["image_root"] = str(root)
    return path


@pytest.fixture
def two_sets(tmp_path: Path, data_dir: Path):
    root = data_dir / "corridor"
    q = _rooted(tmp_path / "q.h5", unit(6, 16, seed=7), root / "query")
    d = _rooted(tmp_path / "d.h5", unit(6, 16, seed=8), root / "ref")
    return root, q, d


def test_pairs_of_two_folders_keep_namesakes_and_every_partner(two_sets, tmp_path):
    root, q, d = two_sets
    out = tmp_path / "p.txt"
    assert pairs_cli(["--descriptors", str(q), "--db-descriptors", str(d), "--num", "3",
                      "--output", str(out)]) == 0  # fmt: skip
    pairs = read_pairs(out)
    assert len(pairs) == 6 * 3  # no self-exclusion, no unique default
    qv, dv = read_descriptors(q)[1], read_descriptors(d)[1]
    best = np.argsort(-(qv @ dv.T), axis=1, kind="stable")[:, :3]
    assert pairs == [(NAMES[i], NAMES[j]) for i in range(6) for j in best[i]]
    assert any(a == b for a, b in pairs)  # a query and its namesake, another photo
    # one folder's files (the same image_root): a name is one photo, never its own partner
    same = _rooted(tmp_path / "d2.h5", unit(6, 16, seed=8), root / "query")
    assert pairs_cli(["--descriptors", str(q), "--db-descriptors", str(same), "--num", "3",
                      "--output", str(out), "--overwrite"]) == 0  # fmt: skip
    assert all(a != b for a, b in read_pairs(out))


def test_pairs_visualize_refuses_a_database_of_another_folder(two_sets, tmp_path, capsys):
    root, q, d = two_sets
    argv = ["--descriptors", str(q), "--db-descriptors", str(d), "--num", "3", "--output",
            str(tmp_path / "p.txt"), "--images", str(root / "query"), "--visualize",
            str(tmp_path / "viz")]  # fmt: skip
    assert pairs_cli(argv) == 1
    assert "megaloc-viz rows --images" in capsys.readouterr().err
    assert not (tmp_path / "p.txt").exists() and not (tmp_path / "viz").exists()


def test_rows_of_one_file_never_show_the_query_itself(tmp_path, data_dir, monkeypatch):
    images = data_dir / "corridor" / "ref"
    h5 = _rooted(tmp_path / "all.h5", unit(6, 16, seed=3), images)
    pairs = [(NAMES[0], NAMES[i]) for i in (1, 2)] + [(NAMES[3], NAMES[4])]
    calls = []
    monkeypatch.setattr(
        viz, "save_retrieval_row", lambda q, p, out, *a, **k: calls.append((q, p)) or out
    )
    viz.save_pair_rows(pairs, images, tmp_path / "r", descriptors=h5, db_descriptors=h5,
                       num_queries=0, k=5, num=1)  # fmt: skip
    for q, partners in calls:
        names = [p.name for p in partners]
        assert q.name not in names and len(names) == len(set(names)), names  # once each


def test_copies_in_a_file_of_merged_dtypes_compare_at_float16(tmp_path):
    x = unit(1, 8, seed=2)[0]
    a = write_h5(tmp_path / "a.h5", {"n.jpg": x}, half=True)
    with h5py.File(a, "a") as fd:
        fd.attrs["dtype"], fd.attrs["precision"] = "float16,float32", "fp32"
    b = write_h5(tmp_path / "b.h5", {"n.jpg": x})
    with h5py.File(b, "a") as fd:
        fd.attrs["dtype"], fd.attrs["precision"] = "float32", "fp32"
    for files in ([a, b], [b, a]):  # either order
        assert read_descriptors(files)[0] == ["n.jpg"]
    c = write_h5(tmp_path / "c.h5", {"n.jpg": -x})
    with pytest.raises(DescriptorFileError):
        read_descriptors([a, c])


@pytest.mark.parametrize("value", ["abc", "inf", "-5"])
def test_a_bad_pixel_limit_is_one_line_before_any_work(value, tmp_path, data_dir, monkeypatch,
                                                       capsys):  # fmt: skip
    from megaloc_sfm.cli.extract import main as extract_cli

    monkeypatch.setenv("MEGALOC_SFM_MAX_PIXELS", value)
    with pytest.raises(UserError, match="MEGALOC_SFM_MAX_PIXELS must be a number"):
        max_pixels()
    out = tmp_path / "d.h5"
    argv = ["--images", str(data_dir / "corridor" / "query"), "--output", str(out),
            "--weights", str(tmp_path / "none.safetensors")]  # fmt: skip
    assert extract_cli(argv) == 1
    assert "MEGALOC_SFM_MAX_PIXELS" in capsys.readouterr().err and not os.path.exists(out)


def test_missing_files_are_refused_before_old_pictures_go(two_sets, tmp_path, capsys):
    root, q, d = two_sets
    out = tmp_path / "rows"
    base = ["rows", "--images", str(root / "ref"), "--output", str(out)]
    assert viz_cli([*base, "--descriptors", str(d), "--num-queries", "2", "--k", "1"]) == 0
    before = sorted(out.iterdir())
    pairs = tmp_path / "p.txt"
    pairs.write_text(f"{NAMES[0]} {NAMES[1]}\n{NAMES[1]} {NAMES[0]}\n")  # names repeat
    for extra in (["--pairs", str(tmp_path / "none.txt")],
                  ["--pairs", str(pairs), "--query-images", str(root / "query"),
                   "--descriptors", str(q), "--db-descriptors", str(tmp_path / "none.h5")],
                  ["--pairs", str(pairs), "--query-images", str(root / "query"),
                   "--descriptors", str(q)]):  # fmt: skip
        assert viz_cli([*base, "--overwrite", *extra]) == 1
        assert "megaloc-viz" in capsys.readouterr().err
        assert sorted(out.iterdir()) == before
