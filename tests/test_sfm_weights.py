"""Descriptors follow the weights, presets and image files, in megaloc-sfm and megaloc-localize.

4 small Sacre Coeur photos, MegaLoc at 168 px with the fill-rule weights, and a
second checkpoint that differs from it in one value (so its SHA-256 differs).
"""

from __future__ import annotations

import json
import shutil
import struct
from pathlib import Path

import numpy as np
import pytest
from conftest import PYCOLMAP_THREADS, copy_images

from megaloc_sfm import extract
from megaloc_sfm.cli import localize as localize_cli
from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import localize, reconstruction, sfm
from megaloc_sfm.colmap.state import StageState
from megaloc_sfm.io.h5 import list_names, read_attrs, read_descriptors, read_fingerprints
from megaloc_sfm.weights import sha256_file

NAMES = [
    "02928139_3448003521.jpg",
    "10265353_3838484249.jpg",
    "71295362_4051449754.jpg",
    "93341989_396310999.jpg",
]
QUERY, OTHER = "32809961_8274055477.jpg", "60584745_2207571072.jpg"
THRESHOLDS = {"abs_pose_min_num_inliers": 15, "abs_pose_min_inlier_ratio": 0.1}


@pytest.fixture(scope="module")
def small_images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("small_images")
    return copy_images(root, {n: f"sacre_coeur/{n}" for n in NAMES})


@pytest.fixture(scope="module")
def other_weights(fill_rule_weights: Path, tmp_path_factory: pytest.TempPathFactory):
    """A copy of the fill-rule checkpoint with the first float32 value of one tensor changed
    (~915 MB, removed when the module's tests are done)."""
    path = tmp_path_factory.mktemp("other_weights") / "other.safetensors"
    shutil.copyfile(fill_rule_weights, path)
    with open(path, "r+b") as f:
        size = int.from_bytes(f.read(8), "little")
        header = json.loads(f.read(size))
        name = next(k for k, v in header.items() if k != "__metadata__" and v["dtype"] == "F32")
        f.seek(8 + size + header[name]["data_offsets"][0])
        (value,) = struct.unpack("<f", f.read(4))
        f.seek(-4, 1)
        f.write(struct.pack("<f", value + 1.0))
    yield path
    shutil.rmtree(path.parent, ignore_errors=True)


def _sfm_conf(preset: str = "megaloc-168") -> dict:
    return {
        "num_pairs": 3,
        "descriptors": {"preset": preset, "conf": {"num_workers": 0}},
        "features": {"max_image_size": 640, "num_threads": int(PYCOLMAP_THREADS)},
        "matching": {"num_threads": int(PYCOLMAP_THREADS)},
        "mapping": {"num_threads": int(PYCOLMAP_THREADS), "incremental": {"mapper": THRESHOLDS}},
    }


def _skipped(out: Path) -> list[str]:
    return json.loads((out / "summary.json").read_text())["skipped"]


def test_descriptors_follow_the_weights_not_their_path(
    small_images: Path,
    tmp_path: Path,
    fill_rule_weights: Path,
    other_weights: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.delenv("MEGALOC_WEIGHTS", raising=False)
    monkeypatch.chdir(fill_rule_weights.parent)
    config = tmp_path / "small.yaml"
    config.write_text(json.dumps(_sfm_conf()))  # JSON is YAML
    out = tmp_path / "out"
    argv = ["--images", str(small_images), "--outputs", str(out), "--config", str(config)]
    assert sfm_cli.main([*argv, "--weights", fill_rule_weights.name]) == 0  # a relative path
    first = read_attrs(out / sfm.DESCRIPTORS_NAME)["weights_sha256"]
    assert sfm_cli.main([*argv, "--weights", str(fill_rule_weights)]) == 0  # the same file
    assert _skipped(out) == ["descriptors", "pairs", "features", "matching", "mapping"]

    monkeypatch.setenv("MEGALOC_WEIGHTS", str(other_weights))  # other weights, no --weights
    assert sfm_cli.main(argv) == 0
    assert "descriptors" not in _skipped(out)
    now = read_attrs(out / sfm.DESCRIPTORS_NAME)["weights_sha256"]
    assert now != first and now == sha256_file(other_weights)
    assert StageState(out).note("weights")["sha256"] == now  # hashed once, then remembered
    assert sfm_cli.main(argv) == 0
    assert _skipped(out) == ["descriptors", "pairs", "features", "matching", "mapping"]
    with monkeypatch.context() as m:  # up to date: no weights needed, none looked for
        m.delenv("MEGALOC_WEIGHTS")
        m.setenv("HF_HUB_OFFLINE", "1")
        m.setenv("HF_HOME", str(tmp_path / "empty-hf"))
        assert sfm_cli.main(argv) == 0
        assert _skipped(out) == ["descriptors", "pairs", "features", "matching", "mapping"]
    # a setting that changes only the speed of the extraction reruns nothing
    assert sfm_cli.main([*argv, "--set", "descriptors.conf.batch_size=1"]) == 0
    assert _skipped(out) == ["descriptors", "pairs", "features", "matching", "mapping"]

    # localizing against this run with copies of its photos (other modification times) leaves
    # the run's descriptor file alone: the reference images are described in the model folder
    copies = tmp_path / "copies"
    shutil.copytree(small_images, copies, copy_function=shutil.copy)  # new mtimes
    mine = out / sfm.DESCRIPTORS_NAME
    stamp = mine.stat().st_mtime_ns
    queries = copy_images(tmp_path / "q", {"q.jpg": f"sacre_coeur/{QUERY}"})
    loc = ["--reference", str(out / "sfm"), "--reference-images", str(copies), "--queries"]
    loc += [str(queries), "--output", str(tmp_path / "poses.txt"), "--num", "2"]
    loc += ["--set", "descriptors.preset=megaloc-168", "descriptors.conf.num_workers=0"]
    loc += ["--fallback", "top1"]  # a pose whatever the inliers: this test is about the caches
    assert localize_cli.main(loc) == 0
    assert mine.stat().st_mtime_ns == stamp
    assert (out / "sfm" / sfm.DESCRIPTORS_NAME).is_file()
    assert sfm_cli.main(argv) == 0
    assert _skipped(out) == ["descriptors", "pairs", "features", "matching", "mapping"]


def test_interrupted_descriptors_restart_with_another_preset(
    small_images: Path, tmp_path: Path, fill_rule_model, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Ctrl-C during the first descriptors stage, then a rerun with another preset: the partial
    file is the pipeline's own, so it is started anew (not refused as made otherwise)."""
    real = extract.run

    def interrupted(conf, image_dir, output, *, image_list, **kw):
        real(conf, image_dir, output, image_list=list(image_list)[:2], **kw)
        raise KeyboardInterrupt

    out = tmp_path / "out"
    monkeypatch.setattr(extract, "run", interrupted)
    with pytest.raises(KeyboardInterrupt):
        sfm.main(_sfm_conf("megaloc-168"), small_images, out, model=fill_rule_model)
    assert StageState(out).data["descriptors"]["started"] is True
    assert len(list_names(out / sfm.DESCRIPTORS_NAME)) == 2
    monkeypatch.undo()
    sfm.main(_sfm_conf("megaloc-max224"), small_images, out, model=fill_rule_model)
    attrs = read_attrs(out / sfm.DESCRIPTORS_NAME)
    assert json.loads(attrs["preprocessing"])["resize_max"] == 224
    assert list_names(out / sfm.DESCRIPTORS_NAME) == NAMES


@pytest.fixture(scope="module")
def reference(small_images: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    """An exhaustive 4-photo model whose SIFT keeps at most 2000 features (its config.yaml)."""
    out = tmp_path_factory.mktemp("reference")
    conf = {**_sfm_conf(), "retrieval": "exhaustive"}
    conf["features"] = {**conf["features"], "extraction": {"sift": {"max_num_features": 2000}}}
    return sfm.main(conf, small_images, out)


def test_localize_keeps_its_descriptors_current(
    reference: Path,
    small_images: Path,
    tmp_path: Path,
    data_dir: Path,
    fill_rule_model,
    other_weights: Path,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A query image replaced under the same name is described again; other weights redo both
    caches; the user's SIFT overrides win over the reference's config.yaml."""
    qdir = copy_images(tmp_path / "queries", {"q.jpg": f"sacre_coeur/{QUERY}"})
    output = tmp_path / "poses.txt"
    conf = {
        "num": 2,
        "descriptors": {"preset": "megaloc-168", "conf": {"num_workers": 0}},
        "features": {"extraction": {"sift": {"max_num_features": 60}}},
    }
    localize.main(conf, reference, small_images, qdir, output, model=fill_rule_model)
    log = json.loads(localize.log_path(output).read_text())["queries"]["q.jpg"]
    # COLMAP's limit is on detections, before orientations: about 130 here, 3300 with 2000
    assert 0 < log["keypoints"] < 500
    q_cache = output.with_name("poses-queries-global-feats-megaloc.h5")
    ref_cache = reference / "global-feats-megaloc.h5"
    _, before = read_descriptors(q_cache, ["q.jpg"])

    shutil.copy(data_dir / "sacre_coeur" / OTHER, qdir / "q.jpg")  # another photo, same name
    localize.main(conf, reference, small_images, qdir, output, model=fill_rule_model,
                  overwrite=True)  # fmt: skip
    _, after = read_descriptors(q_cache, ["q.jpg"])
    assert not np.allclose(before, after)
    st = (qdir / "q.jpg").stat()
    assert read_fingerprints(q_cache)["q.jpg"] == (st.st_size, st.st_mtime_ns)

    old = read_attrs(ref_cache)["weights_sha256"]
    monkeypatch.setenv("MEGALOC_WEIGHTS", str(other_weights))
    argv = ["--reference", str(reference), "--reference-images", str(small_images)]
    argv += ["--queries", str(qdir), "--output", str(output), "--overwrite", "--num", "2"]
    argv += ["--set", "descriptors.preset=megaloc-168", "descriptors.conf.num_workers=0"]
    assert localize_cli.main(argv) == 0
    new = read_attrs(ref_cache)["weights_sha256"]
    assert new != old and new == read_attrs(q_cache)["weights_sha256"]
    registered = reconstruction.registered_names(reconstruction.read_model(reference))
    assert list_names(ref_cache) == registered and len(registered) >= 3


def test_localize_replaces_only_the_caches_it_created(
    reference: Path, small_images: Path, tmp_path: Path, fill_rule_model
) -> None:
    """The report's repro: the user's own descriptors of the reference photos (another preset),
    kept with the model as global-feats-megaloc.h5, were started anew without --overwrite.
    Now they are refused; with --overwrite the file becomes the command's cache, which later
    runs start anew as before when made otherwise."""
    from megaloc_sfm.errors import UserError

    out = tmp_path / "out"
    shutil.copytree(reference.parent, out)
    model_dir = out / "sfm"
    mine = model_dir / "global-feats-megaloc.h5"
    mine.unlink(missing_ok=True)
    extract.run("megaloc-max224", small_images, mine, model=fill_rule_model)
    before = mine.read_bytes()
    qdir = copy_images(tmp_path / "queries", {"q.jpg": f"sacre_coeur/{QUERY}"})
    conf = {"num": 2, "descriptors": {"preset": "megaloc-168", "conf": {"num_workers": 0}}}
    with pytest.raises(UserError, match="was not written by megaloc-localize"):
        localize.main(
            conf, model_dir, small_images, qdir, tmp_path / "p.txt", model=fill_rule_model
        )
    assert mine.read_bytes() == before
    localize.main(conf, model_dir, small_images, qdir, tmp_path / "p.txt", model=fill_rule_model,
                  overwrite=True)  # fmt: skip
    attrs = read_attrs(mine)
    assert attrs["created_for"] == "megaloc-localize"
    assert json.loads(attrs["preprocessing"])["resize"] == 168
    conf["descriptors"]["preset"] = "megaloc-max224"  # its own cache: started anew
    localize.main(conf, model_dir, small_images, qdir, tmp_path / "p2.txt", model=fill_rule_model)
    attrs = read_attrs(mine)
    assert attrs["created_for"] == "megaloc-localize"
    assert json.loads(attrs["preprocessing"])["resize_max"] == 224
    assert not list(tmp_path.rglob("*.megaloc-localize-creating"))
