"""megaloc-extract refuses bad names, outputs, devices and sizes before any work (no model)."""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from megaloc_sfm.cli.extract import main as cli_main
from megaloc_sfm.config import ConfigError
from megaloc_sfm.extract import ExtractError, get_conf
from megaloc_sfm.extract import main as extract_main
from megaloc_sfm.extract_io import journal_dir


def test_whitespace_refused_before_any_work(tmp_path: Path, data_dir: Path, capsys) -> None:
    d = tmp_path / "img"
    (d / "my dir").mkdir(parents=True)
    for n in ("ok.jpg", "my dir/x.jpg", "two words.jpg"):
        shutil.copy(data_dir / "lund/images/01.jpg", d / n)
    out = tmp_path / "f.h5"
    # a missing checkpoint would fail with status 2: status 1 shows nothing was loaded
    rc = cli_main(["--images", str(d), "--output", str(out), "--weights", str(tmp_path / "no")])
    err = capsys.readouterr().err
    assert rc == 1
    assert "'my dir/x.jpg'" in err and "'two words.jpg'" in err and "ok.jpg" not in err
    assert not out.exists() and not journal_dir(out).exists()


def test_output_folder_refused(tmp_path: Path, data_dir: Path, capsys) -> None:
    imgs = tmp_path / "lq"
    imgs.mkdir()
    shutil.copy(data_dir / "corridor/query/0000000.jpg", imgs / "a.jpg")
    victim = tmp_path / "victim"
    victim.mkdir()
    (victim / "notes.txt").write_text("x\n")
    no = str(tmp_path / "no.safetensors")  # nothing is loaded: status 1, not 2
    for output, extra in ((victim, ["--overwrite"]), (victim, []), (f"{tmp_path}/new/", [])):
        rc = cli_main(["--images", str(imgs), "--output", str(output), "--weights", no, *extra])
        assert rc == 1
        assert "--output must be a .h5 file path, not a folder" in capsys.readouterr().err
    assert (victim / "notes.txt").read_text() == "x\n" and sorted(os.listdir(victim)) == [
        "notes.txt"
    ]
    assert not (tmp_path / "new").exists() and not journal_dir(victim).exists()
    # the Python API takes a folder as hloc's export_dir: the preset's file goes in it, and
    # nothing of the folder is touched (here the weights are missing: nothing is written)
    from megaloc_sfm.errors import WeightsError

    with pytest.raises(WeightsError):
        extract_main(None, imgs, victim, overwrite=True, weights=no)
    assert sorted(os.listdir(victim)) == ["notes.txt"]
    with pytest.raises(ExtractError, match=r"^output must be an HDF5 file path"):
        extract_main(None, imgs, victim / "notes.txt", overwrite=True, weights=no)
    assert (victim / "notes.txt").read_text() == "x\n"


def test_bad_device_and_sizes_refused_before_loading(
    tmp_path: Path, data_dir: Path, capsys
) -> None:
    imgs = tmp_path / "img"
    imgs.mkdir()
    shutil.copy(data_dir / "corridor/query/0000000.jpg", imgs / "a.jpg")
    base = ["--images", str(imgs), "--weights", str(tmp_path / "no.safetensors")]
    out = tmp_path / "bad" / "x.h5"
    assert cli_main([*base, "--output", str(out), "--device", "foo"]) == 1
    err = capsys.readouterr().err
    assert "--device 'foo'" in err and "cuda:N" in err and "Traceback" not in err
    assert not out.parent.exists()
    for opt, shown in (
        (["--resize-max", "0"], "--resize-max 0"),
        (["--resize-max", "50"], "--resize-max 50"),
        (["--conf", "megaloc-max100"], "megaloc-max100"),
        (["--conf", "megaloc-100"], "megaloc-100"),
        (["--conf", "megaloc-112"], "megaloc-112"),
    ):
        assert cli_main([*base, "--output", str(out), *opt]) == 1, opt
        err = capsys.readouterr().err
        assert shown in err and "at least 126" in err, err
    assert not out.parent.exists()
    for bad in ("megaloc-max125", "megaloc-125", "megaloc-max-1"):
        with pytest.raises(ConfigError):
            get_conf(bad)
    with pytest.raises(ConfigError, match="--device"):
        get_conf({"device": "cuda:x"})
    assert get_conf("megaloc-max126")["preprocessing"]["resize_max"] == 126
    assert get_conf("megaloc-126")["preprocessing"]["resize"] == 126
    assert get_conf({"device": "cuda:1"})["device"] == "cuda:1"


def test_non_finite_descriptors_are_failures_not_stored(
    tmp_path: Path, data_dir: Path, fill_rule_model, fill_rule_weights: Path
) -> None:
    """A model that gives NaN (damaged weights, an fp16 overflow): reported, never written."""
    import torch
    from conftest import copy_images

    from megaloc_sfm.extract import run
    from megaloc_sfm.io.h5 import read_descriptors
    from megaloc_sfm.weights import resolve_weights

    class NanForWide(torch.nn.Module):  # NaN for the landscape photo, real values otherwise
        def __init__(self) -> None:
            super().__init__()
            self.net = fill_rule_model

        def forward(self, x: torch.Tensor) -> torch.Tensor:
            y = self.net(x)
            return y * float("nan") if x.shape[-1] > x.shape[-2] else y

    sources = {"wide.jpg": "lund/images/01.jpg", "tall.jpg": "sacre_coeur/02928139_3448003521.jpg"}
    images = copy_images(tmp_path / "img", sources)
    conf = {**get_conf("megaloc-max168"), "num_workers": 0}
    out = tmp_path / "f.h5"
    info = resolve_weights(fill_rule_weights)
    report = run(conf, images, out, model=NanForWide(), weights_info=info)
    assert report.extracted == ["tall.jpg"] and list(report.failed) == ["wide.jpg"]
    assert (
        "NaN or infinite" in report.failed["wide.jpg"]
        and "--precision fp32" in report.failed["wide.jpg"]
    )
    names, desc = read_descriptors(out)
    assert names == ["tall.jpg"] and bool(torch.isfinite(torch.from_numpy(desc)).all())


def test_conf_and_resize_max_together_are_refused(tmp_path: Path, data_dir: Path, capsys) -> None:
    from megaloc_sfm.cli.pairs import main as pairs_cli

    images = data_dir / "sacre_coeur"
    both = ["--conf", "megaloc-224", "--resize-max", "300", "--weights", str(tmp_path / "no")]
    assert cli_main(["--images", str(images), "--output", str(tmp_path / "f.h5"), *both]) == 1
    assert "give --conf or --resize-max, not both" in capsys.readouterr().err
    argv = ["--images", str(images), "--num", "2", "--output", str(tmp_path / "p.txt"), *both]
    assert pairs_cli(argv) == 1
    assert "--conf megaloc-max300" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())


def test_entries_another_tool_appended_are_described_again(
    tmp_path: Path, fill_rule_model, fill_rule_weights: Path, caplog
) -> None:
    """hloc's extract_features appends to a file of the same name, without our fingerprints."""
    import logging

    import h5py
    import numpy as np
    from conftest import copy_images

    from megaloc_sfm.extract import run
    from megaloc_sfm.io.h5 import read_descriptors, read_fingerprints
    from megaloc_sfm.weights import resolve_weights

    sources = {"a.jpg": "lund/images/01.jpg", "b.jpg": "lund/images/02.jpg"}
    images = copy_images(tmp_path / "img", sources)
    conf = {**get_conf("megaloc-max168"), "num_workers": 0}
    info = resolve_weights(fill_rule_weights)
    out = tmp_path / "global-feats-megaloc.h5"
    run(conf, images, out, model=fill_rule_model, weights_info=info, image_list=["a.jpg"])
    ours = read_descriptors(out)[1]
    run(conf, images, out, model=fill_rule_model, weights_info=info)
    expected = read_descriptors(out)[1]
    with h5py.File(out, "a") as fd:  # as hloc writes: float16, no source fingerprint
        del fd["b.jpg"]
        fd.create_group("b.jpg").create_dataset(
            "global_descriptor", data=np.ones(8448, np.float16) / 92
        )
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.extract_plan"):
        report = run(conf, images, out, model=fill_rule_model, weights_info=info)
    assert report.changed == ["b.jpg"] and report.extracted == ["b.jpg"]
    assert "written by another tool" in caplog.text and "b.jpg" in caplog.text
    assert set(read_fingerprints(out)) == {"a.jpg", "b.jpg"}
    np.testing.assert_allclose(read_descriptors(out)[1], expected, atol=1e-6)
    assert np.array_equal(read_descriptors(out, ["a.jpg"])[1], ours)
    # an entry of an older megaloc_sfm file (the file's dtype, no fingerprint) is kept
    with h5py.File(out, "a") as fd:
        for k in ("source_size", "source_mtime_ns"):
            del fd["a.jpg"].attrs[k]
    report = run(conf, images, out, model=fill_rule_model, weights_info=info)
    assert report.extracted == [] and sorted(report.skipped) == ["a.jpg", "b.jpg"]


def test_small_images_are_enlarged_with_their_aspect_kept() -> None:
    from megaloc_sfm.extract_conf import MIN_PATCHES, target_size

    prep = get_conf("megaloc-max512")["preprocessing"]
    for h, w in [(100, 50), (50, 100), (90, 90), (112, 84), (84, 112), (20, 3000), (1, 1)]:
        th, tw = target_size(h, w, prep)
        assert th % 14 == 0 and tw % 14 == 0
        assert (th // 14) * (tw // 14) >= MIN_PATCHES
        # a portrait image stays portrait, a square one square, a landscape one landscape
        assert (th > tw) == (h > w) and (th == tw) == (h == w), (h, w, th, tw)
    # the aspect ratio within one patch of rounding
    th, tw = target_size(100, 50, prep)
    assert abs(th / tw - 2.0) < 0.25
    # an image big enough is not enlarged
    assert target_size(120, 160, prep) == (126, 154)
    # an elongated image brought down to resize_max keeps that long side (a wider short one)
    for h, w in [(2000, 20000), (10, 2000), (20000, 2000)]:
        th, tw = target_size(h, w, get_conf("megaloc-max322")["preprocessing"])
        assert max(th, tw) == 322 and (th // 14) * (tw // 14) >= MIN_PATCHES, (h, w, th, tw)
