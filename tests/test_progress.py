"""Progress bars stay out of logs (stderr not a terminal) and long work still reports."""

from __future__ import annotations

import contextlib
import io
import logging
import shutil
from pathlib import Path

import torch
import torch.nn.functional as F

from megaloc_sfm.progress import Progress
from megaloc_sfm.retrieval import topk


def log_file() -> contextlib.AbstractContextManager[io.StringIO]:
    """stderr redirected to a file (not a terminal) inside the test body (pytest's capture
    sets its own sys.stderr again between a fixture's setup and the test's call)."""
    return contextlib.redirect_stderr(io.StringIO())


def test_off_a_terminal_progress_logs_lines_instead_of_a_bar(caplog) -> None:
    with log_file() as log, caplog.at_level(logging.INFO):
        p = Progress(3, "work", "img", every_s=0.0)  # made where stderr is the log
        for _ in range(3):
            p.update()
        p.close()
    assert not log.getvalue()  # no bar written into the log
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [
        "work: 1/3 img",
        "work: 2/3 img",
        "work: 3/3 img",
    ]
    caplog.clear()
    with caplog.at_level(logging.INFO), Progress(3, "work", enabled=False, every_s=0.0) as p:
        p.update(3)
    assert not caplog.records


def test_top_k_draws_no_bar_into_a_log() -> None:
    x = F.normalize(torch.randn(50, 16), dim=-1)
    with log_file() as log:
        topk(x, x, 3, memory_budget_mb=0.01, progress=True)  # many blocks
    assert not log.getvalue()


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
    with log_file(), caplog.at_level(logging.INFO, logger="megaloc_sfm.extract"):
        extract.run(conf, images, tmp_path / "d.h5", model=fill_rule_model)
    lines = [r.getMessage() for r in caplog.records if r.getMessage().startswith("megaloc-ex")]
    assert [line.split(" (")[0] for line in lines] == [
        f"megaloc-extract: {i}/3 img" for i in (1, 2, 3)
    ]


def test_many_pictures_draw_no_bar_into_a_log(tmp_path: Path, data_dir: Path) -> None:
    import numpy as np

    from megaloc_sfm.viz import save_retrieval_rows

    images = data_dir / "lund" / "images"
    names = sorted(p.name for p in images.glob("*.jpg"))[:21]
    idx = np.array([[(i + 1) % len(names)] for i in range(len(names))])
    with log_file() as log:
        written = save_retrieval_rows(
            images, names, images, names, idx, np.ones(idx.shape, np.float32), tmp_path / "rows",
            k=1, tile_height=16,
        )  # fmt: skip
    assert len(written) == 21
    assert not log.getvalue()
