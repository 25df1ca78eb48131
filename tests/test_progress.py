"""Progress bars stay out of logs (stderr not a terminal) and long work still reports."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import torch
import torch.nn.functional as F

from megaloc_sfm.progress import Progress
from megaloc_sfm.retrieval import topk


def test_off_a_terminal_progress_logs_lines_instead_of_a_bar(capfd, caplog) -> None:
    with caplog.at_level(logging.INFO), Progress(3, "work", "img", every_s=0.0) as p:
        for _ in range(3):
            p.update()
    assert "\r" not in capfd.readouterr().err  # no bar written into the log
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [
        "work: 1/3 img",
        "work: 2/3 img",
        "work: 3/3 img",
    ]
    caplog.clear()
    with caplog.at_level(logging.INFO), Progress(3, "work", enabled=False, every_s=0.0) as p:
        p.update(3)
    assert not caplog.records


def test_top_k_draws_no_bar_into_a_log(capfd) -> None:
    x = F.normalize(torch.randn(50, 16), dim=-1)
    topk(x, x, 3, memory_budget_mb=0.01, progress=True)  # many blocks
    assert "top-k" not in capfd.readouterr().err


def test_extraction_logged_to_a_file_reports_progress(
    tmp_path: Path, data_dir: Path, fill_rule_model, caplog, monkeypatch
) -> None:
    from megaloc_sfm import extract, progress

    images = tmp_path / "img"
    images.mkdir()
    for i in range(3):
        shutil.copy(data_dir / "corridor/query" / f"{i:07d}.jpg", images / f"{i}.jpg")
    real = progress.Progress.__init__

    def every_update(self, *args, **kwargs):  # a heartbeat at each image, not every 30 s
        real(self, *args, **{**kwargs, "every_s": 0.0})

    monkeypatch.setattr(progress.Progress, "__init__", every_update)
    conf = {**extract.get_conf("megaloc-max168"), "num_workers": 0, "batch_size": 1}
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.extract"):
        extract.run(conf, images, tmp_path / "d.h5", model=fill_rule_model)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("megaloc-ex")]
    assert [line.split(" (")[0] for line in lines] == [
        f"megaloc-extract: {i}/3 img" for i in (1, 2, 3)
    ]
