"""How image files are read: EXIF orientation against hloc and COLMAP, huge images, and
validation reading photos as megaloc-eval does (bundled photos throughout)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from PIL import Image

from megaloc_sfm.io.images import ImageReadError, read_image

PHOTO = "sacre_coeur/02928139_3448003521.jpg"  # 780x1063, no orientation tag
README = Path(__file__).resolve().parents[1] / "README.md"


@pytest.fixture()
def rotated(tmp_path: Path, data_dir: Path) -> Path:
    """A real photo stored landscape with EXIF orientation 6 (shown turned a quarter)."""
    photo = np.asarray(Image.open(data_dir / PHOTO))[:300, :400]
    exif = Image.Exif()
    exif[0x0112] = 6
    path = tmp_path / "rotated.jpg"
    Image.fromarray(photo).save(path, exif=exif.tobytes(), quality=95)
    return path


def test_orientation_against_hloc_and_colmap(rotated: Path) -> None:
    """Upright by default (OpenCV IMREAD_COLOR), so image_size is the COLMAP camera's size
    swapped; exif_orientation=False reads the stored grid, as hloc (since #373) and COLMAP do."""
    import pycolmap

    upright = read_image(rotated)
    stored = read_image(rotated, exif_orientation=False)
    bitmap = pycolmap.Bitmap.read(str(rotated), True)
    assert (bitmap.width, bitmap.height) == (400, 300)  # COLMAP ignores the tag
    assert stored.shape[:2] == (bitmap.height, bitmap.width)
    assert upright.shape[:2] == (bitmap.width, bitmap.height)
    hloc = cv2.imread(str(rotated), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)[..., ::-1]
    viewer = cv2.imread(str(rotated), cv2.IMREAD_COLOR)[..., ::-1]
    assert np.abs(stored.astype(int) - hloc).mean() < 1.0
    assert np.abs(upright.astype(int) - viewer).mean() < 1.0


def test_readme_says_who_ignores_the_orientation() -> None:
    text = " ".join(README.read_text(encoding="utf-8").split())
    assert "the EXIF orientation is applied, as hloc does" not in text
    assert "#373" in text and "preprocessing.exif_orientation" in text
    import megaloc_sfm.io.images as images

    doc = " ".join((images.__doc__ or "").split())
    assert "as hloc" not in doc and "#373" in doc


@pytest.fixture(scope="module")
def huge_png(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """14000 x 14000 = 196 Mpx, above Pillow's decompression-bomb limit (cheap: all zeros)."""
    path = tmp_path_factory.mktemp("huge") / "huge.png"
    Image.new("L", (14000, 14000)).save(path)
    return path


def test_header_readers_take_a_huge_image(huge_png: Path) -> None:
    """EXIF and size are read from the header of a 196 Mpx file, not refused as a bomb."""
    from megaloc_sfm.colmap.queries import ListedCamera, QueryListError, check_listed_sizes
    from megaloc_sfm.io.exif import read_focal_px, read_gps

    assert read_gps(huge_png) is None and read_focal_px(huge_png) is None
    right = {huge_png.name: ListedCamera("SIMPLE_PINHOLE", 14000, 14000, [1e4, 7e3, 7e3])}
    check_listed_sizes(huge_png.parent, right, huge_png.parent / "list.txt")
    wrong = {huge_png.name: ListedCamera("SIMPLE_PINHOLE", 7000, 7000, [1e4, 3.5e3, 3.5e3])}
    with pytest.raises(QueryListError, match=r"huge\.png \(7000x7000 listed, 14000x14000 image"):
        check_listed_sizes(huge_png.parent, wrong, huge_png.parent / "list.txt")


def test_a_huge_image_is_refused_by_name_before_decoding(huge_png: Path) -> None:
    """196 Mpx > MAX_PIXELS: an ImageReadError naming the file, so extraction reports and
    skips it like a corrupt file, instead of OpenCV decoding it into gigabytes."""
    from megaloc_sfm.extract import ImageDataset, get_conf
    from megaloc_sfm.io.images import MAX_PIXELS

    assert 14000 * 14000 > MAX_PIXELS >= 10000 * 10000
    with pytest.raises(ImageReadError, match=re.escape(str(huge_png)) + r".*MAX_PIXELS"):
        read_image(huge_png)
    _, tensor, _, error = ImageDataset(huge_png.parent, [huge_png.name], get_conf(None))[0]
    assert tensor is None and "huge.png" in error and "Mpx" in error


def test_the_pixel_limit_can_be_raised_or_lifted(tmp_path: Path, monkeypatch) -> None:
    """As Pillow's: hloc's advice (Image.MAX_IMAGE_PIXELS = None) lifts it; from the command
    line, $MEGALOC_SFM_MAX_PIXELS sets it (0: no limit)."""
    from PIL import Image

    path = tmp_path / "p.png"
    Image.new("RGB", (100, 80)).save(path)
    monkeypatch.delenv("MEGALOC_SFM_MAX_PIXELS", raising=False)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 3000)  # Pillow refuses above 6000
    with pytest.raises(ImageReadError, match=r"MEGALOC_SFM_MAX_PIXELS=N"):
        read_image(path)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", None)
    assert read_image(path).shape == (80, 100, 3)
    monkeypatch.setenv("MEGALOC_SFM_MAX_PIXELS", "5000")
    with pytest.raises(ImageReadError, match=r"100x80 = 0\.008 Mpx, more than the 0\.005 Mpx"):
        read_image(path)
    monkeypatch.setenv("MEGALOC_SFM_MAX_PIXELS", "0")
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 3000)
    assert read_image(path).shape == (80, 100, 3)


class _Recorder(torch.nn.Module):
    """Records the network input it is given; returns one constant unit descriptor each."""

    def __init__(self) -> None:
        super().__init__()
        self.inputs: list[torch.Tensor] = []

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        self.inputs.append(x.detach().clone())
        return torch.nn.functional.normalize(torch.ones(len(x), 8), dim=1)


def test_validation_input_is_megaloc_evals(tmp_path: Path, data_dir: Path, rotated: Path) -> None:
    """val.image_size N reads and preprocesses as megaloc-eval --conf megaloc-N does."""
    from megaloc_sfm.eval_cache import extract_conf
    from megaloc_sfm.extract import ImageDataset
    from megaloc_sfm.train.validate import describe

    shutil.copy(data_dir / PHOTO, tmp_path / "photo.jpg")
    names = ["photo.jpg", "rotated.jpg"]
    for size, preset in ((322, "megaloc"), (224, "megaloc-224")):
        model = _Recorder()
        describe(model, [tmp_path / n for n in names], size, 8, torch.device("cpu"))
        conf = extract_conf({"extract": preset, "extract_overrides": {}})
        evals = torch.stack([ImageDataset(tmp_path, names, conf)[i][1] for i in range(2)])
        assert len(model.inputs) == 1 and model.inputs[0].dtype == torch.float32
        assert torch.equal(model.inputs[0], evals), size


def _validation_and_eval(
    root: Path, ground_truth: str | None, tmp_path: Path, model: torch.nn.Module
) -> tuple[dict, dict]:
    """Training's validation on ``root`` (ref/ and query/, 168 px) and megaloc-eval's there:
    ``(validation recalls, megaloc-eval result)``."""
    from megaloc_sfm.evaluate import evaluate
    from megaloc_sfm.train.options import normalise
    from megaloc_sfm.train.validate import ValidationSet

    val = {"root": str(root), "image_size": 168}
    if ground_truth is not None:
        val["ground_truth"] = ground_truth
    recalls = ValidationSet(normalise({"val": val})["val"]).evaluate(model, torch.device("cpu"))
    ev = evaluate(
        {"extract": "megaloc-168", "extract_overrides": {"device": "cpu", "num_workers": 0}},
        root / "ref",
        root / "query",
        ground_truth=root / (ground_truth or "ground_truth.txt"),
        cache_dir=tmp_path / "cache",
        model=model,
    )
    return recalls, ev


def test_validation_recall_is_megaloc_evals(
    tmp_path: Path, data_dir: Path, fill_rule_model
) -> None:
    """The recall validation reports on val.root is the one megaloc-eval reports there."""
    corridor = data_dir / "corridor"
    root = tmp_path / "val"
    (root / "ref").mkdir(parents=True)
    (root / "query").mkdir()
    for i in range(0, 48, 2):
        shutil.copy(corridor / "ref" / f"{i:07d}.jpg", root / "ref")
        shutil.copy(corridor / "query" / f"{i + 1:07d}.jpg", root / "query")
    shutil.copy(corridor / "ground_truth.txt", root)
    recalls, ev = _validation_and_eval(root, None, tmp_path, fill_rule_model)
    for n in (1, 5, 10):
        assert recalls[f"R@{n}"] == pytest.approx(ev["recall"][str(n)], abs=1e-3), n


def test_validation_leaves_a_query_out_of_its_own_ranking(
    tmp_path: Path, data_dir: Path, fill_rule_model
) -> None:
    """One folder as queries and database: each query would find itself first (R@1 0, or a
    trivial 100 when the ground truth lists it); megaloc-eval leaves it out, and so must
    validation, or best/ would be picked on a meaningless number."""
    root = tmp_path / "val"
    (root / "ref").mkdir(parents=True)
    frames = [f"{i:07d}.jpg" for i in range(0, 30, 2)]
    for f in frames:
        shutil.copy(data_dir / "corridor" / "query" / f, root / "ref")
    (root / "query").symlink_to(root / "ref")
    # neighbouring frames are positives, and each frame lists itself too
    lines = [" ".join(frames[max(0, i - 1) : i + 2]) for i in range(len(frames))]
    gt = "\n".join(f"{f} {g}" for f, g in zip(frames, lines, strict=True))
    (root / "gt.txt").write_text(gt + "\n")
    recalls, ev = _validation_and_eval(root, "gt.txt", tmp_path, fill_rule_model)
    assert 0 < ev["recall"]["1"] < 100
    for n in (1, 5, 10):
        assert recalls[f"R@{n}"] == pytest.approx(ev["recall"][str(n)], abs=1e-3), n
