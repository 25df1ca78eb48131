"""Bad input refused with one line and nothing written: overrides, non-UTF-8 files, groups given
values, dataset option values, empty paths, sizes and tolerances (no model is loaded)."""

from __future__ import annotations

import math
import os
from pathlib import Path

import pytest

from megaloc_sfm.config import ConfigError, load_yaml, parse_dotlist
from megaloc_sfm.errors import UserError

NOT_UTF8 = b"\x89HDF\r\n\x1a\n\xff\xfe binary"


def _one_line(err: str, *parts: str) -> None:
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert all(p in err for p in parts), err


def _files(root: Path) -> list[str]:
    return sorted(str(p.relative_to(root)) for p in root.rglob("*"))


# -- I1: overrides and YAML files -----------------------------------------------------------------


def test_override_that_is_not_yaml_names_the_override():
    with pytest.raises(ConfigError, match=r"override 'num=\[1': the value is not valid YAML"):
        parse_dotlist(["num=[1"])
    assert parse_dotlist(['a="[x"', "b.c=1", "b.d=2", "b.c=3"]) == {
        "a": "[x",
        "b": {"c": 3, "d": 2},
    }


@pytest.mark.parametrize("items", [["num=2", "num.x=1"], ["num.x=1", "num=2"], ["a.b=1", "a=3"]])
def test_override_given_as_value_and_as_group_is_refused(items):
    with pytest.raises(ConfigError, match=r"either a value or a group of options") as caught:
        parse_dotlist(items)
    assert all(f"'{i}'" in str(caught.value) for i in items)


@pytest.mark.parametrize("item", ["=3", "a.=1", "a..b=1"])
def test_override_with_an_empty_key_is_refused(item):
    with pytest.raises(ConfigError, match=r"empty key name"):
        parse_dotlist([item])


def test_bad_yaml_file_is_one_line_with_the_line_number(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("a: 1\nb: [\n")
    with pytest.raises(ConfigError) as caught:
        load_yaml(path)
    text = str(caught.value)
    assert "\n" not in text and "^" not in text, text
    assert str(path) in text and "line 3" in text and "not valid YAML" in text


@pytest.mark.parametrize(
    ("prog", "argv"),
    [
        ("sfm", ["--images", "img", "--outputs", "o", "--set", "num_pairs=[1"]),
        ("sfm", ["--images", "img", "--outputs", "o", "--set", "num_pairs=2", "num_pairs.x=1"]),
        ("train", ["--dataset", "folders:places", "--output", "run", "train.lr=[1"]),
        ("train", ["--dataset", "folders:places", "--output", "run", "train.lr=1", "train.lr.x=2"]),
    ],
)
def test_cli_overrides_fail_with_one_line(tmp_path, monkeypatch, capsys, prog, argv):
    monkeypatch.chdir(tmp_path)
    main = _main(prog)
    assert main(argv) == 1
    _one_line(capsys.readouterr().err, f"megaloc-{prog}: error: override '")
    assert _files(tmp_path) == []


def _main(prog: str):
    import importlib

    return importlib.import_module(f"megaloc_sfm.cli.{prog}").main


# -- I2: files that are not UTF-8 -----------------------------------------------------------------


def test_non_utf8_config_file(tmp_path, monkeypatch, capsys):
    path = tmp_path / "latin.yaml"
    path.write_bytes(NOT_UTF8)
    with pytest.raises(ConfigError, match=r"latin\.yaml is not a UTF-8 text file"):
        load_yaml(path)
    monkeypatch.chdir(tmp_path)
    assert _main("train")(["--config", "latin.yaml", "--output", "run"]) == 1
    _one_line(capsys.readouterr().err, "latin.yaml is not a UTF-8 text file")
    assert _files(tmp_path) == ["latin.yaml"]


def test_non_utf8_pairs_file_and_image_list(tmp_path):
    from megaloc_sfm.io.pairs import PairsFileError, read_image_list, read_pairs

    path = tmp_path / "desc.h5"
    path.write_bytes(NOT_UTF8)
    with pytest.raises(PairsFileError, match=r"pairs file .*desc\.h5 is not a UTF-8 text file"):
        read_pairs(path)
    with pytest.raises(PairsFileError, match=r"image list .*desc\.h5 is not a UTF-8 text file"):
        read_image_list(path)


def test_viz_with_a_binary_pairs_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "desc.h5").write_bytes(NOT_UTF8)
    assert _main("viz")(["matrix", "--pairs", "desc.h5", "--output", "m.png"]) == 1
    _one_line(capsys.readouterr().err, "desc.h5 is not a UTF-8 text file")
    assert _files(tmp_path) == ["desc.h5"]


# -- I3: training groups and dataset options ------------------------------------------------------


@pytest.mark.parametrize(
    ("conf", "named"),
    [
        ({"train": 5}, "train is a group of options"),
        ({"train": [1, 2]}, "train is a group of options"),
        ({"val": 5}, "val is a group of options"),
        ({"loss": None}, "loss is a group of options"),
    ],
)
def test_train_group_given_a_value(conf, named):
    from megaloc_sfm.train.options import normalise

    with pytest.raises(ConfigError, match=named):
        normalise(conf)


@pytest.mark.parametrize(
    ("kind", "key", "value"),
    [
        ("folders", "min_images", "abc"),
        ("folders", "min_images", -1),
        ("folders", "min_images", 1.5),
        ("folders", "min_images", True),
        ("gsv_cities", "min_images", 0),
        ("gsv_cities", "cities", "Lund"),
        ("gsv_cities", "same_city", "yes"),
        ("sf_xl", "cell_size", 0),
        ("sf_xl", "group_stride", 0),
        ("sf_xl", "focal_distance", -1.0),
        ("sf_xl", "heading_tolerance", math.inf),
        ("sf_xl", "views", []),
        ("msls", "radius", -5),
        ("msls", "place_spacing", math.nan),
        ("msls", "max_angle", 270),
        ("msls", "min_sequences", 0),
        ("msls", "hard_pool", 0),
        ("colmap", "min_overlap", 0),
        ("colmap", "min_overlap", 2),
        ("posed", "max_distance", 0),
        ("posed", "max_angle", -1),
    ],
)
def test_dataset_option_values_are_checked_before_any_scan(tmp_path, kind, key, value):
    from megaloc_sfm.train.datasets import DatasetError, build_sources
    from megaloc_sfm.train.options import normalise

    spec = {"type": kind, "root": str(tmp_path / "not-scanned"), key: value}
    with pytest.raises(DatasetError, match=rf"^datasets\.0\.{key} must be "):
        normalise({"datasets": [spec]})
    with pytest.raises(DatasetError, match=rf"^dataset\.{key} must be "):
        build_sources(spec)  # the value, not the missing root


def test_dataset_numbers_written_as_text_are_read(tmp_path):
    from megaloc_sfm.train.datasets import dataset_conf

    spec = {"type": "colmap", "root": str(tmp_path), "min_overlap": "1e-2"}
    _, conf = dataset_conf(spec)
    assert conf["min_overlap"] == 0.01


def test_dataset_root_that_is_empty(tmp_path):
    from megaloc_sfm.train.datasets import DatasetError
    from megaloc_sfm.train.options import normalise

    with pytest.raises(DatasetError, match=r"datasets\.0\.root is empty"):
        normalise({"datasets": [{"type": "folders", "root": ""}]})


def test_train_cli_dataset_value_is_one_line(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    argv = ["--dataset", "folders:places", "--output", "run", "datasets.0.min_images=abc"]
    assert _main("train")(argv) == 1
    _one_line(capsys.readouterr().err, "datasets.0.min_images must be an integer >= 1")
    assert _files(tmp_path) == []


# -- I5, I8: megaloc-viz sizes and inputs ---------------------------------------------------------


def test_viz_tile_height_has_a_maximum(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "img").mkdir()
    argv = ["rows", "--images", "img", "--pairs", "p.txt", "--output", "vz", "--tile-height"]
    assert _main("viz")([*argv, "100000"]) == 1
    _one_line(capsys.readouterr().err, "--tile-height must be at most 2000")
    assert _files(tmp_path) == ["img"]


@pytest.mark.parametrize("images", ["nothere", "file.txt"])
def test_viz_rows_checks_the_image_folder_before_making_the_output(
    tmp_path, monkeypatch, capsys, images
):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "file.txt").write_text("a b\n")
    argv = ["rows", "--images", images, "--pairs", "file.txt", "--output", "vz"]
    assert _main("viz")(argv) == 1
    _one_line(capsys.readouterr().err, f"--images {images}")
    assert _files(tmp_path) == ["file.txt"]


def test_viz_rows_checks_the_images_of_the_descriptors_first(tmp_path, monkeypatch, capsys):
    import h5py
    import numpy as np

    monkeypatch.chdir(tmp_path)
    (tmp_path / "other").mkdir()
    with h5py.File(tmp_path / "d.h5", "w") as f:
        for i, name in enumerate(["a.jpg", "b.jpg", "c.jpg"]):
            vec = np.eye(4, dtype=np.float32)[i]
            f.create_group(name).create_dataset("global_descriptor", data=vec)
    argv = ["rows", "--images", "other", "--descriptors", "d.h5", "--output", "vz"]
    assert _main("viz")(argv) == 1
    _one_line(capsys.readouterr().err, "3 image(s) of the descriptors are not in --images other")
    assert _files(tmp_path) == ["d.h5", "other"]


def test_train_output_under_a_file_is_refused_first(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "pairs.txt").write_text("a b\n")
    argv = ["--dataset", "folders:nothere", "--output", "pairs.txt/run", "--device", "cpu"]
    assert _main("train")(argv) == 1
    _one_line(capsys.readouterr().err, "--output pairs.txt/run: pairs.txt is a file")
    assert _files(tmp_path) == ["pairs.txt"]


# -- I7: empty strings are not "this folder" ------------------------------------------------------

EVAL = ["--database", "img", "--queries", "img"]


@pytest.mark.parametrize(
    ("prog", "argv", "message"),
    [
        ("extract", ["--images", "", "--output", "o.h5"], "--images is empty: give a folder"),
        ("extract", ["--images", "img", "--output", "o.h5", "--conf", ""], "--conf is empty"),
        ("extract", ["--images", "img", "--output", "o.h5", "--weights", ""], "--weights is"),
        ("extract", ["--images", "img", "--output", ""], "--output is empty"),
        ("sfm", ["--images", "", "--outputs", "o"], "--images is empty: give a folder"),
        ("sfm", ["--images", "img", "--outputs", ""], "--outputs is empty: give a folder"),
        ("sfm", ["--images", "img", "--outputs", "o", "--config", ""], "--config is empty"),
        ("merge", ["--output", "", "a.h5"], "--output is empty"),
        ("merge", ["--output", "m.h5", ""], "an input file name is empty"),
        ("viz", ["matrix", "--pairs", "", "--output", "m.png"], "--pairs is empty"),
        ("viz", ["rows", "--images", "", "--pairs", "p", "--output", "v"], "--images is empty"),
        ("viz", ["reconstruction", "--model", "m", "--output", ""], "--output is empty"),
        ("train", ["--dataset", "folders:places", "--output", ""], "--output is empty"),
        ("train", ["--output", "run", "--config", ""], "--config is empty"),
        ("train", ["--output", "run", "--val", ""], "--val is empty"),
        ("pairs", ["--images", "", "--num", "2"], "--images is empty"),
        ("pairs", ["--descriptors", "d.h5", "--output", ""], "--output is empty"),
        ("pairs", ["--descriptors", ""], "--descriptors is empty"),
        ("pairs", ["--descriptors", "d.h5", "--query-list", ""], "--query-list is empty"),
        ("pairs", ["--images", "img", "--conf", ""], "--conf is empty"),
        ("evaluate", ["--database", "", "--queries", "img"], "--database is empty"),
        ("evaluate", [*EVAL, "--cache-dir", ""], "--cache-dir is empty"),
        ("evaluate", [*EVAL, "--output", ""], "--output is empty"),
        ("evaluate", [*EVAL, "--conf", ""], "--conf is empty"),
    ],
)
def test_empty_path_options_are_refused(tmp_path, monkeypatch, capsys, prog, argv, message):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "img").mkdir()
    assert _main(prog)(argv) == 2
    name = "eval" if prog == "evaluate" else prog
    _one_line(capsys.readouterr().err, f"megaloc-{name}: error: {message}")
    assert _files(tmp_path) == ["img"]


# -- I10, I11: merge tolerance, fold size ---------------------------------------------------------


@pytest.mark.parametrize("atol", ["nan", "inf", "-1"])
def test_merge_atol_must_be_finite_and_not_negative(tmp_path, monkeypatch, capsys, atol):
    monkeypatch.chdir(tmp_path)
    assert _main("merge")(["--output", "m.h5", "a.h5", "b.h5", "--atol", atol]) == 1
    _one_line(capsys.readouterr().err, "--atol / atol must be a finite number >= 0")
    assert _files(tmp_path) == []


def test_merge_main_checks_atol(tmp_path):
    from megaloc_sfm.merge import MergeError
    from megaloc_sfm.merge import main as merge

    with pytest.raises(MergeError, match="atol must be a finite number"):
        merge({"atol": math.inf}, [tmp_path / "a.h5"], tmp_path / "m.h5")
    assert os.listdir(tmp_path) == []


@pytest.mark.parametrize("fold_every", [-5, 0, 1.5])
def test_descriptor_writer_refuses_fold_every_below_one(tmp_path, fold_every):
    from megaloc_sfm.extract_io import DescriptorWriter

    with pytest.raises(UserError, match=r"fold_every must be an integer >= 1"):
        DescriptorWriter(tmp_path / "o.h5", {"model": "megaloc"}, fold_every=fold_every)
    assert os.listdir(tmp_path) == []


def test_the_hubs_retry_warnings_stay_quiet_under_the_cli() -> None:
    """Offline, huggingface_hub warns at each retry (twice: its handler and ours)."""
    import subprocess
    import sys

    code = (
        "import logging, os; os.environ.pop('HF_HUB_VERBOSITY', None)\n"
        "from megaloc_sfm.cli.common import setup_logging\n"
        "setup_logging()\n"
        "import huggingface_hub.file_download  # what hf_hub_download loads\n"
        "logging.getLogger('huggingface_hub.utils._http').warning('Retrying in 1s [Retry 1/5].')\n"
        "logging.getLogger('megaloc_sfm.weights').warning('ours')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert "Retrying" not in out.stderr and "ours" in out.stderr


def test_a_later_verbose_call_is_verbose_and_the_users_setting_wins(monkeypatch) -> None:
    """HF_HUB_VERBOSITY set by an earlier (quiet) call follows the next call's -v; one the
    user set is left as it is."""
    import logging

    from megaloc_sfm.cli import common

    monkeypatch.delenv("HF_HUB_VERBOSITY", raising=False)
    monkeypatch.setattr(common, "_hf_verbosity", None)
    hub = logging.getLogger("huggingface_hub")
    monkeypatch.setattr(hub, "level", hub.level)
    common.setup_logging(False)
    assert os.environ["HF_HUB_VERBOSITY"] == "error"
    common.setup_logging(True)
    assert os.environ["HF_HUB_VERBOSITY"] == "info"
    monkeypatch.setenv("HF_HUB_VERBOSITY", "warning")  # the user's own
    common.setup_logging(False)
    assert os.environ["HF_HUB_VERBOSITY"] == "warning"
