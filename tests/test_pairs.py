"""megaloc-pairs and megaloc_sfm.pairs: hloc-layout HDF5 in, pairs files out."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import h5py
import numpy as np
import pycolmap
import pytest

from megaloc_sfm import pairs as stage
from megaloc_sfm.cli.pairs import main as cli
from megaloc_sfm.io.pairs import PairsFileError, read_image_list, read_pairs, write_pairs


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


def expected(q: np.ndarray, d: np.ndarray, qn, dn, k):
    """Reference pairs: per query, the k best database names by decreasing score, not itself."""
    S = q.astype(np.float64) @ d.astype(np.float64).T
    out = []
    for r, a in enumerate(qn):
        order = [j for j in np.argsort(-S[r], kind="stable") if dn[j] != a][:k]
        out.extend((a, dn[j]) for j in order)
    return out


@pytest.fixture
def scene(tmp_path):
    names = [f"seq{s}/frame{i:03d}.jpg" for s in (1, 2) for i in range(6)]
    x = unit(len(names))
    return tmp_path, names, x, write_h5(tmp_path / "feats.h5", dict(zip(names, x, strict=True)))


def test_pairs_from_descriptors_match_reference(scene):
    tmp, names, x, h5 = scene
    out = tmp / "pairs.txt"
    assert cli(["--descriptors", str(h5), "--num", "3", "--output", str(out), "--no-unique"]) == 0
    pairs = read_pairs(out)
    assert pairs == expected(x, x, names, names, 3)
    assert all(a != b for a, b in pairs)


def test_unique_is_default_for_the_same_set(scene):
    tmp, names, x, h5 = scene
    out = tmp / "pairs.txt"
    assert cli(["--descriptors", str(h5), "--num", "4", "--output", str(out)]) == 0
    pairs = read_pairs(out)
    full = expected(x, x, names, names, 4)
    seen, want = set(), []
    for p in full:
        if frozenset(p) not in seen:
            seen.add(frozenset(p))
            want.append(p)
    assert pairs == want and len(pairs) < len(full)


def test_default_output_name_and_no_overwrite(scene):
    tmp, _, _, h5 = scene
    assert cli(["--descriptors", str(h5), "--num", "2"]) == 0
    out = tmp / "pairs-megaloc-top2.txt"
    before = out.read_text()
    assert before
    assert cli(["--descriptors", str(h5), "--num", "2"]) == 1  # refuses to overwrite
    assert out.read_text() == before
    assert cli(["--descriptors", str(h5), "--num", "1", "--output", str(out), "--overwrite"]) == 0
    assert out.read_text() != before


def test_query_and_db_selection_by_prefix_and_list(scene):
    tmp, names, x, h5 = scene
    ret = stage.retrieve({"num": 2}, h5, query_prefix="seq1/", db_prefix=["seq2/"])
    assert ret.query_names == names[:6] and ret.db_names == names[6:]
    pairs = stage.build_pairs(ret, stage.get_conf({"num": 2}))
    assert pairs == expected(x[:6], x[6:], names[:6], names[6:], 2)  # different sets: not unique

    qlist = tmp / "queries.txt"
    qlist.write_text("# queries\nseq2/frame001.jpg SIMPLE_RADIAL 640 480 500 320 240 0\n\n")
    dlist = tmp / "db.txt"
    dlist.write_text("\n".join(names[:3]) + "\n")
    assert read_image_list(qlist) == ["seq2/frame001.jpg"]
    out = tmp / "p.txt"
    args = ["--descriptors", str(h5), "--num", "5", "--output", str(out)]
    assert cli([*args, "--query-list", str(qlist), "--db-list", str(dlist)]) == 0
    assert read_pairs(out) == expected(x[7:8], x[:3], names[7:8], names[:3], 3)


def test_db_descriptors_from_several_files(scene):
    tmp, names, x, _ = scene
    q = {f"query/q{i}.jpg": v for i, v in enumerate(unit(3, seed=5))}
    qh5 = write_h5(tmp / "queries.h5", q)
    shards = [
        write_h5(tmp / "db0.h5", dict(zip(names[:5], x[:5], strict=True))),
        write_h5(tmp / "db1.h5", dict(zip(names[5:], x[5:], strict=True))),
    ]
    out = tmp / "p.txt"
    argv = ["--descriptors", str(qh5), "--db-descriptors", *map(str, shards), "--num", "4"]
    assert cli([*argv, "--output", str(out)]) == 0
    assert read_pairs(out) == expected(np.stack(list(q.values())), x, list(q), names, 4)


def test_db_model_uses_registered_images(tmp_path):
    rec = pycolmap.synthesize_dataset(
        pycolmap.SyntheticDatasetOptions(num_rigs=1, num_frames_per_rig=5, num_points3D=30)
    )
    dropped = rec.images[5]
    rec.deregister_frame(dropped.frame_id)
    model = tmp_path / "sparse"
    model.mkdir()
    rec.write(str(model))
    names = sorted(im.name for im in rec.images.values())
    query = {"new/q.jpg": unit(1, seed=9)[0]}
    h5 = write_h5(tmp_path / "f.h5", {**dict(zip(names, unit(5), strict=True)), **query})
    ret = stage.retrieve({"num": 10}, h5, query_prefix="new/", db_model=model)
    assert ret.db_names == sorted(n for n in names if n != dropped.name)
    assert ret.indices.shape == (1, 4)  # clamped to the 4 registered images

    (tmp_path / "empty").mkdir()
    with pytest.raises(stage.PairsError, match="db-model"):
        stage.retrieve({"num": 2}, h5, db_model=tmp_path / "empty")


def test_sequential_adds_neighbours_per_folder_without_duplicates(scene):
    _, names, _, _ = scene
    seq = stage.sequential_pairs(names, 2)
    assert ("seq1/frame000.jpg", "seq1/frame001.jpg") in seq
    assert ("seq1/frame000.jpg", "seq1/frame002.jpg") in seq
    assert ("seq1/frame005.jpg", "seq2/frame000.jpg") not in seq  # no pair across folders
    assert len(seq) == 2 * (5 + 4)

    _, names, x, h5 = scene
    conf = stage.get_conf({"num": 1, "sequential": 2})
    pairs = stage.build_pairs(stage.retrieve(conf, h5), conf)
    keys = [frozenset(p) for p in pairs]
    assert len(keys) == len(set(keys))
    assert set(map(frozenset, seq)) <= set(keys)
    retrieved = stage.unique_pairs(expected(x, x, names, names, 1))
    assert pairs[: len(retrieved)] == retrieved  # retrieved first, sequential after


def test_min_score_and_clamping_warning(scene, caplog):
    _, _, x, h5 = scene
    with caplog.at_level(logging.WARNING):
        ret = stage.retrieve({"num": 50, "min_score": 0.2}, h5)
    assert "using 11" in caplog.text
    S = x @ x.T
    for r, row in enumerate(ret.indices):
        got = row[row >= 0]
        assert len(got) == int(((S[r] >= 0.2) & (np.arange(len(x)) != r)).sum())
        assert np.all(ret.scores[r, : len(got)] >= 0.2)


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--query-prefix", "nothere/"], "starts with 'nothere/'"),
        (["--db-list", "MISSING"], "image list not found"),
        (["--min-score", "2"], "no pair found"),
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


def test_faiss_index_gives_the_same_pairs(scene):
    pytest.importorskip("faiss")
    tmp, _, _, h5 = scene
    a, b = tmp / "a.txt", tmp / "b.txt"
    assert cli(["--descriptors", str(h5), "--num", "3", "--output", str(a)]) == 0
    assert (
        cli(["--descriptors", str(h5), "--num", "3", "--output", str(b), "--index", "faiss"]) == 0
    )
    assert read_pairs(a) == read_pairs(b)


def test_pairs_file_accepted_by_pycolmap_imported_matching(tmp_path):
    db_path = tmp_path / "database.db"
    db = pycolmap.Database.open(str(db_path))
    rec = pycolmap.synthesize_dataset(
        pycolmap.SyntheticDatasetOptions(num_rigs=1, num_frames_per_rig=6, num_points3D=40), db
    )
    db.clear_matches()
    db.clear_two_view_geometries()
    db.close()
    names = sorted(im.name for im in rec.images.values())
    h5 = write_h5(tmp_path / "f.h5", dict(zip(names, unit(len(names)), strict=True)), half=True)
    out = tmp_path / "pairs.txt"
    assert cli(["--descriptors", str(h5), "--num", "2", "--output", str(out)]) == 0
    pairs = read_pairs(out)
    pycolmap.match_image_pairs(
        str(db_path),
        pairing_options=pycolmap.ImportedPairingOptions(match_list_path=str(out)),
        device=pycolmap.Device.cpu,
    )
    db = pycolmap.Database.open(str(db_path))
    pair_ids, _ = db.read_all_matches()
    id2name = {im.image_id: im.name for im in db.read_all_images()}
    db.close()
    matched = {frozenset(id2name[i] for i in pycolmap.pair_id_to_image_pair(p)) for p in pair_ids}
    assert matched == {frozenset(p) for p in pairs}


def test_identical_photos_retrieve_each_other_first(tmp_path, data_dir, fill_rule_weights):
    images = tmp_path / "images"
    images.mkdir()
    photos = sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:4]
    for p in photos:
        shutil.copy(p, images / p.name)
    shutil.copy(photos[1], images / "copy_of_second.jpg")
    out = tmp_path / "pairs.txt"
    argv = ["--images", str(images), "--num", "2", "--output", str(out), "--no-unique"]
    argv += ["--conf", "megaloc-168", "--weights", str(fill_rule_weights)]
    assert cli(argv) == 0
    assert (tmp_path / "global-feats-megaloc-168.h5").is_file()  # next to the pairs output
    first = {}
    for a, b in read_pairs(out):
        first.setdefault(a, b)
    assert first["copy_of_second.jpg"] == photos[1].name
    assert first[photos[1].name] == "copy_of_second.jpg"
    # a second run reuses the descriptors file (nothing to extract) and agrees;
    # a corrupt file is skipped (exit status 1), the others still get their pairs
    (images / "broken.jpg").write_text("not a jpeg")
    out2 = tmp_path / "pairs2.txt"
    viz = tmp_path / "viz"
    assert cli([*argv[:5], str(out2), *argv[6:], "--visualize", str(viz)]) == 1
    assert read_pairs(out2) == read_pairs(out)
    assert len(list((viz / "rows").glob("*.png"))) == 5  # one row per query (5 readable)
    assert (viz / "pair_matrix.png").is_file()
