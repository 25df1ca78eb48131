"""megaloc-sfm on the Lund street walk (forward motion): what it says when few images register.

The incremental mapper builds no model, or one of a few images, from forward motion; the
global mapper registers the walk. The fast tests restrict the pairs of 8 photos to three
(at most 3 of 8 can register); the slow one is the README's command on all 29 photos.
"""

from __future__ import annotations

import json
import logging
from pathlib import Path
from typing import Any

import pytest

from megaloc_sfm import viz
from megaloc_sfm.cli import sfm as sfm_cli
from megaloc_sfm.colmap import sfm, sfm_summary
from megaloc_sfm.config import merge_conf

NAMES = [f"{i:02d}.jpg" for i in range(1, 9)]
PAIRS = ["01.jpg 02.jpg", "02.jpg 03.jpg", "01.jpg 03.jpg"]


@pytest.fixture
def three_of_eight(tmp_path: Path, data_dir: Path) -> list[str]:
    (tmp_path / "list.txt").write_text("\n".join(NAMES) + "\n")
    (tmp_path / "pairs.txt").write_text("\n".join(PAIRS) + "\n")
    return [
        "--images",
        str(data_dir / "lund" / "images"),
        "--outputs",
        str(tmp_path / "out"),
        "--image-list",
        str(tmp_path / "list.txt"),
        "--pairs-file",
        str(tmp_path / "pairs.txt"),
        "--max-image-size",
        "640",
        "--threads",
        "1",
    ]


def test_few_registered_images_suggest_the_global_mapper(
    three_of_eight: list[str],
    tmp_path: Path,
    capsys: pytest.CaptureFixture,
    caplog: pytest.LogCaptureFixture,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    out = tmp_path / "out"
    # the incremental mapper: no model from three frames of forward motion, or a small one
    rc = sfm_cli.main(three_of_eight)
    err = capsys.readouterr().err
    registered = json.loads((out / "summary.json").read_text())["registered"]
    said = err if rc else caplog.text
    assert rc == (1 if registered < 2 else 0) and "--mapper global" in said
    # the pairs file's own advice; SIFT saw 640 of the photos' 1024 px; no --num (not megaloc)
    assert "more pairs in the pairs file" in said and "--num" not in said
    assert "--max-image-size (it is 640, the images' long side 1024 px)" in said

    titles: list[Any] = []
    real = viz.plot_reconstruction_topdown

    def plot(rec: Any, path: Path, **kw: Any) -> Path:
        titles.append(kw.get("title"))
        return real(rec, path, **kw)

    monkeypatch.setattr(viz, "plot_reconstruction_topdown", plot)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="megaloc_sfm"):
        assert sfm_cli.main([*three_of_eight, "--mapper", "global"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    got = summary["registered"]
    assert 2 <= got <= 3 and summary["total"] == 8
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    warned = [m for m in warned if f"only {got} of 8 images registered" in m]
    assert len(warned) == 1, caplog.text
    assert "--mapper global" not in warned[0] and "more pairs in the pairs file" in warned[0]
    assert titles and f"{got} of 8 images registered" in titles[-1]
    assert (out / "sfm-topdown.png").is_file()

    # --min-registered keeps its meaning: exit 1 below it, with the same advice
    assert sfm_cli.main([*three_of_eight, "--mapper", "global", "--min-registered", "4"]) == 1
    err = capsys.readouterr().err
    assert f"only {got} of 8 images registered, fewer than --min-registered 4" in err
    assert "more pairs in the pairs file" in err


def test_advice_follows_the_settings(three_of_eight: list[str], tmp_path: Path) -> None:
    sfm_cli.main([*three_of_eight, "--mapper", "global"])  # a database of the real photos
    database = tmp_path / "out" / sfm.DATABASE_NAME

    def advice(**over: Any) -> str:
        mapping = {"mapper": over.pop("mapper", "incremental")}
        features = {"max_image_size": over.pop("size", 1600)}
        conf = merge_conf(sfm.default_conf, {**over, "mapping": mapping, "features": features})
        return sfm_summary.advice(conf, database)

    tip = advice(retrieval="megaloc")
    assert tip.startswith("--mapper global") and "a larger --num (it is 20)" in tip
    assert "--max-image-size" not in tip  # 1600 px: SIFT saw the photos whole (1024 px)
    assert "--max-image-size" not in advice(retrieval="sequential", size=1024)
    assert "--max-image-size" not in advice(retrieval="sequential", size=-1)
    assert "--max-image-size (it is 512" in advice(retrieval="sequential", size=512)
    assert "sequential_overlap=20" in advice(retrieval="sequential")
    tip = advice(retrieval="exhaustive", mapper="global")
    assert tip == "photos that overlap more"


@pytest.mark.slow
def test_lund_walk_registers_with_the_global_mapper(
    tmp_path: Path,
    data_dir: Path,
    caplog: pytest.LogCaptureFixture,
    capsys: pytest.CaptureFixture,
) -> None:
    """The README's command for walks: ``--retrieval sequential --mapper global`` (~2 min)."""
    argv = ["--images", str(data_dir / "lund" / "images"), "--outputs", str(tmp_path / "o")]
    argv += ["--retrieval", "sequential"]
    rc = sfm_cli.main(argv)  # the incremental mapper first
    incremental = json.loads((tmp_path / "o" / "summary.json").read_text())["registered"]
    if incremental < 15:  # the walk defeats it: the warning or error names the global mapper
        assert rc in (0, 1) and "--mapper global" in capsys.readouterr().err + caplog.text
    assert sfm_cli.main([*argv, "--mapper", "global"]) == 0  # SIFT and matches reused
    summary = json.loads((tmp_path / "o" / "summary.json").read_text())
    assert summary["registered"] == summary["total"] == 29
