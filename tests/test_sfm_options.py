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
    with pytest.raises(ConfigError, match=r"'mapping\.incremental\.mapper\.init_min_num_inlier'"):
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
    from megaloc_sfm.colmap import localize

    shipped = sorted((ROOT / "configs").glob("sfm*.yaml"))
    assert [p.name for p in shipped] == [
        "sfm.yaml", "sfm_exhaustive.yaml", "sfm_global.yaml", "sfm_sequential.yaml",
    ]  # fmt: skip
    for path in shipped:
        sfm.check_conf(merge_conf(sfm.default_conf, load_yaml(path), path.name))
    path = ROOT / "configs" / "localize.yaml"
    localize.check_conf(merge_conf(localize.default_conf, load_yaml(path), path.name))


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
        ({"features": {"device": "gpu"}}, "'features.device' must be auto, cpu or cuda"),
        ({"matching": {"device": "cuda:0"}}, "'matching.device' must be auto, cpu or cuda"),
        ({"descriptors": {"conf": {"device": "tpu"}}}, "--device 'tpu'"),
        ({"pairs": {"device": "cuda:x"}}, "--device 'cuda:x'"),
        # --num would be silently overridden; COLMAP matches each unordered pair once
        ({"pairs": {"num": 5}}, "option 'pairs.num' is megaloc-sfm's own: set num_pairs"),
        ({"pairs": {"unique": False}}, "option 'pairs.unique' is megaloc-sfm's own"),
        # names the pipeline sets itself would be accepted and silently not read
        ({"pairs": {"output": "x"}}, "option 'pairs.output' is megaloc-sfm's own"),
        ({"descriptors": {"conf": {"output": "y"}}}, "'descriptors.conf.output' is not read"),
        ({"retrieval": "file"}, "retrieval file needs option 'pairs_file'"),
    ],
)
def test_check_conf_rejects(override: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        sfm.check_conf(merge_conf(sfm.default_conf, override))


def test_devices_this_machine_lacks_are_refused_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import torch

    lacking = []
    if not pycolmap.has_cuda:  # the PyPI wheels
        lacking += [("features.device=cuda", "pycolmap was built without CUDA")]
        lacking += [("matching.device=cuda", "pycolmap was built without CUDA")]
    if not torch.cuda.is_available():
        lacking += [("descriptors.conf.device=cuda", "CUDA is not available")]
        lacking += [("pairs.device=cuda", "CUDA is not available")]
    if not lacking:
        pytest.skip("this machine has CUDA for both pycolmap and torch")
    for setting, message in lacking:
        out = tmp_path / setting.split("=")[0]
        argv = ["--images", str(ROOT / "data" / "sacre_coeur"), "--outputs", str(out)]
        assert sfm_cli.main([*argv, "--set", setting]) == 1, setting
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
        assert not out.exists() or not any(out.iterdir())  # nothing written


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
    assert f"unknown option 'mapper' in {cfg};" in capsys.readouterr().err


@pytest.mark.parametrize("cli", ["sfm", "localize"])
def test_cli_unknown_key_names_its_source(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], cli: str
) -> None:
    """The user's own key path and where it came from, not internal prefixes."""
    from megaloc_sfm.cli import localize as localize_cli

    main = sfm_cli.main if cli == "sfm" else localize_cli.main
    if cli == "sfm":
        base = ["--images", str(tmp_path), "--outputs", str(tmp_path / "o")]
    else:
        base = ["--reference", str(tmp_path), "--reference-images", str(tmp_path)]
        base += ["--queries", str(tmp_path), "--output", str(tmp_path / "poses.txt")]
    assert main([*base, "--set", "features.foo=1"]) == 1
    err = capsys.readouterr().err
    assert "unknown option 'features.foo' (from --set); known options here:" in err
    assert "set." not in err
    cfg = tmp_path / "my.yaml"
    cfg.write_text("foo: 1\n")
    assert main([*base, "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert f"unknown option 'foo' in {cfg}; known options here:" in err
    cfg.write_text("features:\n  nested_foo: 1\n")
    assert main([*base, "--config", str(cfg)]) == 1
    assert f"unknown option 'features.nested_foo' in {cfg};" in capsys.readouterr().err
    assert main([*base, "--set", "features.device=gpu"]) == 1
    assert "option 'features.device' must be auto, cpu or cuda" in capsys.readouterr().err
    assert main([*base, "--set", "descriptors.conf.device=gpu"]) == 1
    assert "--device 'gpu'" in capsys.readouterr().err
    assert not (tmp_path / "o").exists() and not (tmp_path / "poses.txt").exists()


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


def test_config_and_set_fill_the_same_pycolmap_slot(tmp_path: Path) -> None:
    """pycolmap options from --config and from --set under one key are combined."""
    cfg = tmp_path / "seeded.yaml"
    cfg.write_text("matching:\n  verification:\n    ransac:\n      random_seed: 0\n")
    sets = ["matching.verification.min_num_inliers=30", "matching.verification.ransac.max_error=3"]
    args = sfm_cli.build_parser().parse_args(
        ["--images", "i", "--outputs", "o", "--config", str(cfg), "--set", *sets]
    )
    conf = sfm_cli.conf_from_args(args)
    assert conf["matching"]["verification"] == {
        "ransac": {"random_seed": 0, "max_error": 3},
        "min_num_inliers": 30,
    }
    sfm.check_conf(conf)
