"""Faster preprocessing: the exact path unchanged, ``resize_uint8`` and ``jpeg_draft``
(the ``-fast`` presets), and descriptor files that stay comparable with earlier ones."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch
import torch.nn.functional as F
from conftest import copy_images
from PIL import Image

from megaloc_sfm.config import ConfigError
from megaloc_sfm.eval_cache import descriptor_settings
from megaloc_sfm.extract import get_conf, load_image, run
from megaloc_sfm.extract_conf import target_size
from megaloc_sfm.extract_env import file_attrs
from megaloc_sfm.extract_io import IncompatibleFileError
from megaloc_sfm.io.h5 import read_attrs, read_descriptors
from megaloc_sfm.io.pixels import DRAFT_MARGIN, read_image_reduced
from megaloc_sfm.models.megaloc import IMAGENET_MEAN, IMAGENET_STD
from megaloc_sfm.weights import resolve_weights

PORTRAIT = "sacre_coeur/02928139_3448003521.jpg"  # 780x1063
LANDSCAPE = "sacre_coeur/03903474_1471484089.jpg"  # 1080x695
STREET = "lund/images/01.jpg"  # 1024x768
ODD = "sacre_coeur/17295357_9106075285.jpg"  # 1013x673: both sides odd
#: the keys every descriptor file recorded before resize_uint8 and jpeg_draft existed
EARLIER_KEYS = {"resize", "resize_max", "resize_force", "interpolation", "antialias"}
EARLIER_KEYS |= {"exif_orientation"}
STD = torch.tensor(IMAGENET_STD).view(3, 1, 1)


def float_input(rgb: np.ndarray, size: tuple[int, int]) -> torch.Tensor:
    """float [0, 1] -> antialiased bilinear resize -> ImageNet normalisation ``[3, *size]``."""
    x = torch.from_numpy(rgb.copy()).permute(2, 0, 1)[None].float() / 255.0
    if size != tuple(x.shape[-2:]):
        x = F.interpolate(x, size=size, mode="bilinear", align_corners=False, antialias=True)
    mean, std = torch.tensor(IMAGENET_MEAN), torch.tensor(IMAGENET_STD)
    return ((x - mean.view(1, 3, 1, 1)) / std.view(1, 3, 1, 1))[0]


def turned(src: Path, dst: Path) -> Path:
    """``src`` saved again with EXIF orientation 6 (shown turned 90 degrees clockwise)."""
    img = Image.open(src)
    exif = img.getexif()
    exif[0x0112] = 6
    img.save(dst, quality=92, exif=exif)
    return dst


@pytest.fixture(scope="module")
def phone(tmp_path_factory: pytest.TempPathFactory, data_dir: Path) -> dict[str, Path]:
    """Phone-size 4032x3024 JPEGs (a bundled photo enlarged), upright and with orientation 6."""
    root = tmp_path_factory.mktemp("phone")
    big = Image.open(data_dir / LANDSCAPE).convert("RGB").resize((4032, 3024), Image.BILINEAR)
    big.save(root / "phone.jpg", quality=90)
    return {"upright": root / "phone.jpg", "turned": turned(root / "phone.jpg", root / "t.jpg")}


@pytest.mark.parametrize("preset", ["megaloc", "megaloc-max512"])
def test_exact_path_is_the_float_resize(preset: str, data_dir: Path, tmp_path: Path) -> None:
    conf = get_conf(preset)
    for rel in (PORTRAIT, STREET):
        path = data_dir / rel
        x, size = load_image(path, conf)
        rgb = np.asarray(Image.open(path).convert("RGB"))
        assert size == (rgb.shape[1], rgb.shape[0])
        assert torch.equal(x, float_input(rgb, tuple(x.shape[-2:])))
    # an EXIF-turned file: the upright pixels (turned in place) and the upright size
    path = turned(data_dir / STREET, tmp_path / "t.jpg")
    x, size = load_image(path, conf)
    stored = np.asarray(Image.open(path).convert("RGB"))
    upright = np.rot90(stored, k=-1)
    assert size == (upright.shape[1], upright.shape[0]) == (768, 1024)
    assert torch.equal(x, float_input(upright, tuple(x.shape[-2:])))


def test_resize_uint8_within_one_level(data_dir: Path) -> None:
    exact, fast = get_conf("megaloc"), get_conf("megaloc")
    fast["preprocessing"]["resize_uint8"] = True
    for rel in (PORTRAIT, LANDSCAPE, "corridor/query/0000000.jpg"):  # shrunk, and enlarged
        a, size_a = load_image(data_dir / rel, exact)
        b, size_b = load_image(data_dir / rel, fast)
        assert size_a == size_b and a.shape == b.shape
        levels = ((a - b) * STD).abs() * 255
        assert 0 < float(levels.max()) <= 1.0 + 1e-4, rel  # rounded to 8 bits, no more


def test_jpeg_draft_decodes_smaller(phone: dict[str, Path]) -> None:
    def square(h: int, w: int) -> tuple[int, int]:
        return (322, 322)

    small, size, orientation = read_image_reduced(phone["upright"], min_hw=square)
    assert size == (4032, 3024) and orientation == 1
    assert small.shape == (756, 1008, 3)  # 1/4 scale: 1/8 would be under 2 x 322
    assert min(small.shape[:2]) >= DRAFT_MARGIN * 322
    small, size, orientation = read_image_reduced(phone["turned"], min_hw=square)
    assert size == (3024, 4032)  # the upright size of the file
    assert small.shape == (756, 1008, 3) and orientation == 6  # as stored, still to turn
    # a turned file is asked for its stored sides: upright 896 x 672 -> stored width >= 1792,
    # height >= 1344: 1/2 scale (asked unturned, height >= 1792 would forbid it)
    tall = get_conf("megaloc-max896")["preprocessing"]
    small, size, _ = read_image_reduced(
        phone["turned"], min_hw=lambda h, w: target_size(h, w, tall)
    )
    assert small.shape == (1512, 2016, 3) and size == (3024, 4032)
    full, size, orientation = read_image_reduced(phone["turned"])  # no min_hw: whole, upright
    assert full.shape == (4032, 3024, 3) and size == (3024, 4032) and orientation == 1


def test_jpeg_draft_leaves_other_formats_whole(data_dir: Path, tmp_path: Path) -> None:
    png = tmp_path / "street.png"
    Image.open(data_dir / STREET).save(png)
    small, size, _ = read_image_reduced(png, min_hw=lambda h, w: (126, 126))
    assert small.shape == (768, 1024, 3) and size == (1024, 768)
    small, _, _ = read_image_reduced(data_dir / STREET, min_hw=lambda h, w: (126, 126))
    assert small.shape == (384, 512, 3)  # the JPEG itself: 1/2 scale


def test_jpeg_draft_decodes_phone_multi_picture_files_smaller(phone, tmp_path: Path) -> None:
    """Phones write multi-picture JPEGs (MPO: a depth or gain map after the photo), named
    .jpg; Pillow opens them as MPO, and they are decoded smaller as JPEGs are."""
    mpo = tmp_path / "phone.jpg"
    photo = Image.open(phone["upright"])
    depth = photo.convert("L").resize((320, 240))  # a second picture, as a depth map is
    photo.save(mpo, format="MPO", save_all=True, append_images=[depth], quality=90)
    assert Image.open(mpo).format == "MPO"
    small, size, _ = read_image_reduced(mpo, min_hw=lambda h, w: (322, 322))
    assert small.shape == (756, 1008, 3) and size == (4032, 3024)


@pytest.mark.parametrize("preset", ["megaloc-fast", "megaloc-max322-fast", "megaloc-max1024-fast"])
def test_fast_presets_keep_the_input_size(preset: str, phone: dict[str, Path]) -> None:
    exact = get_conf(preset.removesuffix("-fast"))
    for path in phone.values():
        a, size_a = load_image(path, exact)
        b, size_b = load_image(path, get_conf(preset))
        assert size_a == size_b and a.shape == b.shape  # from the file's size, not the decode


@pytest.mark.parametrize("orientation", range(1, 9))
def test_fast_input_of_a_turned_photo_near_the_exact_one(
    orientation: int, data_dir: Path, tmp_path: Path
) -> None:
    """Every EXIF orientation of a photo with odd sides (1013 x 673: decoded 507 x 337, the
    last row and column half a block): the fast input is as near the exact one as the
    upright photo's. Turned before resizing, the partial row or column would land at the
    top or left and shift the input by up to a pixel (30 to 46 levels off the border, 2.4
    to 4.3 on average, against 7.1 and 0.62 here)."""
    img = Image.open(data_dir / ODD)
    exif = img.getexif()
    exif[0x0112] = orientation
    path = tmp_path / "o.jpg"
    img.save(path, quality=95, exif=exif)
    a, size_a = load_image(path, get_conf("megaloc-168"))
    b, size_b = load_image(path, get_conf("megaloc-168-fast"))
    assert size_a == size_b == ((673, 1013) if orientation >= 5 else (1013, 673))
    d = ((a - b) * STD).abs() * 255
    assert float(d[:, 1:-1, 1:-1].max()) < 10.0 and float(d.mean()) < 1.0, orientation


def test_fast_input_near_the_exact_one(data_dir: Path) -> None:
    """A real photo decoded at 1/2 scale for a 168-pixel input: close to the exact input.
    Its 695 rows decode to 348, the last one half a block: resized as 348 whole rows the
    input would be shifted by up to a pixel at the bottom (42.8 dB), mis-oriented far off."""
    path = data_dir / LANDSCAPE
    small, _, _ = read_image_reduced(path, min_hw=lambda h, w: (168, 168))
    assert small.shape[:2] == (348, 540)
    a, _ = load_image(path, get_conf("megaloc-168"))
    b, _ = load_image(path, get_conf("megaloc-168-fast"))
    d = (a - b) * STD
    psnr = float(10 * torch.log10(1 / d.pow(2).mean()))
    assert 50.0 < psnr < 58.0  # near, and not the exact path (decoded smaller indeed)
    inner = ((a - b) * STD)[:, :-1, :-1].abs().max() * 255  # the last row and column aside
    assert float(inner) < 8.0


def test_presets_and_checks() -> None:
    conf = get_conf("megaloc-fast")
    assert conf["output"] == "global-feats-megaloc-fast"
    assert conf["preprocessing"]["resize"] == 322
    assert conf["preprocessing"]["resize_uint8"] and conf["preprocessing"]["jpeg_draft"]
    conf = get_conf("megaloc-max1024-fast")
    assert conf["output"] == "global-feats-megaloc-max1024-fast"
    assert conf["preprocessing"]["resize_max"] == 1024 and conf["preprocessing"]["jpeg_draft"]
    assert not get_conf("megaloc")["preprocessing"]["jpeg_draft"]
    with pytest.raises(ConfigError, match=r"preprocessing\.resize_uint8 works with interpolation"):
        get_conf({"preprocessing": {"resize_uint8": True, "interpolation": "bicubic"}})
    for bad in ({"interpolation": "area"}, {"antialias": False}):
        with pytest.raises(ConfigError, match=r"preprocessing\.jpeg_draft needs an antialiased"):
            get_conf({"preprocessing": {"jpeg_draft": True, **bad}})
    with pytest.raises(ConfigError, match=r"preprocessing\.jpeg_draft must be true or false"):
        get_conf({"preprocessing": {"jpeg_draft": "yes"}})
    with pytest.raises(ConfigError, match="each also with -fast"):
        get_conf("megaloc-quick")


def test_records_left_as_before_at_the_defaults() -> None:
    """Files and evaluation caches of the exact preprocessing record what they did before
    the new keys existed, so earlier files are completed and earlier caches reused."""
    recorded = json.loads(file_attrs(get_conf("megaloc-max512"), None)["preprocessing"])
    assert set(recorded) == EARLIER_KEYS
    assert set(descriptor_settings(get_conf("megaloc"))["preprocessing"]) == EARLIER_KEYS
    fast = json.loads(file_attrs(get_conf("megaloc-fast"), None)["preprocessing"])
    assert fast["jpeg_draft"] is True and fast["resize_uint8"] is True


def test_fast_extraction(tmp_path: Path, data_dir: Path, phone, fill_rule_model) -> None:
    images = copy_images(tmp_path / "images", {"p.jpg": PORTRAIT, "s.jpg": STREET})
    shutil.copy(phone["turned"], images / "phone.jpg")
    info = resolve_weights(fill_rule_model.weights_info.path)
    exact_file = tmp_path / "exact.h5"
    conf = get_conf("megaloc-max224")
    conf["num_workers"] = 0
    assert run(conf, images, exact_file, model=fill_rule_model, weights_info=info).ok
    before = exact_file.read_bytes()
    fast = get_conf("megaloc-max224-fast")
    fast["num_workers"] = 0
    with pytest.raises(IncompatibleFileError) as err:
        run(fast, images, exact_file, model=fill_rule_model, weights_info=info)
    assert "preprocessing.jpeg_draft: False in the file, True now" in str(err.value)
    assert "preprocessing.resize_uint8: False in the file, True now" in str(err.value)
    assert exact_file.read_bytes() == before
    out = tmp_path / "fast.h5"
    report = run(fast, images, out, model=fill_rule_model, weights_info=info)
    assert sorted(report.extracted) == ["p.jpg", "phone.jpg", "s.jpg"]
    assert json.loads(read_attrs(out)["preprocessing"])["jpeg_draft"] is True
    names, desc = read_descriptors(out)
    with h5py.File(out, "r") as fd:
        assert [int(v) for v in fd["phone.jpg"]["image_size"][()]] == [3024, 4032]
    with torch.no_grad():
        for name, vec in zip(names, desc, strict=True):
            x, _ = load_image(images / name, fast)
            ref = fill_rule_model(x[None])[0].numpy()
            np.testing.assert_allclose(vec, ref, atol=1e-5)
    _, exact_desc = read_descriptors(exact_file)
    assert np.all((desc * exact_desc).sum(1) > 0.9)  # the same photos, described alike
