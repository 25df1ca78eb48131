"""Config checking of megaloc-sfm against pycolmap's own option objects (no images needed)."""

from __future__ import annotations

from pathlib import Path

import pycolmap
import pytest

from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import options, sfm
from megaloc_sfm.config import ConfigError, load_yaml, merge_conf

ROOT = Path(__file__).resolve().parents[1]


def test_nested_overrides_reach_pycolmap() -> None:
    opts = options.mapper_options(
        "incremental",
        2,
        {
            "mapper": {
                "init_min_num_inliers": 42,
                "image_selection_method": "max_visible_points_num",
            },
            "ba_refine_focal_length": False,
            "prior_position_loss_scale": 3,
        },
        seed=7,
    )
    assert opts.mapper.init_min_num_inliers == 42
    assert (
        opts.mapper.image_selection_method == pycolmap.ImageSelectionMethod.MAX_VISIBLE_POINTS_NUM
    )
    assert opts.ba_refine_focal_length is False
    assert opts.prior_position_loss_scale == 3.0
    assert opts.num_threads == 2 and opts.random_seed == 7
    ext = options.extraction_options(640, 1, {"sift": {"max_num_features": 1000}})
    assert ext.max_image_size == 640 and ext.sift.max_num_features == 1000


def test_unknown_pycolmap_option_is_named() -> None:
    with pytest.raises(ConfigError, match=r"colmap\.incremental\.mapper\.init_min_num_inlier'"):
        options.mapper_options("incremental", 1, {"mapper": {"init_min_num_inlier": 3}})
    with pytest.raises(ConfigError, match="max_num_feature"):
        options.extraction_options(640, 1, {"sift": {"max_num_feature": 10}})


def test_bad_values_are_named() -> None:
    with pytest.raises(ConfigError, match=r"min_num_matches.*expects"):
        options.mapper_options("incremental", 1, {"min_num_matches": "many"})
    with pytest.raises(ConfigError, match=r"image_selection_method.*MIN_UNCERTAINTY"):
        options.mapper_options("incremental", 1, {"mapper": {"image_selection_method": "best"}})
    with pytest.raises(ConfigError, match="must be true or false"):
        options.matching_options(1, {"guided_matching": 1})
    with pytest.raises(ConfigError, match="group of options"):
        options.extraction_options(640, 1, {"sift": 3})
    with pytest.raises(ConfigError, match="camera_mode"):
        options.camera_mode("per_camera")
    assert options.camera_mode("single") == pycolmap.CameraMode.SINGLE


def test_shipped_configs_are_valid() -> None:
    for path in sorted((ROOT / "configs").glob("sfm*.yaml")):
        sfm.check_conf(merge_conf(sfm.default_conf, load_yaml(path), path.name))


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ({"retrieval": "netvlad"}, "retrieval"),
        ({"num_pairs": 0}, "num_pairs"),
        ({"mapping": {"mapper": "hierarchical"}}, "mapping.mapper"),
        ({"mapping": {"global": {"mapper": {"bogus": 1}}}}, r"mapping\.global\.mapper\.bogus"),
        (
            {"matching": {"verification": {"min_inliers": 3}}},
            r"matching\.verification\.min_inliers",
        ),
        ({"features": {"reader": {"camera": "x"}}}, r"features\.reader\.camera"),
    ],
)
def test_check_conf_rejects(override: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        sfm.check_conf(merge_conf(sfm.default_conf, override))


def test_cli_unknown_key_exit_1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    cfg = tmp_path / "bad.yaml"
    cfg.write_text("mapping:\n  incremental:\n    mapper:\n      init_min_num_inlier: 5\n")
    rc = sfm_cli.main(
        [
            "--images",
            str(ROOT / "data" / "sacre_coeur"),
            "--outputs",
            str(tmp_path / "out"),
            "--config",
            str(cfg),
            "--retrieval",
            "exhaustive",
        ]
    )
    assert rc == 1
    err = capsys.readouterr().err
    assert "init_min_num_inlier" in err and "Traceback" not in err
    assert not (tmp_path / "out" / "database.db").exists()  # refused before any work
    cfg.write_text("mapper: global\n")  # a top-level key that does not exist
    assert (
        sfm_cli.main(
            ["--images", str(tmp_path), "--outputs", str(tmp_path / "o"), "--config", str(cfg)]
        )
        == 1
    )
    assert "config.mapper" in capsys.readouterr().err


def test_baseline_pair_lists() -> None:
    from megaloc_sfm.colmap import matching

    names = ["b.jpg", "a.jpg", "c.jpg", "d.jpg"]
    ex = matching.exhaustive_pairs(names)
    assert len(ex) == matching.num_exhaustive(4) == 6
    assert len({frozenset(p) for p in ex}) == 6
    assert matching.sequential_pairs(names, 2) == [
        ("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"), ("b.jpg", "c.jpg"), ("b.jpg", "d.jpg"),
        ("c.jpg", "d.jpg"),
    ]  # fmt: skip
    assert matching.unique_pairs([("a", "b"), ("b", "a"), ("a", "a"), ("c", "a")]) == [
        ("a", "b"),
        ("c", "a"),
    ]
