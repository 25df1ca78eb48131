"""megaloc-pairs and megaloc_sfm.pairs: hloc-layout HDF5 in, pairs files out."""

from __future__ import annotations

import logging
import os
import shutil

import numpy as np
import pycolmap
import pytest
from conftest import unit, write_h5

from megaloc_sfm import pairs as stage
from megaloc_sfm.cli.pairs import main as cli
from megaloc_sfm.io.pairs import read_image_list, read_pairs


def expected(q: np.ndarray, d: np.ndarray, qn, dn, k):
    """Reference pairs: per query, the k best database names by decreasing score, not itself."""
    S = q.astype(np.float64) @ d.astype(np.float64).T
    out = []
    for r, a in enumerate(qn):
        order = [j for j in np.argsort(-S[r], kind="stable") if dn[j] != a][:k]
        out.extend((a, dn[j]) for j in order)
    return out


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

    # clamped per query: one in the database gets at most N_db - 1, others N_db
    ret = stage.retrieve({"num": 10}, h5, db_model=model)
    got = {q: int((row >= 0).sum()) for q, row in zip(ret.query_names, ret.indices, strict=True)}
    assert got == {n: 3 if n in ret.db_names else 4 for n in [*names, "new/q.jpg"]}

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
    # the image list is a pipe, like `--image-list <(ls images)`: it can be read once only
    read_end, write_end = os.pipe()
    os.write(write_end, "\n".join(sorted(p.name for p in images.iterdir())).encode() + b"\n")
    os.close(write_end)
    try:
        assert cli([*argv, "--image-list", f"/dev/fd/{read_end}"]) == 0
    finally:
        os.close(read_end)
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
    # --descriptors FOLDER/ with --images: the preset's default file in it (reused here)
    again = [*argv[:5], str(out2), *argv[6:], "--descriptors", f"{tmp_path}/"]
    assert cli([*again, "--visualize", str(viz)]) == 1
    assert read_pairs(out2) == read_pairs(out)
    assert len(list((viz / "rows").glob("*.png"))) == 5  # one row per query (5 readable)
    assert (viz / "pair_matrix.png").is_file()
    # a query list naming the unreadable image: the others still get their pairs
    qlist = tmp_path / "queries.txt"
    qlist.write_text(f"broken.jpg\ncopy_of_second.jpg\n{photos[0].name}\n")
    out3 = tmp_path / "pairs3.txt"
    assert cli([*again[:5], str(out3), *again[6:], "--query-list", str(qlist)]) == 1
    assert {a for a, _ in read_pairs(out3)} == {"copy_of_second.jpg", photos[0].name}


def test_output_folder_gets_the_default_name(scene):
    tmp, _, _, h5 = scene
    folder = tmp / "exports"
    folder.mkdir()
    got = stage.main({"num": 3}, h5, folder)  # existing folder
    assert got == folder / "pairs-megaloc-top3.txt" and read_pairs(got)
    with pytest.raises(stage.PairsError, match=r"pairs-megaloc-top3\.txt exists"):
        stage.main({"num": 3}, h5, folder)
    new = str(tmp / "new") + "/"  # a missing folder named with a trailing slash
    assert cli(["--descriptors", str(h5), "--num", "2", "--output", new]) == 0
    assert read_pairs(tmp / "new" / "pairs-megaloc-top2.txt") == read_pairs(
        stage.main({"num": 2}, h5, tmp / "flat.txt")
    )
    # --descriptors FOLDER: the default descriptor file in it
    shutil.copy(h5, folder / "global-feats-megaloc.h5")
    assert cli(["--descriptors", str(folder), "--num", "2"]) == 0
    assert read_pairs(folder / "pairs-megaloc-top2.txt") == read_pairs(tmp / "flat.txt")


def test_main_accepts_conf_keys_as_keywords(scene):
    tmp, names, x, h5 = scene
    out = stage.main(None, h5, tmp / "kw.txt", num=3, unique=False, query_prefix="seq1/")
    assert read_pairs(out) == expected(x[:6], x, names[:6], names, 3)
    with pytest.raises(TypeError, match=r"nmu.*accepted: .*num"):
        stage.main(None, h5, tmp / "typo.txt", nmu=3)
    with pytest.raises(stage.ConfigError, match="index"):
        stage.main(None, h5, tmp / "bad.txt", index="annoy")
    assert not (tmp / "typo.txt").exists() and not (tmp / "bad.txt").exists()


def test_sequential_only_needs_no_model_or_descriptors(tmp_path, data_dir):
    images = tmp_path / "images"
    (images / "day2").mkdir(parents=True)
    photos = sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:5]
    for p in photos[:3]:
        shutil.copy(p, images / p.name)
    for p in photos[3:]:
        shutil.copy(p, images / "day2" / p.name)
    out = tmp_path / "seq.txt"
    argv = ["--images", str(images), "--num", "0", "--sequential", "1", "--output", str(out)]
    assert cli([*argv, "--weights", str(tmp_path / "no_weights.safetensors")]) == 0
    top = [p.name for p in photos[:3]]
    assert read_pairs(out) == [
        (top[0], top[1]),
        (top[1], top[2]),
        tuple(f"day2/{p.name}" for p in photos[3:]),
    ]
    assert not list(tmp_path.glob("*.h5"))  # nothing extracted


def test_every_option_has_a_help_text():
    from megaloc_sfm.cli.pairs import build_parser

    missing = [a.option_strings for a in build_parser()._actions if not a.help]
    assert missing == []


def test_several_query_files_are_one_collection(scene):
    tmp, names, x, h5 = scene
    a = write_h5(tmp / "a.h5", dict(zip(names[:5], x[:5], strict=True)))
    b = write_h5(tmp / "b.h5", dict(zip(names[5:], x[5:], strict=True)))
    out, ref = tmp / "ab.txt", tmp / "ref.txt"
    assert cli(["--descriptors", str(a), str(b), "--num", "3", "--output", str(out)]) == 0
    assert cli(["--descriptors", str(h5), "--num", "3", "--output", str(ref)]) == 0
    assert read_pairs(out) == read_pairs(ref)


def test_repeated_set_keeps_every_override(scene, capsys):
    tmp, names, x, h5 = scene
    out = tmp / "p.txt"
    argv = ["--descriptors", str(h5), "--num", "3", "--output", str(out)]
    assert cli([*argv, "--set", "num=2", "--set", "unique=false"]) == 0
    assert read_pairs(out) == expected(x, x, names, names, 2)
    out.unlink()
    assert cli([*argv, "--set", "num=2", "--set", "bogus=1"]) == 1
    assert "bogus" in capsys.readouterr().err and not out.exists()
