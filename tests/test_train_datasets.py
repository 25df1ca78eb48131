"""Training datasets and samplers on tiny data built from the bundled photos."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from megaloc_sfm.train import toydata
from megaloc_sfm.train.datasets import DatasetError, build_sources, parse_dataset_arg
from megaloc_sfm.train.datasets.base import crop_panorama


@pytest.fixture(scope="module")
def photos(data_dir: Path) -> list[np.ndarray]:
    paths = sorted((data_dir / "lund" / "images").glob("*.jpg"))[:8]
    paths += sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:4]
    return toydata.load_photos(paths)


def _draw(source, places: int, per_place: int, seed: int = 0):
    return source.sample(np.random.default_rng(seed), places, per_place)


def _check_batch(groups, places: int, per_place: int) -> None:
    assert len(groups) == places
    assert all(len(g) == per_place for g in groups)
    flat = [r for g in groups for r in g]
    assert len(set(flat)) == len(flat), "an image appears twice in one sub-batch"
    assert all(r.path.is_file() for r in flat)


def test_folders(tmp_path, photos):
    root = toydata.make_folders(tmp_path / "f", photos[:6])
    (tmp_path / "f" / "small").mkdir()
    toydata.write(tmp_path / "f" / "small" / "a.jpg", photos[0][:32, :32])  # 1 image: not a place
    (src,) = build_sources({"type": "folders", "root": str(root)})
    assert src.num_places == 6
    groups = _draw(src, 4, 4)
    _check_batch(groups, 4, 4)
    assert all(len({r.path.parent for r in g}) == 1 for g in groups)
    assert len({g[0].path.parent for g in groups}) == 4
    assert [r.path for g in groups for r in g] == [r.path for g in _draw(src, 4, 4) for r in g]
    assert [r.path for g in groups for r in g] != [r.path for g in _draw(src, 4, 4, 1) for r in g]
    with pytest.raises(DatasetError, match="places"):
        _draw(src, 7, 4)
    with pytest.raises(DatasetError, match="not found"):
        build_sources({"type": "folders", "root": str(tmp_path / "missing")})
    with pytest.raises(DatasetError, match="type"):
        build_sources({"type": "nope", "root": str(root)})
    assert parse_dataset_arg("folders:/x/y") == {"type": "folders", "root": "/x/y"}


def test_gsv_cities(tmp_path, photos):
    root = toydata.make_gsv_cities(tmp_path / "gsv", photos[:8])
    (src,) = build_sources({"type": "gsv_cities", "root": str(root)})
    assert src.num_places == 6  # 2 cities x 4 places, place 0 of each has 3 images only
    groups = _draw(src, 6, 4)
    _check_batch(groups, 6, 4)
    for g in groups:  # one place: same city and place id in the file name
        assert len({tuple(r.path.name.split("_")[:2]) for r in g}) == 1
    (one,) = build_sources({"type": "gsv_cities", "root": str(root), "cities": ["Lund"]})
    assert one.num_places == 3


def test_gsv_cities_sub_batches_keep_to_one_city(tmp_path, photos, caplog):
    """As GSV-Cities' loader shuffles places only within a city, a sub-batch is one city's
    (both cities come up); ``same_city: false`` mixes them; a sub-batch larger than every
    city mixes them with one warning."""
    root = toydata.make_gsv_cities(tmp_path / "gsv", photos[:8])

    def cities(src, seed, places=3):
        groups = src.sample(np.random.default_rng(seed), places, 2)
        _check_batch(groups, places, 2)
        return {r.path.parent.name for g in groups for r in g}

    (src,) = build_sources({"type": "gsv_cities", "root": str(root)})
    drawn = [cities(src, seed) for seed in range(40)]
    assert all(len(c) == 1 for c in drawn)
    assert {c.pop() for c in drawn} == {"Lund", "Paris"}
    (mixed,) = build_sources({"type": "gsv_cities", "root": str(root), "same_city": False})
    assert any(len(cities(mixed, seed)) == 2 for seed in range(40))
    with caplog.at_level("WARNING"):
        assert [len(cities(src, seed, places=5)) for seed in range(3)] == [2, 2, 2]
    assert caplog.text.count("sub-batches mix cities") == 1
    with pytest.raises(DatasetError, match="same_city must be true or false"):
        build_sources({"type": "gsv_cities", "root": str(root), "same_city": "yes"})


def test_sf_xl_frontal_lateral(tmp_path, photos):
    from megaloc_sfm.train.datasets.sf_xl import angle_diff, bearing, parse_name

    root = toydata.make_sf_xl(tmp_path / "sfxl", photos)
    frontal, lateral = build_sources({"type": "sf_xl", "root": str(root)})
    assert (frontal.name, lateral.name) == ("sf_xl_frontal", "sf_xl_lateral")
    assert frontal.num_places == lateral.num_places == 6
    for src, want in ((frontal, 0.0), (lateral, 90.0)):
        groups = _draw(src, 3, 4)
        _check_batch(groups, 3, 4)
        for g in groups:
            xy = np.array([parse_name(r.path.name)[:2] for r in g])
            cells = {(int(e // 15), int(n // 15)) for e, n in xy}
            assert len(cells) == 1
            # the street runs east-west: frontal crops look along it, lateral ones across it
            # rays to the focal point: their mean direction is along / across the street
            h = np.radians([r.heading for r in g])
            mean = np.degrees(np.arctan2(np.sin(h).mean(), np.cos(h).mean()))
            axis_angle = min(angle_diff(mean, 90.0), angle_diff(mean, 270.0))
            assert abs(axis_angle - want) < 15, (src.name, np.degrees(h))
        image = src.load(groups[0][0])  # a crop of the 256 px wide panorama
        assert image.shape == (64, round(256 / 6.5), 3)
    assert bearing(np.array([[0.0, 0.0]]), np.array([1.0, 0.0]))[0] == pytest.approx(90.0)


def test_crop_panorama_heading():
    pano = np.zeros((10, 360, 3), np.uint8)
    pano[:, 90] = 255  # a bright column at 90 deg east of north, north at the left edge
    crop = crop_panorama(pano, heading=90.0, pano_north=0.0, fov=60.0)
    assert crop.shape == (10, 60, 3)
    assert crop[0, 30, 0] == 255 and crop[0, :25, 0].max() == 0
    wrapped = crop_panorama(pano, heading=0.0, pano_north=0.0, fov=60.0)  # across the seam
    assert wrapped.shape == (10, 60, 3)


def test_msls_places_and_hard_batches(tmp_path, photos):
    import h5py

    from megaloc_sfm.train.sampler import hard_place_batch

    root = toydata.make_msls(tmp_path / "msls", photos[:8])
    (src,) = build_sources({"type": "msls", "root": str(root)})
    assert src.num_places == 8
    groups = _draw(src, 5, 4)
    _check_batch(groups, 5, 4)
    for g in groups:  # one place: one photo index, both sequences
        assert len({r.path.stem.split("_")[0] for r in g}) == 1
    # descriptors: photo i of place i gets descriptor e_i, places 0..3 share one direction
    names = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.jpg"))
    d = np.zeros((len(names), 16), np.float32)
    for r, n in enumerate(names):
        i = int(Path(n).stem[1:3])
        d[r, 0 if i < 4 else i] = 1.0
    h5 = tmp_path / "desc.h5"
    with h5py.File(h5, "w") as f:
        for n, v in zip(names, d, strict=True):
            f.create_group(n).create_dataset("global_descriptor", data=v)
    spec = {"type": "msls", "root": str(root), "descriptors": str(h5), "hard_pool": 1}
    (hard,) = build_sources(spec)
    started = 0
    for seed in range(8):
        groups = _draw(hard, 4, 4, seed)
        ids = [int(g[0].path.stem[1:3]) for g in groups]
        if ids[0] < 4:  # started from a look-alike place: the four look-alikes come together
            assert set(ids) == {0, 1, 2, 3}
            started += 1
    assert started
    pos = np.array([[0.0, 0], [10, 0], [500, 0], [1000, 0]])
    desc = np.eye(4)
    idx = hard_place_batch(np.random.default_rng(0), desc, pos, 3, min_distance=100)
    assert len(set(idx)) == 3 and not {0, 1} <= set(idx)


def _pairwise_overlap(rec_dir: Path, names: list[str]) -> np.ndarray:
    import pycolmap

    rec = pycolmap.Reconstruction(str(rec_dir))
    by_name = {im.name: im for im in rec.images.values()}
    sets = [{p.point3D_id for p in by_name[n].get_observation_points2D()} for n in names]
    return np.array([[len(a & b) / max(len(a), len(b)) for b in sets] for a in sets])


def test_colmap_quadruplets_overlap(tmp_path, photos):
    images, sparse = toydata.make_colmap(tmp_path / "cm", photos)
    (src,) = build_sources({"type": "colmap", "root": str(images), "reconstructions": str(sparse)})
    assert src.num_places == 2  # each model is one connected cluster
    for seed in range(4):
        groups = _draw(src, 4, 4, seed)
        _check_batch(groups, 4, 4)
        for g in groups:
            model = g[0].path.parent.name
            assert {r.path.parent.name for r in g} == {model}
            names = [f"{model}/{r.path.name}" for r in g]
            ov = _pairwise_overlap(sparse / model[1:], names)
            assert ov.min() >= 0.01, ov  # every pair shares >= 1% of its points
        # quadruplets from one model never overlap each other
        for a in range(4):
            for b in range(a + 1, 4):
                ma, mb = groups[a][0].path.parent.name, groups[b][0].path.parent.name
                if ma == mb:
                    na = [f"{ma}/{r.path.name}" for r in groups[a]]
                    nb = [f"{mb}/{r.path.name}" for r in groups[b]]
                    ov = _pairwise_overlap(sparse / ma[1:], na + nb)
                    assert ov[:4, 4:].max() < 0.01
    with pytest.raises(DatasetError, match="non-overlapping"):
        _draw(src, 7, 4)
    # the quick form finds sparse/ next to images/
    (quick,) = build_sources(parse_dataset_arg(f"colmap:{images}"))
    assert quick.num_places == 2


def test_posed_quadruplets(tmp_path, photos):
    from megaloc_sfm.train.datasets.posed import quat_to_rot, read_poses_txt

    root = toydata.make_posed(tmp_path / "posed", photos[:8])
    (src,) = build_sources({"type": "posed", "root": str(root)})
    assert src.num_places == 2
    paths, centres, dirs = read_poses_txt(root / "scene0")
    where = {p: i for i, p in enumerate(paths)}
    groups = _draw(src, 6, 4)
    _check_batch(groups, 6, 4)
    for g in groups:
        if g[0].path.parent.parent.name != "scene0":
            continue
        idx = [where[r.path] for r in g]
        c, v = centres[idx], dirs[idx]
        assert np.linalg.norm(c[:, None] - c[None], axis=-1).max() <= 10
        assert np.degrees(np.arccos(np.clip(v @ v.T, -1, 1))).max() <= 30
        assert len({r.path.stem.split("_")[0] for r in g}) == 1
    R = quat_to_rot(toydata.rot_to_quat(quat_to_rot(np.array([0.9, 0.1, -0.3, 0.2]))))
    assert np.allclose(R @ R.T, np.eye(3))


@pytest.mark.parametrize("name", ["train.yaml", "train_colmap.yaml"])
def test_shipped_configs_are_valid(name):
    import importlib

    from megaloc_sfm.config import load_yaml, merge_conf
    from megaloc_sfm.train.loop import default_conf

    conf = merge_conf(default_conf, load_yaml(Path(__file__).parents[1] / "configs" / name))
    assert conf["train"]["images_per_place"] == 4 and conf["loss"]["beta"] == 50.0
    for i, spec in enumerate(conf["datasets"]):
        spec = dict(spec)
        module = importlib.import_module(f"megaloc_sfm.train.datasets.{spec.pop('type')}")
        merge_conf(module.default_conf, spec, f"datasets[{i}]")
    if name == "train.yaml":  # the paper's mixture: 5 datasets, 6 sub-batches of 32 x 4 at 224
        assert [d["type"] for d in conf["datasets"]] == [
            "sf_xl",
            "gsv_cities",
            "msls",
            "colmap",
            "posed",
        ]
        assert conf["train"]["places_per_batch"] == 32 and conf["train"]["image_size"] == 224
        assert conf["train"]["iterations"] == 40000


def test_cli_overrides_merge_into_config(tmp_path):
    from megaloc_sfm.cli.train import build_parser, conf_from_args
    from megaloc_sfm.config import ConfigError

    cfg = Path(__file__).parents[1] / "configs" / "train_colmap.yaml"
    args = build_parser().parse_args(
        [
            "--config",
            str(cfg),
            "--output",
            str(tmp_path),
            "--iterations",
            "7",
            "datasets.0.root=/maps/x",
            "train.lr=2e-5",
            "--device",
            "cpu",
        ]
    )
    conf = conf_from_args(args)
    assert conf["datasets"][0]["root"] == "/maps/x"
    assert conf["datasets"][0]["reconstructions"] == "/maps/sparse"
    assert conf["train"]["iterations"] == 7 and conf["device"] == "cpu"
    assert conf["train"]["places_per_batch"] == 16  # untouched config values stay
    args = build_parser().parse_args(["--output", str(tmp_path), "datasets.3.root=/x"])
    with pytest.raises(ConfigError):
        conf_from_args(args)
    args = build_parser().parse_args(
        ["--output", str(tmp_path), "--dataset", "folders:/p", "--places-per-batch", "3"]
    )
    conf = conf_from_args(args)
    assert conf["datasets"] == [{"type": "folders", "root": "/p"}]
    assert conf["train"] == {"places_per_batch": 3}


def test_sub_batches_reproducible_and_loaded_by_workers(tmp_path, photos):
    import torch

    from megaloc_sfm.train.data import SubBatches, loader

    root = toydata.make_folders(tmp_path / "f", photos[:6])
    (src,) = build_sources({"type": "folders", "root": str(root)})
    data = SubBatches(src, 0, places=3, per_place=4, size=40, seed=5, rank=0, iterations=4)
    a, b = data[2], data[2]
    assert a.shape == (12, 3, 40, 40) and a.dtype == torch.uint8
    assert torch.equal(a, b)  # a pure function of (seed, iteration, source, rank)
    assert not torch.equal(a, data[3])
    other_rank = SubBatches(src, 0, 3, 4, 40, seed=5, rank=1, iterations=4)
    assert not torch.equal(a, other_rank[2])
    # resuming at iteration 2 with worker processes gives the same images
    got = list(loader(data, start=2, workers=2))
    assert len(got) == 2 and torch.equal(got[0], a) and torch.equal(got[1], data[3])


def test_sf_xl_cropped_views_filtered_by_heading(tmp_path, photos):
    from megaloc_sfm.train.datasets.sf_xl import (
        angle_diff,
        bearing,
        build_classes,
        default_conf,
        parse_name,
        principal_axis,
    )

    root = toydata.make_sf_xl(tmp_path / "sfxl", photos, per_cell=12)
    paths = sorted((root / "panoramas").glob("*.jpg"))
    loose = dict(default_conf, panoramas=False, heading_tolerance=180.0, min_images=1)
    everything, _ = build_classes(paths, loose, "lateral")
    assert sum(len(v) for v in everything.values()) == len(paths)
    strict = dict(loose, heading_tolerance=30.0)
    kept, groups = build_classes(paths, strict, "lateral")
    n_kept = sum(len(v) for v in kept.values())
    assert 0 < n_kept < len(paths)
    for cid, refs in kept.items():
        assert all(r.heading is None for r in refs)  # whole images, no panorama crop
        assert cid in {c for g in groups for c in g}
        cell = [parse_name(r.path.name) for r in everything[cid]]
        xy = np.array([c[:2] for c in cell])
        axis = principal_axis(xy)
        focal = xy.mean(0) + 10.0 * np.array([-axis[1], axis[0]])
        for r in refs:
            e, n, heading = parse_name(r.path.name)
            assert angle_diff(heading, bearing(np.array([[e, n]]), focal)[0]) <= 30.0


def test_posed_scannet_layout(tmp_path, photos):
    scene = tmp_path / "scans" / "scene0007_00"
    second = tmp_path / "scans" / "scene0007_01"  # a rescan of the same room
    for d in (scene, second):
        (d / "pose").mkdir(parents=True)
    for i in range(6):
        toydata.write(scene / "color" / f"{i}.jpg", photos[i % len(photos)][:40, :40])
        pose = np.eye(4)
        pose[:3, 3] = [0.5 * i, 0, 0] if i < 5 else [float("inf")] * 3  # frame 5: invalid
        np.savetxt(scene / "pose" / f"{i}.txt", pose)
    for i in range(4):
        toydata.write(second / "color" / f"{i}.jpg", photos[0][:40, :40])
        np.savetxt(second / "pose" / f"{i}.txt", np.eye(4))
    (src,) = build_sources({"type": "posed", "root": str(tmp_path / "scans")})
    assert [len(g.refs) for g in src.graphs] == [5, 4]
    assert {g.key for g in src.graphs} == {"scene0007"}
    groups = _draw(src, 1, 4)
    _check_batch(groups, 1, 4)
    with pytest.raises(DatasetError):  # rescans of one room never share a sub-batch
        _draw(src, 2, 4)


def test_a_clique_of_exactly_per_place_images_can_be_drawn(tmp_path):
    """4 images that all overlap: each has 3 neighbours, which is all a clique of 4 needs."""
    from megaloc_sfm.train.datasets.base import ImageRef
    from megaloc_sfm.train.sampler import CovisGraph, sample_cliques

    refs = [ImageRef(tmp_path / f"{i}.jpg") for i in range(4)]
    clique = CovisGraph(refs, [{j for j in range(4) if j != i} for i in range(4)], "room")
    assert clique.can_hold(4)
    assert not clique.can_hold(5)  # only 4 images
    path = CovisGraph(refs, [{1}, {0, 2}, {1, 3}, {2}], "corridor")  # a chain: degree <= 2
    assert path.can_hold(3) and not path.can_hold(4)
    (group,) = sample_cliques(np.random.default_rng(0), [path, clique], 1, 4)
    assert sorted(r.path.name for r in group) == ["0.jpg", "1.jpg", "2.jpg", "3.jpg"]
    with pytest.raises(DatasetError, match="could only draw 0 non-overlapping groups of 4"):
        sample_cliques(np.random.default_rng(0), [path], 1, 4)
