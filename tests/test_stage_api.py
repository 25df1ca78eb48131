"""The stages' Python API is as safe as their CLIs and takes the same defaults.

pairs.main never writes over a descriptor file and reads a descriptor folder; evaluate's
cache follows every setting that changes descriptors; the extract conf is checked type by
type; extract.main and evaluate.main take hloc-style folders and defaults.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import h5py
import pytest

from megaloc_sfm import evaluate as ev
from megaloc_sfm import extract
from megaloc_sfm import pairs as stage
from megaloc_sfm.config import ConfigError
from megaloc_sfm.io.h5 import read_attrs, read_descriptors
from megaloc_sfm.io.pairs import read_pairs

PRESET = "megaloc-max168"  # small inputs: fast on a CPU

# ----------------------------------------------------------------------------- pairs (G2)


def test_pairs_main_never_writes_over_descriptors(scene):
    tmp, _, _, h5 = scene
    victim = tmp / "victim.h5"
    shutil.copy(h5, victim)
    before = victim.read_bytes()
    with pytest.raises(stage.PairsError, match=r"^output .*victim\.h5 ends in \.h5"):
        stage.main(None, victim, victim, overwrite=True, num=5)
    with pytest.raises(stage.PairsError, match=r"ends in \.h5"):  # any HDF5 name
        stage.main(None, h5, tmp / "pairs.h5", overwrite=True, num=2)
    link = tmp / "feats.txt"
    link.symlink_to(victim)  # the input under a text name
    with pytest.raises(stage.PairsError, match="is the descriptor file"):
        stage.main(None, victim, link, overwrite=True, num=2)
    copy = tmp / "copy.txt"  # a descriptor file under a text name, not an input
    shutil.copy(h5, copy)
    with pytest.raises(stage.PairsError, match="is an HDF5 file"):
        stage.main(None, victim, copy, overwrite=True, num=2)
    db = tmp / "db.dat"  # a database file of another name
    shutil.copy(h5, db)
    with pytest.raises(stage.PairsError, match="is the descriptor file"):
        stage.main(None, victim, db, overwrite=True, num=2, db_descriptors=db)
    assert victim.read_bytes() == before and copy.read_bytes() == h5.read_bytes()
    assert not (tmp / "pairs.h5").exists() and db.read_bytes() == h5.read_bytes()
    # another existing file: only with overwrite, and messages name the arguments
    mine = tmp / "notes.txt"
    mine.write_text("my notes\n")
    with pytest.raises(stage.PairsError, match=r"exists; pass overwrite=True or another output"):
        stage.main(None, h5, mine, num=2)
    assert mine.read_text() == "my notes\n"
    assert read_pairs(stage.main(None, h5, mine, overwrite=True, num=2))


def test_pairs_main_reads_a_descriptor_folder(scene):
    tmp, _, _, h5 = scene
    folder = tmp / "feats"
    folder.mkdir()
    with pytest.raises(stage.PairsError, match=r"is a folder without global-feats-megaloc\.h5"):
        stage.main({"num": 2}, folder, tmp / "p.txt")
    shutil.copy(h5, folder / "other.h5")
    with pytest.raises(stage.PairsError, match=r"give one of its files: other\.h5"):
        stage.main({"num": 2}, folder, tmp / "p.txt")
    shutil.copy(h5, folder / "global-feats-megaloc.h5")
    got = stage.main({"num": 2}, folder, tmp / "p.txt")
    assert read_pairs(got) == read_pairs(stage.main({"num": 2}, h5, tmp / "ref.txt"))
    # without an output: the pairs go beside the descriptors, as megaloc-pairs puts them
    assert stage.main({"num": 2}, folder, None) == folder / "pairs-megaloc-top2.txt"
    with pytest.raises(stage.PairsError, match=r"give image_dir .* or descriptors"):
        stage.main({"num": 2}, None, tmp / "q.txt")


def test_pairs_main_takes_an_image_folder(tmp_path, data_dir):
    images = tmp_path / "images"
    images.mkdir()
    for p in sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:3]:
        shutil.copy(p, images / p.name)
    out = stage.main({"num": 0, "sequential": 1}, None, tmp_path / "seq.txt", image_dir=images)
    names = sorted(p.name for p in images.iterdir())
    assert read_pairs(out) == [(names[0], names[1]), (names[1], names[2])]
    with pytest.raises(stage.PairsError, match="image_list needs image_dir"):
        stage.main({"num": 2}, tmp_path / "f.h5", tmp_path / "p.txt", image_list=names)


def test_a_descriptor_folder_yet_to_be_made_with_images(tmp_path, data_dir, fill_rule_weights):
    """``--descriptors d2/`` (a folder that does not exist yet, named so by its slash) holds
    the preset's file, as the README says, also when the stage creates it."""
    from megaloc_sfm.cli.pairs import main

    images = tmp_path / "images"
    images.mkdir()
    for p in sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:3]:
        shutil.copy(p, images / p.name)
    argv = ["--images", str(images), "--num", "2", "--resize-max", "168"]
    argv += ["--descriptors", f"{tmp_path / 'd2'}/", "--output", str(tmp_path / "p.txt")]
    assert main([*argv, "--weights", str(fill_rule_weights)]) == 0
    assert (tmp_path / "d2" / "global-feats-megaloc-max168.h5").is_file()
    assert len(read_pairs(tmp_path / "p.txt")) == 3


# ----------------------------------------------------------------------------- extract (G8, G9)


@pytest.mark.parametrize(
    ("conf", "message"),
    [
        ({"model": {"name": "netvlad"}}, r"model\.name 'netvlad' .* known: megaloc"),
        ({"model": "megaloc"}, "model must be a mapping of name"),
        ({"as_half": "no"}, "as_half must be true or false, not 'no'"),
        ({"preprocessing": {"antialias": 1}}, "preprocessing.antialias must be true or false"),
        ({"batch_size": "abc"}, "batch_size must be an integer >= 1, not 'abc'"),
        ({"batch_size": 0}, "batch_size must be an integer >= 1, not 0"),
        ({"num_workers": 1.5}, "num_workers must be an integer >= 0, not 1.5"),
        ({"fold_every": True}, "fold_every must be an integer >= 1, not True"),
        ({"preprocessing": 224}, r"preprocessing must be a mapping of resize, .*not 224"),
        ({"output": 3}, "output must be a file name"),
        ({"precision": "fp8"}, "precision must be one of fp32, bf16, fp16, not 'fp8'"),
    ],
)
def test_extract_conf_is_checked_type_by_type(conf, message):
    with pytest.raises(ConfigError, match=message):
        extract.get_conf(conf)


def test_extract_main_writes_the_presets_file_in_a_folder(tmp_path, data_dir, fill_rule_model):
    images = tmp_path / "img"
    images.mkdir()
    shutil.copy(data_dir / "corridor/query/0000000.jpg", images / "a.jpg")
    conf = {**extract.get_conf(PRESET), "num_workers": 0, "device": "cpu"}
    export = tmp_path / "exports"
    export.mkdir()
    got = extract.main(conf, images, export, model=fill_rule_model)
    assert got == export / "global-feats-megaloc-max168.h5" and read_descriptors(got)[0] == [
        "a.jpg"
    ]
    new = extract.main(conf, images, f"{tmp_path}/new/", model=fill_rule_model)
    assert new == tmp_path / "new" / "global-feats-megaloc-max168.h5" and new.is_file()
    # hloc passes its export_dir as a Path, which has no trailing "/": a folder yet to be made
    made = extract.main(conf, images, tmp_path / "outputs" / "demo", model=fill_rule_model)
    assert made == tmp_path / "outputs/demo/global-feats-megaloc-max168.h5" and made.is_file()
    (export / "notes.txt").write_text("x")
    with pytest.raises(extract.ExtractError, match=r"^output must be an HDF5 file path"):
        extract.main(conf, images, export / "notes.txt", model=fill_rule_model)


# ----------------------------------------------------------------------------- evaluate (G3, G9)


@pytest.fixture
def small_set(tmp_path: Path, data_dir: Path):
    corridor = data_dir / "corridor"
    db_dir, q_dir = tmp_path / "ref", tmp_path / "query"
    db_dir.mkdir()
    q_dir.mkdir()
    for i in range(0, 12, 3):  # 4 database and 4 query images
        shutil.copy(corridor / "ref" / f"{i:07d}.jpg", db_dir)
        shutil.copy(corridor / "query" / f"{i + 1:07d}.jpg", q_dir)
    return db_dir, q_dir, corridor / "ground_truth.txt"


def _eval(small_set, cache, model, **overrides):
    db_dir, q_dir, gt = small_set
    conf = {"extract": PRESET, "extract_overrides": {"num_workers": 0, **overrides}}
    conf["recall_at"] = [1]
    return ev.evaluate(conf, db_dir, q_dir, ground_truth=gt, cache_dir=cache, model=model)


def test_evaluate_cache_follows_the_descriptor_settings(tmp_path, small_set, fill_rule_model):
    cache = tmp_path / "cache"
    base = _eval(small_set, cache, fill_rule_model)
    files = sorted(cache.glob("*.h5"))
    assert len(files) == 2
    mtimes = [f.stat().st_mtime_ns for f in files]
    # speed-only settings share the cache: nothing extracted again
    _eval(small_set, cache, fill_rule_model, batch_size=1, device="cpu", fold_every=7)
    assert sorted(cache.glob("*.h5")) == files and [f.stat().st_mtime_ns for f in files] == mtimes
    # other preprocessing, or float16 storage: their own cache files, recorded as such
    small = _eval(small_set, cache, fill_rule_model, preprocessing={"resize_max": 126})
    half = _eval(small_set, cache, fill_rule_model, as_half=True)
    made = sorted(set(cache.glob("*.h5")) - set(files))
    assert len(made) == 4
    assert small["settings"]["descriptors"]["preprocessing"]["resize_max"] == 126
    assert half["settings"]["descriptors"]["as_half"] is True
    assert base["settings"]["descriptors"]["preprocessing"]["resize_max"] == 168
    got = {(str(read_attrs(f)["preprocessing"]), str(read_attrs(f)["dtype"])) for f in made}
    assert len(got) == 2 and {d for _, d in got} == {"float16", "float32"}
    assert any('"resize_max": 126' in p for p, _ in got)
    # a cached file that records other settings (written by other code) is described anew
    with h5py.File(files[0], "a") as fd:
        fd.attrs["preprocessing"] = '{"resize": 322}'
    _eval(small_set, cache, fill_rule_model)
    assert '"resize_max": 168' in str(read_attrs(files[0])["preprocessing"])
    with pytest.raises(ConfigError, match=r"extract_overrides: as_half must be true or false"):
        _eval(small_set, cache, fill_rule_model, as_half="no")


def test_evaluate_defaults_match_the_cli(tmp_path, small_set, fill_rule_model, monkeypatch):
    db_dir, q_dir, gt = small_set
    here = tmp_path / "here"
    here.mkdir()
    monkeypatch.chdir(here)
    conf = {"extract": PRESET, "extract_overrides": {"num_workers": 0}, "recall_at": [1]}
    out = tmp_path / "run" / "results.json"
    ev.main(conf, db_dir, q_dir, out, ground_truth=gt, model=fill_rule_model)
    assert len(list((out.parent / "megaloc_eval_cache").glob("*.h5"))) == 2  # beside the output
    assert not (here / "megaloc_eval_cache").exists()
    conf["predictions"] = {"num": 1}
    res = ev.evaluate(conf, db_dir, q_dir, ground_truth=gt, model=fill_rule_model)
    assert res["predictions"]["dir"] == "predictions" and (here / "predictions").is_dir()
    assert (here / "megaloc_eval_cache").is_dir()  # no output: the current folder, as the CLI
    with pytest.raises(ev.EvaluationError, match=r"^output must be a file path"):
        ev.main(conf, db_dir, q_dir, tmp_path, ground_truth=gt, model=fill_rule_model)
