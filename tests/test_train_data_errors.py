"""Training data that cannot give a sub-batch is refused up front, bad metadata names its file and
line, unreadable images are skipped, and loader-process errors come back as one line."""

from __future__ import annotations

import logging
from pathlib import Path

import numpy as np
import pytest

from megaloc_sfm.train import toydata
from megaloc_sfm.train.datasets import DatasetError, build_sources
from megaloc_sfm.train.datasets.base import ImageRef


@pytest.fixture(scope="module")
def photos(data_dir: Path) -> list[np.ndarray]:
    return toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:8])


def test_msls_places_smaller_than_images_per_place(tmp_path, photos):
    from megaloc_sfm.train.datasets.msls import MSLSSource, default_conf, spread_sequences

    refs = [ImageRef(tmp_path / f"{i}.jpg") for i in range(5)]
    big = [(r, f"seq{i % 2}") for i, r in enumerate(refs)]  # 5 images, 2 sequences
    small = big[:3]
    places = [(np.array([200.0 * i, 0.0]), big if i < 3 else small) for i in range(5)]
    src = MSLSSource(places, [0] * 5, dict(default_conf), tmp_path)
    src.check(3, 5)  # three places hold 5 images
    with pytest.raises(DatasetError, match=r"3 places with at least 5 images"):
        src.check(4, 5)  # counting places alone (5 >= 4) would let the run start
    for seed in range(10):  # only the places large enough are drawn; the draw ends
        groups = src.sample(np.random.default_rng(seed), 3, 5)
        assert [len(set(g)) for g in groups] == [5, 5, 5]
    with pytest.raises(DatasetError, match="has 3 images, 4 are needed"):
        spread_sequences(np.random.default_rng(0), small, 4)


def test_msls_check_before_training(tmp_path, photos):
    root = toydata.make_msls(tmp_path / "msls", photos)
    (src,) = build_sources({"type": "msls", "root": str(root)})
    src.check(8, 4)
    with pytest.raises(DatasetError, match=r"train\.images_per_place"):
        src.check(2, 5)  # every place has 4 images


def test_group_and_sf_xl_checks_count_places_with_enough_images(tmp_path, photos):
    root = toydata.make_folders(tmp_path / "f", photos[:4])  # 4 places of 5 images
    (src,) = build_sources({"type": "folders", "root": str(root)})
    src.check(4, 5)
    with pytest.raises(DatasetError, match="0 places with at least 6 images"):
        src.check(2, 6)
    frontal, _ = build_sources(
        {"type": "sf_xl", "root": str(toydata.make_sf_xl(tmp_path / "s", photos))}
    )
    frontal.check(2, 4)
    with pytest.raises(DatasetError, match="no group of cells holds 2 classes of 9 images"):
        frontal.check(2, 9)


def test_graph_source_refuses_an_impossible_batch_up_front(tmp_path, photos):
    root = toydata.make_posed(tmp_path / "posed", photos)
    (src,) = build_sources({"type": "posed", "root": str(root)})
    src.check(6, 4)
    with pytest.raises(DatasetError, match=r"dataset 'posed': could only draw \d+ non-overlapping"):
        src.check(20, 4)  # some scene can hold a quadruplet, but not 20 separate ones


def test_posed_bad_numbers_name_the_file_and_line(tmp_path, photos):
    scene = tmp_path / "posed" / "scene0"
    for i in range(4):
        toydata.write(scene / f"{i}.jpg", photos[i][:32, :32])
    good = "0.jpg 1 0 0 0 0 0 0"
    (scene / "poses.txt").write_text(f"# name qw qx qy qz tx ty tz\n{good}\n1.jpg 1 0 0 x 0 0 0\n")
    with pytest.raises(DatasetError) as caught:
        build_sources({"type": "posed", "root": str(tmp_path / "posed")})
    assert f"{scene / 'poses.txt'}:3: qw qx qy qz tx ty tz must be numbers" in str(caught.value)
    (scene / "poses.txt").write_text(f"{good}\n1.jpg 0 0 0 0 1 2 3\n")
    with pytest.raises(DatasetError, match=r"poses.txt:2: .*non-zero quaternion"):
        build_sources({"type": "posed", "root": str(tmp_path / "posed")})


def test_gsv_cities_bad_place_id_names_the_file_and_line(tmp_path, photos):
    root = toydata.make_gsv_cities(tmp_path / "gsv", photos)
    csv_path = root / "Dataframes" / "Lund.csv"
    lines = csv_path.read_text().splitlines()
    lines[2] = "x3" + lines[2][lines[2].index(",") :]
    csv_path.write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError) as caught:
        build_sources({"type": "gsv_cities", "root": str(root)})
    assert f"{csv_path}:3: place_id must be an integer, got 'x3'" in str(caught.value)


def _folders_with(tmp_path: Path, photos, corrupt: int | None) -> tuple[object, list[Path]]:
    """A folders source of 6 places; ``corrupt`` files (all when None) are not images."""
    root = toydata.make_folders(tmp_path / "f", photos[:6])
    files = sorted(root.rglob("*.jpg"))
    for path in files if corrupt is None else files[corrupt : corrupt + 1]:
        path.write_bytes(b"not an image")
    (src,) = build_sources({"type": "folders", "root": str(root)})
    return src, files


def test_unreadable_image_is_skipped_with_a_warning(tmp_path, photos, caplog):
    import torch

    from megaloc_sfm.train.data import SubBatches, loader

    src, files = _folders_with(tmp_path, photos, corrupt=7)
    bad = files[7]
    data = SubBatches(src, 0, places=3, per_place=4, size=40, seed=5, rank=0, iterations=30)
    it = next(i for i in range(30) if bad in {r.path for g in data.draw(i) for r in g})
    fetched = data.fetch(it)
    assert len(fetched.skipped) == 1 and str(bad) in fetched.skipped[0]
    assert fetched.error is None and fetched.images.shape == (12, 3, 40, 40)
    again = data.fetch(it)  # the redraw is reproducible
    assert torch.equal(again.images, fetched.images)
    fresh = SubBatches(src, 0, places=3, per_place=4, size=40, seed=5, rank=0, iterations=30)
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.train.data"):
        got = next(loader(fresh, it, 1))  # in a loader process, which finds the file itself
    assert torch.equal(got, fetched.images)
    assert [r.getMessage() for r in caplog.records if str(bad) in r.getMessage()]


def test_loader_process_errors_are_one_line(tmp_path, photos):
    from megaloc_sfm.train.data import SubBatches, loader

    src, files = _folders_with(tmp_path, photos, corrupt=None)
    data = SubBatches(src, 0, places=3, per_place=4, size=40, iterations=2)
    with pytest.raises(DatasetError) as caught:
        next(loader(data, 0, 1))
    message = str(caught.value)
    assert "\n" not in message and "Traceback" not in message
    assert "unreadable images" in message and "cannot read image" in message
    assert any(str(f) in message for f in files)
    too_many = SubBatches(src, 0, places=9, per_place=4, size=40, iterations=2)  # 6 places
    with pytest.raises(DatasetError) as caught:
        next(loader(too_many, 0, 1))
    assert "\n" not in str(caught.value) and "places" in str(caught.value)
