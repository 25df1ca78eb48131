"""Sharded extraction (multi-node torchrun on the CPU) and megaloc-merge."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from conftest import copy_images, free_port, torchrun_env

from megaloc_sfm.cli.merge import main as merge_cli
from megaloc_sfm.extract import get_conf, run
from megaloc_sfm.extract_io import IncompatibleFileError, journal_dir, shard_path
from megaloc_sfm.io.h5 import list_names, read_attrs, read_descriptors
from megaloc_sfm.merge import MergeError, find_shards
from megaloc_sfm.merge import main as merge
from megaloc_sfm.weights import resolve_weights

ROOT = Path(__file__).resolve().parents[1]
CONF = "megaloc-max224"
SOURCES = {
    "lund/01.jpg": "lund/images/01.jpg",
    "lund/02.jpg": "lund/images/02.jpg",
    "q.jpg": "corridor/query/0000000.jpg",
    "sacre.jpg": "sacre_coeur/10265353_3838484249.jpg",
    "z.jpg": "corridor/ref/0000000.jpg",
}


@pytest.fixture(scope="module")
def sharded(tmp_path_factory, fill_rule_weights: Path, fill_rule_model):
    """Multi-node torchrun on this machine: 2 nodes x 1 process (RANK 0/1, LOCAL_RANK 0 on both),
    plus an in-process reference run."""
    tmp = tmp_path_factory.mktemp("shards")
    images = copy_images(tmp / "images", SOURCES)
    out = tmp / "feats.h5"
    port = str(free_port())
    env = torchrun_env(tmp, MKL_NUM_THREADS="1")
    procs = []
    for node in range(2):
        cmd = [sys.executable, "-m", "torch.distributed.run", "--nnodes", "2", "--node-rank"]
        cmd += [str(node), "--nproc-per-node", "1", "--master-addr", "127.0.0.1"]
        cmd += ["--master-port", port, "-m", "megaloc_sfm.cli.extract", "--images", str(images)]
        cmd += ["--output", str(out), "--weights", str(fill_rule_weights), "--conf", CONF]
        cmd += ["--num-workers", "0", "--device", "auto"]
        procs.append(
            subprocess.Popen(
                cmd, cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
            )
        )
    info = resolve_weights(fill_rule_weights)
    ref = tmp / "ref.h5"
    conf = get_conf(CONF)
    conf["num_workers"] = 0
    run(conf, images, ref, model=fill_rule_model, weights_info=info, shard=(0, 1))
    for node, p in enumerate(procs):
        log = p.communicate(timeout=600)[0]
        assert p.returncode == 0, log
        assert f"rank {node} of 2 (LOCAL_RANK 0)" in log, log
    return images, out, ref, info


def test_shards_partition_the_sorted_names(sharded) -> None:
    _, out, ref, _ = sharded
    names = sorted(SOURCES)
    assert not out.exists()
    for rank in range(2):
        shard = out.with_name(f"feats.rank{rank}-of-2.h5")
        assert shard == shard_path(out, rank, 2) and shard.is_file()
        assert list_names(shard) == names[rank::2]
        assert read_attrs(shard)["shard"] == f"{rank}/2"
        got_names, got = read_descriptors(shard)
        np.testing.assert_allclose(got, read_descriptors(ref, got_names)[1], atol=1e-5)


def test_merge_cli_joins_the_shards(sharded, tmp_path: Path, capsys) -> None:
    _, out, ref, _ = sharded
    merged = tmp_path / "feats.h5"
    for rank in range(2):
        shutil.copy(shard_path(out, rank, 2), shard_path(merged, rank, 2))
    assert merge_cli(["--output", str(merged)]) == 0  # finds feats.rank*-of-2.h5 itself
    assert "5 descriptors from 2 file(s)" in capsys.readouterr().out
    names, desc = read_descriptors(merged)
    ref_names, ref_desc = read_descriptors(ref)
    assert names == ref_names
    np.testing.assert_allclose(desc, ref_desc, atol=1e-5)
    attrs, shard_attrs = read_attrs(merged), read_attrs(shard_path(out, 0, 2))
    assert "shard" not in attrs
    for key in ("weights_sha256", "preprocessing", "model", "precision"):
        assert attrs[key] == shard_attrs[key]
    with h5py.File(merged, "r") as fd:
        assert fd["lund/01.jpg/image_size"][()].tolist() == [1024, 768]
        # the per-image source fingerprints (group attributes) are kept
        for rank in range(2):
            with h5py.File(shard_path(out, rank, 2), "r") as sd:
                for n in list_names(shard_path(out, rank, 2)):
                    assert dict(fd[n].attrs) == dict(sd[n].attrs) != {}
    assert attrs["image_root"] == shard_attrs["image_root"]
    # merging again (explicit inputs) is idempotent: same names, same values
    merge(None, [shard_path(merged, 1, 2)], merged)
    assert read_descriptors(merged)[0] == names


def test_rank_skips_names_of_the_merged_file(
    sharded, tmp_path: Path, fill_rule_model, monkeypatch
) -> None:
    images, out, _, info = sharded
    merged = tmp_path / "feats.h5"
    merge(None, [shard_path(out, 0, 2), shard_path(out, 1, 2)], merged)
    # without its shard, a rank whose images are all in the merged file loads no model
    monkeypatch.delenv("MEGALOC_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    bare = run(CONF, images, merged, shard=(0, 2))
    assert bare.skipped == sorted(SOURCES)[0::2] and not bare.extracted
    assert not shard_path(merged, 0, 2).exists()
    report = run(CONF, images, merged, model=fill_rule_model, weights_info=info, shard=(1, 2))
    assert report.extracted == [] and report.skipped == sorted(SOURCES)[1::2]
    assert report.output == shard_path(merged, 1, 2)
    # --overwrite: the merged file's names no longer count, the shard is made anew
    again = run(
        CONF, images, merged, model=fill_rule_model, weights_info=info, shard=(1, 2),
        overwrite=True,
    )  # fmt: skip
    assert again.extracted == sorted(SOURCES)[1::2] and again.skipped == []
    assert list_names(shard_path(merged, 1, 2)) == sorted(SOURCES)[1::2]


def test_merge_refusals(sharded, tmp_path: Path) -> None:
    _, out, _, _ = sharded
    s0, s1 = tmp_path / "s0.h5", tmp_path / "s1.h5"
    shutil.copy(shard_path(out, 0, 2), s0)
    shutil.copy(shard_path(out, 1, 2), s1)
    target = tmp_path / "m.h5"

    # other preprocessing
    bad = tmp_path / "bad.h5"
    shutil.copy(s1, bad)
    with h5py.File(bad, "a") as fd:
        prep = json.loads(fd.attrs["preprocessing"])
        prep["resize_max"] = 512
        fd.attrs["preprocessing"] = json.dumps(prep)
    with pytest.raises(IncompatibleFileError, match=r"preprocessing\.resize_max") as err:
        merge(None, [s0, bad], target)
    assert str(bad) in str(err.value) and not target.exists()
    # each value next to the file that holds it
    assert re.search(f"preprocessing.resize_max: [^;]+ in {s0}, 512 in {bad}", str(err.value))
    assert "cannot be merged" in str(err.value) and "added to it" not in str(err.value)

    # other weights
    shutil.copy(s1, bad)
    with h5py.File(bad, "a") as fd:
        fd.attrs["weights_sha256"] = "0" * 64
    with pytest.raises(IncompatibleFileError, match="weights"):
        merge(None, [s0, bad], target)

    # a duplicate name with another descriptor; the same descriptor is accepted
    dup = tmp_path / "dup.h5"
    shutil.copy(s1, dup)
    name = list_names(s0)[0]
    with h5py.File(s0, "r") as src, h5py.File(dup, "a") as fd:
        src.copy(src[name], fd, name=name)
    merge(None, [s0, dup], target)
    assert list_names(target) == sorted(SOURCES)
    target.unlink()
    with h5py.File(dup, "a") as fd:
        fd[name]["global_descriptor"][0] += 0.01
    with pytest.raises(MergeError, match=f"'{name}' is in"):
        merge(None, [s0, dup], target)
    assert not target.exists() and not list(tmp_path.glob("m.h5.merge*"))
    # ... unless the entries describe two versions of the image file: the newer one is kept
    changed = read_descriptors(dup, [name])[1][0]
    for shift, want in ((+1, changed), (-1, read_descriptors(s0, [name])[1][0])):
        with h5py.File(s0, "r") as src, h5py.File(dup, "a") as fd:
            fd[name].attrs["source_mtime_ns"] = int(src[name].attrs["source_mtime_ns"]) + shift
        merge(None, [s0, dup], target, overwrite=True)
        np.testing.assert_array_equal(read_descriptors(target, [name])[1][0], want)
        assert list_names(target) == sorted(SOURCES)
    target.unlink()

    # an unfinished shard, an incomplete shard set, a missing file
    journal_dir(s1).mkdir()
    with pytest.raises(MergeError, match="unfinished run"):
        merge(None, [s0, s1], target)
    journal_dir(s1).rmdir()
    shutil.copy(s0, shard_path(target, 0, 3))
    shutil.copy(s1, shard_path(target, 2, 3))
    with pytest.raises(MergeError, match=r"rank\(s\) 1 of 3 missing"):
        find_shards(target)
    assert merge_cli(["--output", str(target), str(tmp_path / "none.h5")]) == 1


def test_merge_refuses_a_folder_output(sharded, tmp_path: Path) -> None:
    _, out, _, _ = sharded
    folder = tmp_path / "victim"
    folder.mkdir()
    (folder / "notes.txt").write_text("x\n")
    inputs = [shard_path(out, 0, 2), shard_path(out, 1, 2)]
    for target in (folder, f"{tmp_path}/new/"):
        with pytest.raises(MergeError, match="not a folder"):
            merge(None, inputs, target, overwrite=True)
    # only .h5/.hdf5 outputs: --overwrite cannot replace a file given by mistake
    with pytest.raises(MergeError, match=r"ending in \.h5"):
        merge(None, inputs, folder / "notes.txt", overwrite=True)
    assert os.listdir(folder) == ["notes.txt"] and not (tmp_path / "new").exists()
    # a missing parent folder is created
    made = merge(None, inputs, tmp_path / "new" / "deeper" / "m.h5")
    assert len(list_names(made)) == len(SOURCES)


def test_merge_refuses_an_incomplete_explicit_shard_set(sharded, tmp_path: Path, capsys) -> None:
    _, out, _, _ = sharded
    target = tmp_path / "m.h5"
    assert merge_cli(["--output", str(target), str(shard_path(out, 0, 2))]) == 1
    err = capsys.readouterr().err
    assert "incomplete shard set" in err and "rank(s) 1 missing" in err
    assert not target.exists()
    # completing an existing output with one re-run shard stays allowed
    merge(None, [shard_path(out, 0, 2), shard_path(out, 1, 2)], target)
    assert len(list_names(merge(None, [shard_path(out, 1, 2)], target))) == len(SOURCES)
    # the folder check comes before the shard search (which would name the folder's stem)
    assert merge_cli(["--output", f"{tmp_path}/"]) == 1
    assert "not a folder" in capsys.readouterr().err


def test_merge_inputs_may_surround_options(sharded, tmp_path: Path) -> None:
    _, out, _, _ = sharded
    target = tmp_path / "m.h5"
    argv = [str(shard_path(out, 0, 2)), "--output", str(target), str(shard_path(out, 1, 2))]
    assert merge_cli([*argv, "--atol", "1e-4"]) == 0
    assert len(list_names(target)) == len(SOURCES)
    # a symlinked output: the file it points to is written, the link kept
    link = tmp_path / "link.h5"
    link.symlink_to(target)
    assert merge_cli([argv[0], "--output", str(link), "--overwrite", argv[3]]) == 0
    assert link.is_symlink() and len(list_names(target)) == len(SOURCES)


def test_duplicate_tolerance_default_and_atol_option(tmp_path: Path, capsys) -> None:
    """A name in two inputs: equal within --atol (default 1e-5) is one entry, else refused."""
    from conftest import unit, write_h5

    v = unit(2, 16, seed=3)
    first = write_h5(tmp_path / "first.h5", {"x.jpg": v[0], "y.jpg": v[1]})
    near = write_h5(tmp_path / "near.h5", {"x.jpg": v[0] + 5e-6})  # float32 noise
    far = write_h5(tmp_path / "far.h5", {"x.jpg": v[0] + 1e-4})
    target = tmp_path / "m.h5"
    merge(None, [first, near], target)
    names, got = read_descriptors(target)
    assert names == ["x.jpg", "y.jpg"]
    np.testing.assert_array_equal(got[0], v[0])  # the first input's entry is kept
    with pytest.raises(MergeError, match=r"'x\.jpg' is in .* with different descriptors"):
        merge(None, [first, far], tmp_path / "m2.h5")
    assert not (tmp_path / "m2.h5").exists()
    assert merge_cli(["--output", str(tmp_path / "m2.h5"), str(first), str(far)]) == 1
    assert "different descriptors" in capsys.readouterr().err
    argv = ["--output", str(tmp_path / "m3.h5"), str(first), str(far), "--atol", "1e-3"]
    assert merge_cli(argv) == 0
    np.testing.assert_array_equal(read_descriptors(tmp_path / "m3.h5", ["x.jpg"])[1][0], v[0])
