"""MSLS splits and panoramas, SF-XL raw panoramas vs processed crops, and SF-XL names without
a heading, on tiny images in the real public layouts (mapillary_sls and SF-XL)."""

from __future__ import annotations

import csv
import logging
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from megaloc_sfm.train.datasets import DatasetError, build_sources

POST_HEADER = ["", "key", "easting", "northing", "unique_cluster", "control_panel", "night"]
POST_HEADER += ["view_direction"]
RAW_HEADER = ["", "key", "lon", "lat", "ca", "captured_at", "pano"]
SEQ_HEADER = ["", "key", "sequence_key", "frame_number"]


def tiny_image(path: Path, height: int, width: int, seed: int = 0) -> Path:
    """A random RGB image of a few pixels."""
    path.parent.mkdir(parents=True, exist_ok=True)
    pixels = np.random.default_rng(seed).integers(0, 255, (height, width, 3), dtype=np.uint8)
    Image.fromarray(pixels).save(path)
    return path


def _write_csv(path: Path, header: list[str], rows: list[list]) -> None:
    with path.open("w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(header)
        writer.writerows(rows)


def msls_city(
    root: Path, city: str, places: int = 3, panos: bool = False, pano_column: bool = True
) -> Path:
    """One MSLS city, ``train_val/{city}/{database,query}``, with the release's csv headers.

    Per place and sub-folder: 2 sequences of 2 frames within a few metres (places 300 m
    apart); with ``panos`` the second frame of each sequence is a 2:1 panorama (pano=True).
    """
    rng = np.random.default_rng(len(city))
    for sub in ("database", "query"):
        d = root / "train_val" / city / sub
        post, raw, seq = [], [], []
        for p in range(places):
            for s in range(2):
                for f in range(2):
                    n, key = len(post), f"{city}_{sub[0]}{p}{s}{f}"
                    pano = panos and f == 1
                    tiny_image(d / "images" / f"{key}.jpg", 4, 8 if pano else 4, seed=n)
                    e, no = 500000 + 300.0 * p + rng.uniform(-3, 3), 4e6 + rng.uniform(-3, 3)
                    post.append([n, key, e, no, p, False, False, "Forward"])
                    raw.append([n, key, -0.1, 51.5, rng.uniform(0, 20), 1.5e12, pano])
                    seq.append([n, key, f"{city}{sub}{p}_{s}", f])
        _write_csv(d / "postprocessed.csv", POST_HEADER, post)
        _write_csv(d / "seq_info.csv", SEQ_HEADER, seq)
        header = RAW_HEADER if pano_column else RAW_HEADER[:-1]
        _write_csv(d / "raw.csv", header, [r[: len(header)] for r in raw])
    return root


def _cities(source) -> set[str]:
    return {ref.path.parts[-4] for _, members in source.places for ref, _ in members}


def _keys(source) -> set[str]:
    return {ref.path.stem for _, members in source.places for ref, _ in members}


def test_msls_default_leaves_out_the_val_cities(tmp_path, caplog):
    for city in ("london", "cph", "sf"):
        msls_city(tmp_path / "msls", city)
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.train.datasets.msls"):
        (src,) = build_sources({"type": "msls", "root": str(tmp_path / "msls")})
    assert _cities(src) == {"london"}
    assert src.num_places == 3
    assert any("cph, sf" in r.getMessage() for r in caplog.records)


def test_msls_val_city_listed_explicitly_is_used_with_a_warning(tmp_path, caplog):
    for city in ("london", "cph", "sf"):
        msls_city(tmp_path / "msls", city)
    spec = {"type": "msls", "root": str(tmp_path / "msls"), "cities": ["london", "sf"]}
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.train.datasets.msls"):
        (src,) = build_sources(spec)
    assert _cities(src) == {"london", "sf"}
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert any("sf" in m and "validation" in m for m in warned)


def test_msls_only_val_cities_is_a_one_line_error(tmp_path):
    msls_city(tmp_path / "msls", "cph")
    with pytest.raises(DatasetError, match="validation cities cph") as caught:
        build_sources({"type": "msls", "root": str(tmp_path / "msls")})
    assert "\n" not in str(caught.value)
    (src,) = build_sources({"type": "msls", "root": str(tmp_path / "msls"), "cities": ["cph"]})
    assert _cities(src) == {"cph"}


def test_msls_panoramas_left_out_by_default(tmp_path, caplog):
    root = msls_city(tmp_path / "msls", "london", panos=True)
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.train.datasets.msls"):
        (src,) = build_sources({"type": "msls", "root": str(root)})
    keys = _keys(src)
    assert keys and all(k.endswith("0") for k in keys)  # frame 1 (the panoramas) is out
    assert any("left out 12 panoramas" in r.getMessage() for r in caplog.records)
    spec = {"type": "msls", "root": str(root), "exclude_panoramas": False}
    (with_panos,) = build_sources(spec)
    assert any(k.endswith("1") for k in _keys(with_panos))
    assert len(_keys(with_panos)) == 2 * len(keys)


def test_msls_raw_csv_without_pano_column_keeps_every_image(tmp_path):
    root = msls_city(tmp_path / "msls", "london", pano_column=False)
    from megaloc_sfm.train.datasets.msls import read_city

    (src,) = build_sources({"type": "msls", "root": str(root)})
    assert len(_keys(src)) == 3 * 2 * 2 * 2
    images = read_city(root / "train_val" / "london")
    assert all(im["ca"] is not None and not im["pano"] for im in images)  # ca still read


def test_msls_bad_pano_value_names_the_file(tmp_path):
    root = msls_city(tmp_path / "msls", "london")
    raw = root / "train_val" / "london" / "query" / "raw.csv"
    raw.write_text(raw.read_text().replace(",False\n", ",maybe\n", 1))
    with pytest.raises(DatasetError, match="pano must be True or False") as caught:
        build_sources({"type": "msls", "root": str(root)})
    assert str(raw) in str(caught.value)


def sf_xl_name(east: float, north: float, heading: str, pano: str, tile: str = "") -> str:
    """An SF-XL file name (field 9 is the heading; raw panoramas have no tile, field 8)."""
    fields = [f"{east:09.2f}", f"{north:010.2f}", "10", "S", "37.70000", "-122.40000", pano]
    return "@" + "@".join([*fields, tile, heading, "", "", "", "201901", "", ".jpg"])


def sf_xl_folder(root: Path, height: int, width: int, tile: str = "") -> Path:
    """6 cells of 5 images along a street, every cell in one group; ``height x width`` images
    (8 x 52: raw panoramas scaled down from 512 x 3328; 8 x 8: processed crops)."""
    rng = np.random.default_rng(0)
    for c in range(6):
        for j in range(5):
            east, north = 549990 + 45 * c + rng.uniform(1, 14), 4179990 + rng.uniform(6, 9)
            name = sf_xl_name(east, north, f"{int(rng.uniform(0, 360)):03d}", f"p{c}x{j}", tile)
            tiny_image(root / "37.70" / name, height, width, seed=10 * c + j)
    return root


def test_sf_xl_raw_panoramas_are_cropped(tmp_path):
    root = sf_xl_folder(tmp_path / "sf_xl" / "raw" / "train" / "panoramas", 8, 52)
    frontal, lateral = build_sources({"type": "sf_xl", "root": str(root)})
    assert frontal.num_places == lateral.num_places == 6
    groups = frontal.sample(np.random.default_rng(0), 2, 4)
    assert frontal.load(groups[0][0]).shape == (8, 8, 3)  # 52 / 6.5 columns, full height


def test_sf_xl_processed_crops_as_panoramas_refused_at_build(tmp_path):
    root = sf_xl_folder(tmp_path / "sf_xl" / "processed" / "train", 8, 8, tile="00")
    with pytest.raises(DatasetError) as caught:
        build_sources({"type": "sf_xl", "root": str(root)})
    message = str(caught.value)
    assert "\n" not in message and "not a 360 panorama" in message and "8x8" in message
    assert str(root) in message and ".jpg" in message
    assert "panoramas: false" in message and "raw/train/panoramas" in message
    spec = {"type": "sf_xl", "root": str(root), "panoramas": False, "heading_tolerance": 180}
    frontal, _ = build_sources(spec)  # cropped views: the heading filter, images used whole
    group = frontal.sample(np.random.default_rng(0), 2, 4)[0]
    assert all(r.heading is None for r in group) and frontal.load(group[0]).shape == (8, 8, 3)


def test_sf_xl_crop_among_panoramas_stops_loading_in_one_line(tmp_path):
    from megaloc_sfm.train.data import SubBatches

    root = sf_xl_folder(tmp_path / "panoramas", 8, 52)
    frontal, _ = build_sources({"type": "sf_xl", "root": str(root)})
    data = SubBatches(frontal, 0, places=2, per_place=4, size=16, iterations=1)
    bad = data.draw(0)[1][2].path
    tiny_image(bad, 8, 8)  # replaced by a crop after the start-up check
    fetched = data.fetch(0)
    assert fetched.images is None and fetched.error is not None
    assert "\n" not in fetched.error and str(bad) in fetched.error
    assert "not a 360 panorama" in fetched.error


def test_sf_xl_name_without_heading_skipped_with_one_warning(tmp_path, caplog):
    root = sf_xl_folder(tmp_path / "panoramas", 8, 52)
    queries = [
        "@0543030.55@4178105.45@10@S@37.77@-122.42@31760538811@@@@@@20161226@@.jpg",
        "@0543031.55@4178105.45@10@S@37.77@-122.42@31760538812@@@@@@20161226@@.jpg",
        "@@4178105.45@10@S@37.77@-122.42@x@@090@@@@20161226@@.jpg",  # no east
    ]
    for name in queries:
        tiny_image(root / "queries" / name, 8, 52)
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm.train.datasets.sf_xl"):
        frontal, lateral = build_sources({"type": "sf_xl", "root": str(root)})
    assert frontal.num_places == lateral.num_places == 6
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and "skipped 3 image(s)" in warned[0]
    assert "queries/" + sorted(queries)[0] in warned[0]


def test_sf_xl_only_names_without_heading_is_a_one_line_error(tmp_path):
    name = "@0543030.55@4178105.45@10@S@37.77@-122.42@31760538811@@@@@@20161226@@.jpg"
    tiny_image(tmp_path / "queries" / name, 8, 52)
    with pytest.raises(DatasetError) as caught:
        build_sources({"type": "sf_xl", "root": str(tmp_path / "queries")})
    message = str(caught.value)
    assert "\n" not in message and str(tmp_path / "queries") in message and name in message


def test_train_yaml_sf_xl_reads_raw_panoramas():
    from megaloc_sfm.config import load_yaml

    conf = load_yaml(Path(__file__).parents[1] / "configs" / "train.yaml")
    (sf_xl,) = [d for d in conf["datasets"] if d["type"] == "sf_xl"]
    assert sf_xl["root"].endswith("sf_xl/raw/train/panoramas") and sf_xl["panoramas"] is True
    (msls,) = [d for d in conf["datasets"] if d["type"] == "msls"]
    assert msls.get("cities") is None and msls.get("exclude_panoramas", True) is True
