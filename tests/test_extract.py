"""megaloc-extract on real photos with the fill-rule checkpoint: layout, values, safety."""

from __future__ import annotations

import logging
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import cv2
import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import copy_images, hloc_names
from PIL import Image

from megaloc_sfm.cli.extract import main as cli_main
from megaloc_sfm.extract import ExtractError, get_conf, run, target_size
from megaloc_sfm.extract_io import IncompatibleFileError, journal_dir
from megaloc_sfm.io.h5 import list_names, read_attrs, read_descriptors
from megaloc_sfm.models.megaloc import IMAGENET_MEAN, IMAGENET_STD
from megaloc_sfm.weights import WeightsInfo, resolve_weights

ROOT = Path(__file__).resolve().parents[1]
CONF = "megaloc-max224"  # small, and mixed sizes exercise batching by size
SOURCES = {
    "a/sacre.jpg": "sacre_coeur/02928139_3448003521.jpg",  # portrait 780x1063
    "lund.jpg": "lund/images/01.jpg",  # 1024x768
    "sacre2.jpg": "sacre_coeur/03903474_1471484089.jpg",  # 1080x695
    "b/c/corridor.jpg": "corridor/query/0000000.jpg",  # 160x120: not enlarged
}


def hloc_descriptors(path: Path, names: list[str]) -> np.ndarray:
    """hloc's pairs_from_retrieval.get_descriptors."""
    with h5py.File(str(path), "r", libver="latest") as fd:
        return np.stack([fd[n]["global_descriptor"].__array__() for n in names]).astype(np.float32)


def independent_input(path: Path, size: tuple[int, int]) -> torch.Tensor:
    """OpenCV decode -> float [0, 1] -> antialiased bilinear resize -> ImageNet normalisation."""
    rgb = cv2.imread(str(path), cv2.IMREAD_COLOR)[..., ::-1].copy()
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 255.0
    x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
    mean, std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
    return (x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1)


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return copy_images(tmp_path_factory.mktemp("images"), SOURCES)


@pytest.fixture(scope="module")
def info(fill_rule_weights: Path) -> WeightsInfo:
    return resolve_weights(fill_rule_weights)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, images, fill_rule_model, info) -> Path:
    """An uninterrupted in-process run over ``images`` (batch 2, no workers)."""
    out = tmp_path_factory.mktemp("ref") / "ref.h5"
    conf = get_conf(CONF)
    conf.update(batch_size=2, num_workers=0)
    report = run(conf, images, out, model=fill_rule_model, weights_info=info)
    assert sorted(report.extracted) == sorted(SOURCES) and not report.failed
    return out


def _cli(*args: str, env: dict | None = None) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "megaloc_sfm.cli.extract", *args],
        cwd=ROOT,
        env={**os.environ, **(env or {})},
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )


def test_hloc_layout_and_values(reference: Path, images: Path, fill_rule_model, info) -> None:
    names = hloc_names(reference)
    assert names == sorted(SOURCES)  # "a/sacre.jpg" is the nested group a -> sacre.jpg
    with h5py.File(reference, "r") as fd:
        assert isinstance(fd["a"], h5py.Group) and "sacre.jpg" in fd["a"]
        for n in names:
            assert fd[n]["global_descriptor"].shape == (8448,)
            assert fd[n]["global_descriptor"].dtype == np.float32
            w, h = Image.open(images / n).size
            np.testing.assert_array_equal(fd[n]["image_size"][()], [w, h])
    desc = hloc_descriptors(reference, names)
    prep = get_conf(CONF)["preprocessing"]
    with torch.inference_mode():
        for n, d in zip(names, desc, strict=True):
            w, h = Image.open(images / n).size
            size = target_size(h, w, prep)
            assert size[0] % 14 == 0 and size[1] % 14 == 0 and max(size) <= 224
            expected = fill_rule_model(independent_input(images / n, size))[0].numpy()
            np.testing.assert_allclose(d, expected, atol=1e-5)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1.0, atol=1e-5)
    # corridor 160x120 is not enlarged, only rounded to multiples of 14
    assert target_size(120, 160, prep) == (126, 154)
    assert target_size(1063, 780, prep) == (224, 168)
    attrs = read_attrs(reference)
    assert attrs["weights_sha256"] == info.sha256 and attrs["weights"] == str(info.path)
    assert attrs["model"] == "megaloc" and attrs["precision"] == "fp32"
    assert '"resize_max": 224' in attrs["preprocessing"]
    assert not journal_dir(reference).exists()


def test_grayscale_rgba_16bit_and_square_batches(
    tmp_path: Path, data_dir: Path, fill_rule_model, info
) -> None:
    rgb = cv2.imread(str(data_dir / SOURCES["lund.jpg"]))[..., ::-1]
    gray = cv2.cvtColor(np.ascontiguousarray(rgb), cv2.COLOR_RGB2GRAY)
    d = tmp_path / "img"
    d.mkdir()
    Image.fromarray(rgb).save(d / "rgb.png")
    Image.fromarray(np.dstack([rgb, np.full(gray.shape, 90, np.uint8)])).save(d / "rgba.png")
    Image.fromarray(gray).save(d / "gray.png")
    Image.fromarray(np.repeat(gray[..., None], 3, 2)).save(d / "gray3.png")
    cv2.imwrite(str(d / "gray16.png"), gray.astype(np.uint16) * 257)
    conf = get_conf("megaloc-168")  # square: stacked batches of 3, with a worker
    conf.update(batch_size=3, num_workers=1)
    out = tmp_path / "f.h5"
    run(conf, d, out, model=fill_rule_model, weights_info=info)
    names, desc = read_descriptors(out)
    v = dict(zip(names, desc, strict=True))
    np.testing.assert_allclose(v["rgba.png"], v["rgb.png"], atol=1e-5)
    np.testing.assert_allclose(v["gray.png"], v["gray3.png"], atol=1e-5)
    np.testing.assert_allclose(v["gray16.png"], v["gray3.png"], atol=1e-5)
    assert float(v["gray.png"] @ v["rgb.png"]) < 0.99999  # colour matters: a real difference
    with torch.inference_mode():
        expected = fill_rule_model(independent_input(d / "rgb.png", (168, 168)))[0].numpy()
    np.testing.assert_allclose(v["rgb.png"], expected, atol=1e-5)


def test_corrupt_files_skipped_and_reported(
    tmp_path: Path, data_dir: Path, fill_rule_weights: Path, capsys, caplog
) -> None:
    d = tmp_path / "img"
    d.mkdir()
    shutil.copy(data_dir / SOURCES["b/c/corridor.jpg"], d / "good.jpg")
    (d / "text.jpg").write_text("this is not a JPEG\n")
    data = (data_dir / SOURCES["lund.jpg"]).read_bytes()
    (d / "truncated.jpg").write_bytes(data[: len(data) // 2])
    out = tmp_path / "f.h5"
    args = ["--images", str(d), "--output", str(out), "--weights", str(fill_rule_weights)]
    args += ["--conf", CONF, "--num-workers", "1"]
    with caplog.at_level(logging.INFO):
        assert cli_main(args) == 1
    text = capsys.readouterr().out
    assert "2 image(s) failed" in text and "good.jpg" not in text
    assert list_names(out) == ["good.jpg"]
    logged = [r for r in caplog.records if "text.jpg" in r.getMessage()]
    # each failure reported once when it happens (a warning) and once in the summary
    assert [r.levelno for r in logged] == [logging.WARNING, logging.ERROR]
    assert sum(r.getMessage().count("truncated.jpg") for r in caplog.records) == 2
    assert text.count("text.jpg") == 0
    # a rerun skips what is done and still reports the failures (once each again)
    caplog.clear()
    with caplog.at_level(logging.INFO):
        assert cli_main(args) == 1
    assert "2 image(s) failed" in capsys.readouterr().out
    assert sum(r.getMessage().count("text.jpg") for r in caplog.records) == 2
    assert list_names(out) == ["good.jpg"]


def test_kill_and_resume(tmp_path: Path, images: Path, reference: Path, fill_rule_weights) -> None:
    out = tmp_path / "killed.h5"
    args = ["--images", str(images), "--output", str(out), "--weights", str(fill_rule_weights)]
    args += ["--conf", CONF, "--batch-size", "1", "--fold-every", "1", "--num-workers", "1"]
    proc = _cli(*args)
    journal = journal_dir(out)
    deadline = time.time() + 300
    while time.time() < deadline and proc.poll() is None:
        if any(journal.glob("batch-*.npz")) or (out.exists() and list_names(out)):
            break
        time.sleep(0.01)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    assert proc.returncode == -signal.SIGKILL, proc.stdout.read()
    done = list_names(out) if out.exists() else []  # the file left behind is readable
    assert set(done) < set(SOURCES)
    resumed = _cli(*args)
    log = resumed.communicate(timeout=300)[0]
    assert resumed.returncode == 0, log
    names, desc = read_descriptors(out)
    ref_names, ref = read_descriptors(reference)
    assert names == ref_names
    np.testing.assert_allclose(desc, ref, atol=1e-5)
    assert not journal.exists()
    assert "already there" in log


def test_mismatched_settings_refused(
    tmp_path: Path, images: Path, reference: Path, fill_rule_model, info
) -> None:
    out = tmp_path / "f.h5"
    shutil.copy(reference, out)
    before = out.read_bytes()
    with pytest.raises(IncompatibleFileError) as err:
        run("megaloc-168", images, out, model=fill_rule_model, weights_info=info)
    msg = str(err.value)
    assert str(out) in msg and "preprocessing.resize" in msg
    assert msg.endswith(
        "Delete it, start it anew with megaloc-extract --overwrite, or choose another descriptor "
        "file."
    )
    assert "--output" not in msg
    other = WeightsInfo(info.path, "argument", "/elsewhere/other.safetensors", sha256="ab" * 32)
    with pytest.raises(IncompatibleFileError, match="weights: sha256") as err:
        run(CONF, images, out, model=fill_rule_model, weights_info=other)
    assert "/elsewhere/other.safetensors" in str(err.value)
    assert out.read_bytes() == before  # nothing lost or changed
    assert not journal_dir(out).exists()
    # the same weights found another way (same sha256) are accepted
    same = WeightsInfo(info.path, "env", "copy", sha256=info.sha256)
    report = run(CONF, images, out, model=fill_rule_model, weights_info=same)
    assert not report.extracted and len(report.skipped) == len(SOURCES)
    # --overwrite starts anew with the new settings
    conf = get_conf("megaloc-168")
    conf.update(as_half=True, num_workers=0)
    report = run(
        conf,
        images,
        out,
        image_list=["b/c/corridor.jpg"],
        model=fill_rule_model,
        weights_info=other,
        overwrite=True,
    )
    assert list_names(out) == ["b/c/corridor.jpg"] == report.extracted
    with h5py.File(out, "r") as fd:
        assert fd["b/c/corridor.jpg/global_descriptor"].dtype == np.float16
    assert read_attrs(out)["weights_sha256"] == "ab" * 32
    assert read_attrs(out)["dtype"] == "float16"
    # --as-half stores the float32 descriptor rounded
    with torch.inference_mode():
        exp = fill_rule_model(independent_input(images / "b/c/corridor.jpg", (168, 168)))[0]
    np.testing.assert_allclose(read_descriptors(out)[1][0], exp.numpy(), atol=1e-3)


def test_precision(tmp_path: Path, images: Path, reference: Path, fill_rule_model, info) -> None:
    conf = get_conf(CONF)
    conf.update(precision="fp16", num_workers=0)
    with pytest.raises(ExtractError, match="fp16 needs a CUDA device"):
        run(conf, images, tmp_path / "x.h5", model=fill_rule_model, weights_info=info)
    assert not (tmp_path / "x.h5").exists()
    conf["precision"] = "bf16"
    out = tmp_path / "bf16.h5"
    run(conf, images, out, image_list=["lund.jpg"], model=fill_rule_model, weights_info=info)
    d = read_descriptors(out)[1][0]
    r = read_descriptors(reference, ["lund.jpg"])[1][0]
    assert abs(np.linalg.norm(d) - 1.0) < 1e-5
    assert float(d @ r) > 0.98 and not np.allclose(d, r, atol=1e-5)
    assert read_attrs(out)["precision"] == "bf16"


def _fingerprint(path: Path) -> list[int]:
    st = path.stat()
    return [st.st_size, st.st_mtime_ns]


def test_changed_image_is_extracted_again(
    tmp_path: Path, data_dir: Path, fill_rule_model, info
) -> None:
    d = tmp_path / "img"
    d.mkdir()
    shutil.copy(data_dir / "corridor/query/0000000.jpg", d / "01.jpg")
    shutil.copy(data_dir / "corridor/query/0000001.jpg", d / "02.jpg")
    out = tmp_path / "f.h5"
    conf = get_conf("megaloc-168")
    conf["num_workers"] = 0
    first = run(conf, d, out, model=fill_rule_model, weights_info=info)
    assert sorted(first.extracted) == ["01.jpg", "02.jpg"] and not first.changed
    assert read_attrs(out)["image_root"] == str(d.resolve())
    with h5py.File(out, "r") as fd:
        for n in ("01.jpg", "02.jpg"):
            got = [int(fd[n].attrs["source_size"]), int(fd[n].attrs["source_mtime_ns"])]
            assert got == _fingerprint(d / n)
    old = read_descriptors(out, ["01.jpg"])[1][0]
    # another photo under the same name: its descriptor is replaced
    shutil.copy(data_dir / "corridor/ref/0000050.jpg", d / "01.jpg")
    again = run(conf, d, out, model=fill_rule_model, weights_info=info)
    assert again.changed == ["01.jpg"] == again.extracted and again.skipped == ["02.jpg"]
    assert hloc_names(out) == ["01.jpg", "02.jpg"]
    new = hloc_descriptors(out, ["01.jpg"])[0]
    with torch.inference_mode():
        expected = fill_rule_model(independent_input(d / "01.jpg", (168, 168)))[0].numpy()
    np.testing.assert_allclose(new, expected, atol=1e-5)
    assert float(new @ old) < 0.9999
    with h5py.File(out, "r") as fd:
        assert [int(v) for v in fd["01.jpg"].attrs.values()] != []
        assert int(fd["01.jpg"].attrs["source_size"]) == (d / "01.jpg").stat().st_size
    # the same bytes with a new modification time count as changed too; then all is skipped
    os.utime(d / "02.jpg", ns=(1, 10**18))
    assert run(conf, d, out, model=fill_rule_model, weights_info=info).changed == ["02.jpg"]
    assert run(conf, d, out, model=fill_rule_model, weights_info=info).extracted == []
    # entries of a file written without fingerprints (older files) count as unchanged
    with h5py.File(out, "a") as fd:
        for n in ("01.jpg", "02.jpg"):
            for k in ("source_size", "source_mtime_ns"):
                del fd[n].attrs[k]
    shutil.copy(data_dir / "corridor/ref/0000051.jpg", d / "02.jpg")
    last = run(conf, d, out, model=fill_rule_model, weights_info=info)
    assert last.extracted == [] and sorted(last.skipped) == ["01.jpg", "02.jpg"]


def test_incompatible_file_refused_before_loading(
    tmp_path: Path, images: Path, reference: Path, capsys
) -> None:
    out = tmp_path / "f.h5"
    shutil.copy(reference, out)
    before = out.read_bytes()
    args = ["--images", str(images), "--output", str(out), "--conf", "megaloc-168"]
    # a missing checkpoint would give status 2: status 1 shows the weights were not loaded
    assert cli_main([*args, "--weights", str(tmp_path / "no.safetensors")]) == 1
    err = capsys.readouterr().err
    assert f"{out} was made with other settings" in err
    assert "start it anew with megaloc-extract --overwrite, or choose another descriptor" in err
    assert out.read_bytes() == before and not journal_dir(out).exists()


def test_a_complete_file_needs_no_weights(
    tmp_path: Path, images: Path, reference: Path, fill_rule_weights: Path, monkeypatch, caplog
) -> None:
    """Nothing missing: no model is loaded (no hub lookup); explicit weights are still checked."""
    out = tmp_path / "f.h5"
    shutil.copy(reference, out)
    before = out.read_bytes()
    monkeypatch.delenv("MEGALOC_WEIGHTS", raising=False)
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    args = ["--images", str(images), "--output", str(out), "--conf", CONF]
    assert cli_main(args) == 0  # without weights anywhere: status 2 if they were looked for
    assert out.read_bytes() == before
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.extract"):
        report = run(CONF, images, out)
    assert report.skipped == sorted(SOURCES) and not report.extracted
    assert "nothing to extract, model not loaded" in caplog.text
    other = tmp_path / "other.safetensors"
    other.write_bytes(b"other weights")  # only hashed, never loaded
    with pytest.raises(IncompatibleFileError, match="weights: sha256"):
        run(CONF, images, out, weights=other)
    monkeypatch.setenv("MEGALOC_WEIGHTS", str(other))
    assert cli_main(args) == 1
    assert cli_main([*args, "--weights", str(fill_rule_weights)]) == 0
    assert out.read_bytes() == before


def test_overwrite_keeps_the_file_until_the_weights_load(
    tmp_path: Path, images: Path, reference: Path, capsys
) -> None:
    out = tmp_path / "f.h5"
    shutil.copy(reference, out)
    before = out.read_bytes()
    base = ["--images", str(images), "--overwrite", "--weights", str(tmp_path / "no.safetensors")]
    assert cli_main([*base, "--output", str(out)]) == 2
    assert "weights file not found" in capsys.readouterr().err
    assert out.read_bytes() == before
    # an output that is not .h5 is refused before anything: --overwrite cannot delete a photo
    photo = images / "lund.jpg"
    size = photo.stat().st_size
    for bad in (photo, tmp_path / "noext"):
        assert cli_main([*base, "--output", str(bad)]) == 1
        assert "must be an HDF5 file path ending in .h5" in capsys.readouterr().err
    assert photo.stat().st_size == size and not (tmp_path / "noext").exists()


def test_a_symlinked_output_is_updated_through_the_link(
    tmp_path: Path, images: Path, reference: Path, fill_rule_model, info
) -> None:
    real = tmp_path / "store" / "f.h5"
    real.parent.mkdir()
    run(CONF, images, real, image_list=["lund.jpg"], model=fill_rule_model, weights_info=info)
    link = tmp_path / "link.h5"
    link.symlink_to(real)
    report = run(CONF, images, link, model=fill_rule_model, weights_info=info)
    assert report.skipped == ["lund.jpg"] and len(report.extracted) == len(SOURCES) - 1
    assert link.is_symlink() and list_names(real) == list_names(reference)
