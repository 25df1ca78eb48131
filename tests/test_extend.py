"""megaloc-extend on the bundled photos: a megaloc-sfm model continued with new photos.

The reference is mapped once per module from 8 Sacre Coeur photos (MegaLoc pairs at 224 px
with the fill-rule weights, SIFT at 1600 px, the global mapper); the 2 others are added.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import sqlite3
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from conftest import PYCOLMAP_THREADS, copy_images

from megaloc_sfm.cli import extend as extend_cli
from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import extend, reconstruction
from megaloc_sfm.colmap.checks import read_only_database
from megaloc_sfm.config import load_yaml
from megaloc_sfm.errors import UserError
from megaloc_sfm.io.pairs import read_pairs

NEW = ("02928139_3448003521.jpg", "10265353_3838484249.jpg")
SETTINGS = ["--max-image-size", "1600", "--threads", PYCOLMAP_THREADS]
STAGES = ["descriptors", "pairs", "features", "matching", "mapping"]


def snapshot(folder: Path) -> dict[str, str]:
    """Every file under ``folder`` (the lock aside) -> SHA-1 of its bytes and its mtime."""
    return {
        str(p.relative_to(folder)): hashlib.sha1(p.read_bytes()).hexdigest()
        + str(p.stat().st_mtime_ns)
        for p in sorted(folder.rglob("*"))
        if p.is_file() and p.name != ".megaloc-sfm.lock"
    }


@pytest.fixture(scope="module")
def reference(tmp_path_factory: pytest.TempPathFactory, data_dir: Path, fill_rule_weights: Path):
    """``(reference outputs folder, its image list)``: 8 photos, MegaLoc pairs (7 each)."""
    root = tmp_path_factory.mktemp("extend_ref")
    names = sorted(p.name for p in (data_dir / "sacre_coeur").glob("*.jpg"))
    listed = root / "reference-images.txt"
    listed.write_text("".join(f"{n}\n" for n in names if n not in NEW))
    out = root / "ref"
    argv = ["--images", str(data_dir / "sacre_coeur"), "--outputs", str(out), "--image-list"]
    argv += [str(listed), "--num", "7", "--mapper", "global", "--weights", str(fill_rule_weights)]
    argv += [*SETTINGS, "--set", "descriptors.preset=megaloc-max224"]
    assert sfm_cli.main(argv) == 0
    assert json.loads((out / "summary.json").read_text())["registered"] == 8
    return out, listed


def run_extend(data_dir: Path, ref: Path, out: Path, weights: Path, *extra: str) -> int:
    argv = ["--reference", str(ref), "--images", str(data_dir / "sacre_coeur"), "--outputs"]
    argv += [str(out), "--weights", str(weights), "--threads", PYCOLMAP_THREADS, *extra]
    return extend_cli.main(argv)


@pytest.fixture(scope="module")
def extended(tmp_path_factory, data_dir: Path, reference, fill_rule_weights: Path):
    """``(reference, extension outputs, the reference's files before)``."""
    ref, _ = reference
    before = snapshot(ref)
    out = tmp_path_factory.mktemp("extended") / "out"
    assert run_extend(data_dir, ref, out, fill_rule_weights) == 0
    return ref, out, (before, snapshot(ref))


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


def read_database(path: Path) -> tuple[dict[str, tuple[int, int]], set[tuple[int, int]]]:
    """``({name: (image id, keypoints)}, {verified pair})`` of a database, read-only (pycolmap
    would write its schema into the reference's)."""
    with read_only_database(path) as con:
        images = {
            n: (int(i), int(k))
            for i, n, k in con.execute(
                "SELECT images.image_id, name, rows FROM images JOIN keypoints "
                "ON images.image_id = keypoints.image_id"
            )
        }
        pairs = {
            (int(p) // 2147483647, int(p) % 2147483647)
            for (p,) in con.execute("SELECT pair_id FROM two_view_geometries WHERE rows > 0")
        }
    return images, pairs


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
    tmp_path: Path, data_dir: Path, reference, fill_rule_weights: Path
) -> None:
    """Bundle adjustment moves the whole model: it is taken back to the reference's frame."""
    ref, _ = reference
    out = tmp_path / "refined"
    assert run_extend(data_dir, ref, out, fill_rule_weights, "--refine-existing") == 0
    s = json.loads((out / "summary.json").read_text())
    assert s["refine_existing"] and s["new_registered"] == sorted(NEW)
    assert s["aligned_to_reference"] == "reprojections"
    moved = s["reference_moved"]
    assert moved["cameras"] == 8 and 0.0 < moved["max"] < 0.05, moved


def test_an_interrupted_mapping_is_redone_alone(
    tmp_path: Path, data_dir: Path, reference, fill_rule_weights: Path, monkeypatch
) -> None:
    ref, _ = reference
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


def test_refusals_before_anything_is_written(
    tmp_path: Path, data_dir: Path, reference, fill_rule_weights: Path
) -> None:
    ref, listed = reference
    out = tmp_path / "out"

    def refused(match: str, **kwargs) -> None:
        args = {"reference": ref, "images": data_dir / "sacre_coeur", "outputs": out, **kwargs}
        conf = args.pop("conf", None)
        with pytest.raises(UserError, match=match):
            extend.main(
                conf,
                args.pop("reference"),
                args.pop("images"),
                args.pop("outputs"),
                weights=fill_rule_weights,
                **args,
            )
        assert not out.exists()

    refused("is the reference's folder", outputs=ref)
    refused("nothing to add; to add new photos, list them in --image-list", image_list=listed)
    refused("not a megaloc-sfm outputs folder", reference=tmp_path)
    refused("image\\(s\\) of the reference are not in --images", images=data_dir / "lund/images")
    refused(
        "option 'features.max_image_size' is the reference's",
        conf={"features": {"max_image_size": 800}},
    )
    refused("unknown option 'pairs.bogus'", conf={"pairs": {"bogus": 1}})
    refused("unknown option 'foo'", conf={"foo": 1})
    refused("or lies in it", outputs=ref / "extended")
    assert not (ref / "extended").exists()
    # a megaloc-sfm folder as --outputs: not replaced without --overwrite
    theirs = tmp_path / "theirs"
    shutil.copytree(ref, theirs)
    before = snapshot(theirs)
    refused("holds a megaloc-sfm run", outputs=theirs)
    assert snapshot(theirs) == before
    empty = tmp_path / "empty"
    shutil.copytree(ref, empty)
    (empty / "config.yaml").write_text("")
    refused("holds no settings", reference=empty)
    # a database whose ids are not the model's (two names swapped)
    other = tmp_path / "swapped"
    shutil.copytree(ref, other)
    with sqlite3.connect(other / "database.db") as con:
        rows = con.execute("SELECT image_id, name FROM images ORDER BY image_id").fetchall()
        (a, name_a), (b, name_b) = rows[0], rows[-1]
        for i, name in ((a, "swap.tmp"), (b, name_a), (a, name_b)):
            con.execute("UPDATE images SET name = ? WHERE image_id = ?", (name, i))
    refused("lacks or numbers otherwise", reference=other)
    refused("option 'num_pairs' must be an integer >= 1", conf={"num_pairs": 0})


def test_a_file_no_run_wrote_is_not_replaced(
    tmp_path: Path, data_dir: Path, reference, fill_rule_weights: Path, capsys
) -> None:
    ref, _ = reference
    out = tmp_path / "out"
    out.mkdir()
    (out / "database.db").write_text("mine")
    assert run_extend(data_dir, ref, out, fill_rule_weights) == 1
    assert "pass --overwrite to replace it" in capsys.readouterr().err
    assert (out / "database.db").read_text() == "mine"


def test_new_photos_share_the_one_camera_of_a_single_camera_reference(
    tmp_path: Path, fill_rule_weights: Path
) -> None:
    """Lund (one phone): frames 02-09 but 05 and 08 mapped with camera mode single, then
    05 and 08 added with their temporal neighbours."""
    frames = {f"{i:02d}.jpg": f"lund/images/{i:02d}.jpg" for i in range(2, 10)}
    images = copy_images(tmp_path / "lund", frames)
    added = ["05.jpg", "08.jpg"]
    listed = tmp_path / "six.txt"
    listed.write_text("".join(f"{n}\n" for n in frames if n not in added))
    ref = tmp_path / "ref"
    argv = ["--images", str(images), "--outputs", str(ref), "--image-list", str(listed)]
    argv += ["--camera-mode", "single", "--retrieval", "sequential", "--mapper", "global"]
    assert sfm_cli.main([*argv, "--max-image-size", "800", "--threads", PYCOLMAP_THREADS]) == 0
    out = tmp_path / "out"
    argv = ["--reference", str(ref), "--images", str(images), "--outputs", str(out)]
    argv += ["--weights", str(fill_rule_weights), "--num", "2", "--sequential", "2"]
    assert extend_cli.main([*argv, "--threads", PYCOLMAP_THREADS]) == 0
    # each added frame with its 2 neighbours on each side, old or new, besides its retrieved 2
    pairs = {frozenset(p) for p in read_pairs(out / "pairs-extend.txt")}
    neighbours = {
        frozenset((f"{a:02d}.jpg", f"{b:02d}.jpg"))
        for a, b in [(3, 5), (4, 5), (5, 6), (5, 7), (6, 8), (7, 8), (8, 9)]
    }
    assert neighbours <= pairs and all(p & set(added) for p in pairs)
    assert len(pairs) <= len(neighbours) + 2 * 2
    rec = reconstruction.read_model(out / "sfm")
    assert rec.num_reg_images() == 8 and rec.num_cameras() == 1
    with read_only_database(out / "database.db") as con:
        assert con.execute("SELECT COUNT(*) FROM cameras").fetchone()[0] == 1
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == added

    # a new photo of another size gets a camera of its own; the others still share
    from PIL import Image

    with Image.open(images / "05.jpg") as im:
        im.resize((im.width // 2, im.height // 2)).save(images / "05.jpg", quality=95)
    assert extend_cli.main([*argv, "--threads", PYCOLMAP_THREADS]) in (0, 1)
    with read_only_database(out / "database.db") as con:
        cams = dict(con.execute("SELECT name, camera_id FROM images").fetchall())
    assert len(set(cams.values())) == 2 and cams["08.jpg"] == cams["07.jpg"] != cams["05.jpg"]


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


def test_no_added_photo_registered_exits_1_with_the_outputs_kept(
    tmp_path: Path, data_dir: Path, reference, fill_rule_weights: Path, capsys
) -> None:
    ref, _ = reference
    out = tmp_path / "none"
    rc = run_extend(
        data_dir,
        ref,
        out,
        fill_rule_weights,
        "--set",
        "mapping.incremental.mapper.abs_pose_min_num_inliers=100000",
    )
    assert rc == 1 and "none of the 2 new photo(s) registered" in capsys.readouterr().err
    s = json.loads((out / "summary.json").read_text())
    assert s["new_registered"] == [] and s["new_unregistered"] == sorted(NEW)
    assert s["registered"] == 8 and (out / "sfm" / "images.bin").is_file()


def test_a_reference_being_written_is_refused(
    tmp_path: Path, data_dir: Path, reference, fill_rule_weights: Path, capsys
) -> None:
    from megaloc_sfm.colmap.folder_lock import hold_outputs

    ref, _ = reference
    out = tmp_path / "busy"
    with hold_outputs(ref):
        assert run_extend(data_dir, ref, out, fill_rule_weights) == 1
    err = capsys.readouterr().err
    assert f"megaloc-sfm is writing {ref}, the folder of --reference" in err
    assert "then run megaloc-extend again" in err and not (out / "stages.json").exists()


def test_the_reference_image_names_option_is_not_inherited(reference) -> None:
    """A reference mapped with mapping.incremental.image_names (its own photos) would keep
    the mapper from registering any new one."""
    from megaloc_sfm.colmap.extend_reference import extend_conf, read_reference

    ref = read_reference(reference[0])
    ref.conf["mapping"]["incremental"] = {"image_names": ["a.jpg"], "min_model_size": 3}
    conf = extend_conf(ref, None)
    assert conf["mapping"]["incremental"] == {"min_model_size": 3}
    given = {"mapping": {"incremental": {"image_names": ["b.jpg"]}}}
    assert extend_conf(ref, given)["mapping"]["incremental"]["image_names"] == ["b.jpg"]


def test_a_rerun_with_fewer_pairs_keeps_no_matches_of_the_others(
    tmp_path: Path, extended, data_dir: Path, fill_rule_weights: Path
) -> None:
    """The folder moved (stages are keyed on files, not paths) and run again with --num 2."""
    ref, out, _ = extended
    moved = tmp_path / "moved"
    shutil.copytree(out, moved)
    assert run_extend(data_dir, ref, moved, fill_rule_weights, "--num", "2") == 0
    s = json.loads((moved / "summary.json").read_text())
    assert s["skipped"] == ["descriptors", "features"] and s["pairs"]["listed"] <= 4
    _, ref_pairs = read_database(ref / "database.db")
    names, now_pairs = read_database(moved / "database.db")
    ids = {i: n for n, (i, _) in names.items()}
    listed = {frozenset(p) for p in read_pairs(moved / "pairs-extend.txt")}
    assert {frozenset((ids[a], ids[b])) for a, b in now_pairs - ref_pairs} <= listed
    assert ref_pairs <= now_pairs


def test_an_extension_folder_is_not_rebuilt_by_megaloc_sfm(
    extended, data_dir: Path, capsys
) -> None:
    _, out, _ = extended
    before = snapshot(out)
    rc = sfm_cli.main(["--images", str(data_dir / "sacre_coeur"), "--outputs", str(out)])
    assert rc == 1 and "holds a megaloc-extend run" in capsys.readouterr().err
    assert snapshot(out) == before


def test_matching_cut_short_keeps_what_it_matched_with_the_same_settings(
    tmp_path: Path, extended, data_dir: Path, fill_rule_weights: Path, monkeypatch
) -> None:
    from megaloc_sfm.colmap.state import StageState

    ref, out, _ = extended
    moved = tmp_path / "cut"
    shutil.copytree(out, moved)
    StageState(moved).start("matching", [])  # as a run killed while matching leaves it
    pruned = []
    real = extend.keep_reference_matches
    monkeypatch.setattr(extend, "keep_reference_matches", lambda *a: pruned.append(a) or real(*a))
    assert run_extend(data_dir, ref, moved, fill_rule_weights) == 0
    s = json.loads((moved / "summary.json").read_text())
    assert "matching" not in s["skipped"] and pruned == []  # redone, nothing removed
    fewer = "matching.matching.max_num_matches=5000"
    assert run_extend(data_dir, ref, moved, fill_rule_weights, "--set", fewer) == 0
    assert len(pruned) == 1  # other settings: the new pairs' matches removed first


def test_the_first_versions_extension_folders_are_known(
    tmp_path: Path, extended, data_dir: Path, fill_rule_weights: Path, capsys
) -> None:
    """Before the writer note, an extension folder is told by its pairs-extend.txt."""
    ref, out, _ = extended
    old = tmp_path / "old"
    shutil.copytree(out, old)
    state = json.loads((old / "stages.json").read_text())
    del state["_notes"]["writer"]
    (old / "stages.json").write_text(json.dumps(state))
    assert run_extend(data_dir, ref, old, fill_rule_weights) == 0
    assert json.loads((old / "summary.json").read_text())["skipped"] == STAGES
    rc = sfm_cli.main(["--images", str(data_dir / "sacre_coeur"), "--outputs", str(old)])
    assert rc == 1 and "holds a megaloc-extend run" in capsys.readouterr().err


def test_overwrite_makes_a_megaloc_sfm_folder_an_extension(
    tmp_path: Path, reference, data_dir: Path, fill_rule_weights: Path
) -> None:
    ref, _ = reference
    theirs = tmp_path / "theirs"
    shutil.copytree(ref, theirs)
    assert run_extend(data_dir, ref, theirs, fill_rule_weights, "--overwrite") == 0
    assert not (theirs / "pairs-megaloc.txt").exists() and (theirs / "pairs-extend.txt").is_file()
    s = json.loads((theirs / "summary.json").read_text())
    assert s["new_registered"] == sorted(NEW)
    assert run_extend(data_dir, ref, theirs, fill_rule_weights) == 0  # its own now: skipped
    assert json.loads((theirs / "summary.json").read_text())["skipped"] == STAGES
