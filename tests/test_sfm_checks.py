"""megaloc-sfm refuses bad settings with one line naming the option, before any work."""

from __future__ import annotations

import logging
import threading
from pathlib import Path

import pytest

from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import runner

ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT / "data" / "sacre_coeur"


@pytest.mark.parametrize(
    ("setting", "message"),
    [
        ("num_pairs=abc", "option 'num_pairs' must be an integer >= 1; got 'abc'"),
        ("mapping.seed=abc", "option 'mapping.seed' must be an integer"),
        ("min_registered=abc", "option 'min_registered' must be an integer"),
        ("features.max_image_size=abc", "option 'features.max_image_size' must be an integer"),
        ("features.max_image_size=null", "option 'features.max_image_size' must be an integer"),
        ("features.max_image_size=0", "'features.max_image_size' must be -1 (full size) or >= 1"),
        ("features.num_threads=abc", "option 'features.num_threads' must be an integer"),
        ("matching.num_threads=1.5", "option 'matching.num_threads' must be an integer"),
        ("sequential_overlap=abc", "option 'sequential_overlap' must be an integer >= 1"),
        ("pairs.min_score=abc", "option 'pairs.min_score' must be a finite number"),
        ("pairs.index=annoy", "pairs.index must be 'torch' or 'faiss'"),
        ("descriptors.conf.batch_size=abc", "option 'descriptors.conf.batch_size' must be an"),
        ("descriptors.preset=3", "option 'descriptors.preset' must be a preset name"),
        ("features=3", "option 'features' is a group of options; give a mapping"),
        ("features.extraction=3", "option 'features.extraction' is a group of options"),
        ("mapping.incremental=[1]", "option 'mapping.incremental' is a group of options"),
        (
            "features.reader.camera_params=1,2,3",
            "option 'features.reader.camera_params' must list the 4 parameters of SIMPLE_RADIAL",
        ),
        ("features.camera_model=FOO", "option 'features.camera_model' must be one of"),
        (
            "features.extraction.sift.max_num_features=-5",
            "pycolmap refuses the options under 'features.extraction': max_num_features > 0",
        ),
        (
            "matching.verification.ransac.max_error=-1",
            "under 'matching.verification.ransac': max_error > 0",
        ),
        ("mapping.incremental.min_num_matches=0", "under 'mapping.incremental': min_num_matches"),
        ("pairs.foo=1", "unknown option 'pairs.foo' (from --set); known options here:"),
        ("descriptors.conf.foo=1", "unknown option 'descriptors.conf.foo' (from --set);"),
    ],
)
@pytest.mark.parametrize("retrieval", ["megaloc", "exhaustive"])
def test_bad_settings_are_one_line_before_any_work(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], setting: str, message: str, retrieval: str
) -> None:
    """Also with --retrieval exhaustive, where descriptors.* and pairs.* go unused."""
    out = tmp_path / "out"
    argv = ["--images", str(IMAGES), "--outputs", str(out), "--retrieval", retrieval]
    assert sfm_cli.main([*argv, "--set", setting]) == 1
    err = capsys.readouterr().err
    assert message in err, err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1, err
    assert not out.exists()


def test_a_group_given_a_value_in_a_config_file_names_the_file(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    cfg = tmp_path / "my.yaml"
    cfg.write_text("matching: fast\n")
    argv = ["--images", str(IMAGES), "--outputs", str(tmp_path / "o"), "--config", str(cfg)]
    assert sfm_cli.main(argv) == 1
    err = capsys.readouterr().err
    assert "option 'matching' is a group of options; give a mapping" in err
    assert f"in {cfg}" in err


def test_outputs_that_is_a_file_is_refused(tmp_path: Path, capsys) -> None:
    existing = tmp_path / "notes.txt"
    existing.write_text("the user's notes")
    for outputs, message in (
        (existing, f"--outputs {existing} is a file"),
        (existing / "run", f"{existing} is a file, not a folder"),
    ):
        argv = ["--images", str(IMAGES), "--outputs", str(outputs), "--retrieval", "exhaustive"]
        assert sfm_cli.main(argv) == 1
        err = capsys.readouterr().err
        assert message in err and "Traceback" not in err, err
    assert existing.read_text() == "the user's notes"


def test_repeated_set_keeps_every_item() -> None:
    args = sfm_cli.build_parser().parse_args(
        ["--images", "i", "--outputs", "o", "--set", "num_pairs=7", "--set", "mapping.seed=3"]
    )
    conf = sfm_cli.conf_from_args(args)
    assert conf["num_pairs"] == 7 and conf["mapping"]["seed"] == 3


def test_a_long_stage_keeps_logging(
    monkeypatch: pytest.MonkeyPatch, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    """A stage that runs long logs "still running" while it works (here every 10 ms)."""
    monkeypatch.setattr(runner, "HEARTBEAT_S", 0.01)
    seen = threading.Event()

    class Spy(logging.Handler):
        def emit(self, record: logging.LogRecord) -> None:
            if "still running" in record.getMessage():
                seen.set()

    spy = Spy()
    logging.getLogger(runner.__name__).addHandler(spy)
    try:
        with caplog.at_level(logging.INFO, logger=runner.__name__):
            run = runner.Runner(tmp_path, overwrite=False)
            info = run.stage("slow", "k", [], lambda: {"beat": seen.wait(30)})
    finally:
        logging.getLogger(runner.__name__).removeHandler(spy)
    assert info == {"beat": True}
    assert any(r.getMessage().startswith("stage slow still running") for r in caplog.records)
