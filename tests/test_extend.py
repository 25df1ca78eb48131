"""megaloc-extend on the bundled photos: a megaloc-sfm model continued with new photos.

The reference (conftest's ``extend_reference``, mapped once per session) holds 8 Sacre Coeur
photos (MegaLoc pairs at 224 px with the fill-rule weights, SIFT at 1600 px, the global
mapper); ``extended`` adds the 2 others.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pycolmap
from conftest import EXTEND_NEW as NEW
from conftest import EXTEND_STAGES as STAGES
from conftest import (
    read_database,
    run_extend,
    snapshot,
)

from megaloc_sfm.cli import extend as extend_cli
from megaloc_sfm.colmap import extend, reconstruction
from megaloc_sfm.colmap.checks import read_only_database
from megaloc_sfm.config import load_yaml
from megaloc_sfm.io.pairs import read_pairs


def test_the_new_photos_are_registered_in_the_continued_model(extended) -> None:
    ref, out, _ = extended
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == sorted(NEW) and s["new_unregistered"] == []
    assert s["registered"] == s["images"] == 10 and s["reference_images"] == 8
    assert s["reference_unregistered"] == [] and s["mean_reprojection_error"] < 1.5
    assert s["seconds"].keys() == set(STAGES) and s["skipped"] == []
    assert not s["refine_existing"] and s["aligned_to_reference"] is None
    assert s["reference_moved"] == {"cameras": 8, "max": 0.0, "median": 0.0}
    rec = reconstruction.read_model(out / "sfm")
    old = reconstruction.read_model(ref / "sfm")
    assert rec.num_reg_images() == 10 and rec.num_points3D() > old.num_points3D()
    # it is a megaloc-sfm folder again: the reference's settings, its file layout
    conf, ref_conf = (load_yaml(f / "config.yaml") for f in (out, ref))
    assert (
        conf["features"] == ref_conf["features"] and conf["descriptors"] == ref_conf["descriptors"]
    )
    assert ref_conf["mapping"]["mapper"] == "global" and conf["mapping"]["mapper"] == "incremental"
    for name in ("global-feats-megaloc.h5", "database.db", "sfm/images.bin", s["plot"]):
        assert (out / name).is_file(), name


def test_only_pairs_with_a_new_photo_are_listed(extended) -> None:
    _, out, _ = extended
    pairs = read_pairs(out / "pairs-extend.txt")
    assert pairs and all(a in NEW for a, _ in pairs) and all(a != b for a, b in pairs)
    assert len({frozenset(p) for p in pairs}) == len(pairs)  # unique
    for q in NEW:
        partners = [b for a, b in pairs if a == q]
        assert 0 < len(partners) <= 7  # the reference run's num_pairs
    s = json.loads((out / "summary.json").read_text())
    assert s["pairs"]["listed"] == len(pairs) == s["pairs"]["matched"]


def test_the_reference_database_is_kept_and_completed(extended) -> None:
    ref, out, _ = extended
    old, old_pairs = read_database(ref / "database.db")
    now, now_pairs = read_database(out / "database.db")
    assert len(old) == 8 and {n: now[n] for n in old} == old  # same ids, same SIFT
    assert set(now) == set(old) | set(NEW) and all(now[n][1] > 0 for n in NEW)
    assert old_pairs < now_pairs  # the reference's verified pairs kept, the new ones added


def test_the_reference_folder_is_not_changed(extended) -> None:
    _, _, (before, after) = extended
    assert after == before


def test_a_rerun_skips_every_stage(extended, data_dir: Path, fill_rule_weights: Path) -> None:
    ref, out, _ = extended
    model = snapshot(out / "sfm")
    assert run_extend(data_dir, ref, out, fill_rule_weights) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["skipped"] == STAGES and snapshot(out / "sfm") == model


def test_the_extension_is_a_reference_itself(extended, data_dir: Path, capsys) -> None:
    _, out, _ = extended
    rc = extend_cli.main(
        [
            "--reference",
            str(out / "sfm"),
            "--images",
            str(data_dir / "sacre_coeur"),
            "--outputs",
            str(out.parent / "again"),
        ]
    )
    err = capsys.readouterr().err
    assert rc == 1 and "registered in the reference (10 of them): nothing to add" in err
    assert not (out.parent / "again").exists()


def test_the_reference_poses_are_kept(extended) -> None:
    ref, out, _ = extended
    old = {
        im.name: im.cam_from_world()
        for im in reconstruction.read_model(ref / "sfm").images.values()
    }
    now = {
        im.name: im.cam_from_world()
        for im in reconstruction.read_model(out / "sfm").images.values()
    }
    assert set(old) < set(now)
    for name, pose in old.items():
        assert np.allclose(now[name].matrix(), pose.matrix(), atol=1e-9), name


def test_refined_reference_poses_stay_in_the_reference_frame(
    tmp_path: Path, data_dir: Path, extend_reference, fill_rule_weights: Path
) -> None:
    """Bundle adjustment moves the whole model: it is taken back to the reference's frame."""
    ref, _ = extend_reference
    out = tmp_path / "refined"
    assert run_extend(data_dir, ref, out, fill_rule_weights, "--refine-existing") == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["refine_existing"] and s["new_registered"] == sorted(NEW)
    assert s["aligned_to_reference"] == "reprojections"
    moved = s["reference_moved"]
    assert moved["cameras"] == 8 and 0.0 < moved["max"] < 0.05, moved


def test_an_interrupted_mapping_is_redone_alone(
    tmp_path: Path, data_dir: Path, extend_reference, fill_rule_weights: Path, monkeypatch
) -> None:
    ref, _ = extend_reference
    out = tmp_path / "cut"
    calls = []

    def cut(*args, **kwargs):
        calls.append(1)
        raise KeyboardInterrupt

    with monkeypatch.context() as m:
        m.setattr(reconstruction, "run_mapping", cut)
        assert run_extend(data_dir, ref, out, fill_rule_weights) == 130
    assert calls and not (out / "summary.json").exists()
    assert run_extend(data_dir, ref, out, fill_rule_weights) == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["skipped"] == STAGES[:-1] and s["new_registered"] == sorted(NEW)


def test_copy_database_reads_the_reference_only(tmp_path: Path, synthetic_reference: Path) -> None:
    source = synthetic_reference.parent / "database.db"
    before = source.read_bytes()
    source.chmod(0o444)
    try:
        extend.copy_database(source, tmp_path / "copy.db")
    finally:
        source.chmod(0o644)
    assert source.read_bytes() == before
    with pycolmap.Database.open(source) as a, pycolmap.Database.open(tmp_path / "copy.db") as b:
        assert [im.name for im in a.read_all_images()] == [im.name for im in b.read_all_images()]
        assert a.num_matched_image_pairs() == b.num_matched_image_pairs() > 0
    assert not list(tmp_path.glob("*.copying"))


def test_reading_a_database_read_only_leaves_no_files(tmp_path: Path) -> None:
    """COLMAP's databases are in WAL mode: a plain read-only sqlite connection left
    ``-wal`` and ``-shm`` files beside a reference's database (megaloc-localize's checks)."""
    path = tmp_path / "database.db"
    with pycolmap.Database.open(path):
        pass
    assert path.read_bytes()[18:20] == b"\x02\x02"  # the header's WAL-mode versions
    with read_only_database(path) as con:
        assert con.execute("SELECT COUNT(*) FROM images").fetchone()[0] == 0
    assert sorted(p.name for p in tmp_path.iterdir()) == ["database.db"]
