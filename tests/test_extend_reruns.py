"""megaloc-extend: refusals, reruns, interruptions and the folders of the other command.

The reference (conftest's ``extend_reference``, mapped once per session) holds 8 Sacre Coeur
photos (MegaLoc pairs at 224 px with the fill-rule weights, SIFT at 1600 px, the global
mapper); ``extended`` adds the 2 others.
"""

from __future__ import annotations

import json
import shutil
import sqlite3
from pathlib import Path

import pytest
from conftest import EXTEND_NEW as NEW
from conftest import EXTEND_STAGES as STAGES
from conftest import (
    read_database,
    run_extend,
    snapshot,
)

from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import extend
from megaloc_sfm.errors import UserError
from megaloc_sfm.io.pairs import read_pairs


def test_refusals_before_anything_is_written(
    tmp_path: Path, data_dir: Path, extend_reference, fill_rule_weights: Path
) -> None:
    ref, listed = extend_reference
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
    tmp_path: Path, data_dir: Path, extend_reference, fill_rule_weights: Path, capsys
) -> None:
    ref, _ = extend_reference
    out = tmp_path / "out"
    out.mkdir()
    (out / "database.db").write_text("mine")
    assert run_extend(data_dir, ref, out, fill_rule_weights) == 1
    assert "pass --overwrite to replace it" in capsys.readouterr().err
    assert (out / "database.db").read_text() == "mine"


def test_no_added_photo_registered_exits_1_with_the_outputs_kept(
    tmp_path: Path, data_dir: Path, extend_reference, fill_rule_weights: Path, capsys
) -> None:
    ref, _ = extend_reference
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
    tmp_path: Path, data_dir: Path, extend_reference, fill_rule_weights: Path, capsys
) -> None:
    from megaloc_sfm.colmap.folder_lock import hold_outputs

    ref, _ = extend_reference
    out = tmp_path / "busy"
    with hold_outputs(ref):
        assert run_extend(data_dir, ref, out, fill_rule_weights) == 1
    err = capsys.readouterr().err
    assert f"megaloc-sfm is writing {ref}, the folder of --reference" in err
    assert "then run megaloc-extend again" in err and not (out / "stages.json").exists()


def test_the_reference_image_names_option_is_not_inherited(extend_reference) -> None:
    """A reference mapped with mapping.incremental.image_names (its own photos) would keep
    the mapper from registering any new one."""
    from megaloc_sfm.colmap.extend_reference import extend_conf, read_reference

    ref = read_reference(extend_reference[0])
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
    tmp_path: Path, extend_reference, data_dir: Path, fill_rule_weights: Path
) -> None:
    ref, _ = extend_reference
    theirs = tmp_path / "theirs"
    shutil.copytree(ref, theirs)
    assert run_extend(data_dir, ref, theirs, fill_rule_weights, "--overwrite") == 0
    assert not (theirs / "pairs-megaloc.txt").exists() and (theirs / "pairs-extend.txt").is_file()
    s = json.loads((theirs / "summary.json").read_text())
    assert s["new_registered"] == sorted(NEW)
    assert run_extend(data_dir, ref, theirs, fill_rule_weights) == 0  # its own now: skipped
    assert json.loads((theirs / "summary.json").read_text())["skipped"] == STAGES
