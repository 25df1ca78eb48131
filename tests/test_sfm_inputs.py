"""megaloc-sfm's image checks: formats pycolmap cannot read, huge images, broken files."""

from __future__ import annotations

from pathlib import Path

import pycolmap
import pytest
from conftest import copy_images
from PIL import Image

from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import features
from megaloc_sfm.colmap.retrieval_stages import megaloc_descriptors
from megaloc_sfm.errors import UserError

LUND = {"01.jpg": "lund/images/01.jpg", "02.jpg": "lund/images/02.jpg"}


def test_webp_is_refused_before_any_work(
    tmp_path: Path, data_dir: Path, fill_rule_weights: Path, capsys: pytest.CaptureFixture
) -> None:
    images = copy_images(tmp_path / "images", LUND)
    with Image.open(data_dir / "lund/images/03.jpg") as im:
        im.save(images / "03.webp")
    bitmap = pycolmap.Bitmap.read(str(images / "03.webp"), False)
    if bitmap is not None and not bitmap.is_empty:
        assert features.pycolmap_decodes(".webp")  # the pycolmap installed decides
        pytest.skip(f"pycolmap {pycolmap.__version__} reads WebP: nothing to refuse")
    out = tmp_path / "out"
    argv = ["--images", str(images), "--outputs", str(out), "--weights", str(fill_rule_weights)]
    rc = sfm_cli.main([*argv, "--set", "descriptors.preset=megaloc-max224"])
    err = capsys.readouterr().err
    assert rc == 1, err
    line = err.strip().splitlines()[-1]
    assert "03.webp" in line and ".webp images" in line and "1 of the images" in line
    assert "JPEG or PNG" in line and "--image-list" in line and "Traceback" not in err
    # nothing was computed or written: no descriptors, no stages.json, no config.yaml
    assert not out.exists() or list(out.iterdir()) == []
    # the probe agrees with reading the file; the readable ones pass
    assert not features.pycolmap_decodes(".webp")
    assert features.pycolmap_decodes(".JPG") and features.pycolmap_decodes(".png")
    features.check_decodable(images, ["01.jpg", "02.jpg"])


def test_a_query_that_pycolmap_cannot_read_is_named(tmp_path: Path, data_dir: Path) -> None:
    with Image.open(data_dir / "lund/images/03.jpg") as im:
        im.save(tmp_path / "q.webp")
    if pycolmap.Bitmap.read(str(tmp_path / "q.webp"), False) is not None:
        pytest.skip(f"pycolmap {pycolmap.__version__} reads WebP")
    conf = {**features.default_conf, "max_image_size": 640}
    with pytest.raises(features.FeatureError, match=r"cannot read \.webp images .*q\.webp"):
        features.extract_image(tmp_path / "q.webp", conf)


def test_huge_png_header_is_read_not_refused(tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    images = copy_images(tmp_path / "images", {"01.jpg": "lund/images/01.jpg"})
    Image.new("L", (14000, 14000)).save(images / "big.png")  # 196 Mpx, small on disk
    out = tmp_path / "out"
    argv = ["--images", str(images), "--outputs", str(out), "--retrieval", "exhaustive"]
    rc = sfm_cli.main([*argv, "--camera-mode", "single"])
    err = capsys.readouterr().err
    # the header was read: the two sizes are what stops the run, in one line
    assert rc == 1 and "Traceback" not in err and "DecompressionBomb" not in err
    line = err.strip().splitlines()[-1]
    assert "2 sizes" in line and "14000x14000 (big.png)" in line and "1024x768" in line
    assert features.image_size(images / "big.png") == (14000, 14000)


def test_a_file_with_no_image_header_is_one_line(tmp_path: Path) -> None:
    (tmp_path / "fake.png").write_bytes(b"not a png at all")
    with pytest.raises(features.FeatureError, match=r"fake\.png.*--image-list"):
        features.check_shared_sizes(tmp_path, ["fake.png"], "single")


def test_descriptor_failure_says_what_to_do(tmp_path: Path, fill_rule_model: object) -> None:
    images = copy_images(tmp_path / "images", {"0292.jpg": "lund/images/01.jpg"})
    (images / "._0292.jpg").write_bytes(b"\x00\x05\x16\x07" + bytes(200))  # a macOS sidecar
    with pytest.raises(UserError) as caught:
        megaloc_descriptors(
            {"preset": "megaloc-max224", "conf": {"device": "cpu"}},
            images,
            ["._0292.jpg", "0292.jpg"],
            tmp_path / "feats.h5",
            model=fill_rule_model,
        )
    msg = str(caught.value)
    assert "could not describe 1 image(s)" in msg and "._0292.jpg" in msg
    assert "--image-list" in msg and "remove" in msg
