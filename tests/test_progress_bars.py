"""Progress on a terminal (log lines above the bar), in a notebook (a bar) and in a log file
(heartbeat lines), for extraction and top-k retrieval."""

from __future__ import annotations

import io
import logging
import re
import shutil
import sys
import types
from pathlib import Path

import pytest
import torch
import torch.nn.functional as F
from conftest import Terminal, cli_logging

from megaloc_sfm import progress
from megaloc_sfm.progress import Progress
from megaloc_sfm.retrieval import topk

LOG_LINE = re.compile(r"\[\d\d:\d\d:\d\d megaloc_sfm\.[\w.]+ (INFO|WARNING|ERROR)\] ")


class OutStream(io.StringIO):
    """Looks like ipykernel's stderr: no terminal, from the ipykernel package."""

    def isatty(self) -> bool:
        return False


OutStream.__module__ = "ipykernel.iostream"


def pieces(text: str) -> list[str]:
    """What a terminal shows as separate lines or redraws (split at \\n and \\r)."""
    return [s for line in text.split("\n") for s in line.split("\r")]


def heartbeat_every_update(monkeypatch: pytest.MonkeyPatch) -> None:
    """A heartbeat line at each update instead of every 30 s."""
    real = progress.Progress.__init__

    def init(self, *args, **kwargs) -> None:
        real(self, *args, **{**kwargs, "every_s": 0.0})

    monkeypatch.setattr(progress.Progress, "__init__", init)


def test_log_lines_go_above_a_terminal_bar(monkeypatch: pytest.MonkeyPatch, tmp_path) -> None:
    stream = Terminal()
    cli_logging(monkeypatch, stream)
    console = logging.root.handlers[0]
    console.setLevel(logging.WARNING)  # the handler's own level and filters are kept
    console.addFilter(lambda r: "secret" not in r.getMessage())
    to_file = logging.FileHandler(tmp_path / "run.log")
    logging.root.addHandler(to_file)
    handlers = list(logging.root.handlers)
    log = logging.getLogger("megaloc_sfm.demo")
    with Progress(4, "work", "img") as bar:
        assert logging.root.handlers == handlers  # the same objects, their stream set aside
        assert console.stream is not stream and to_file.stream.name.endswith("run.log")
        assert console.stream.isatty()  # a colouring handler still sees its terminal
        for i in range(4):
            bar.update()
            log.warning("image %d: cannot read it", i)
            log.warning("secret %d", i)
            log.info("not shown on the console %d", i)
    assert logging.root.handlers == handlers  # the same handler objects, none added
    text = stream.getvalue()
    ours = [s for s in pieces(text) if "megaloc_sfm." in s]
    assert len(ours) == 4 and all(LOG_LINE.match(s) for s in ours), text
    assert "secret" not in text and "not shown" not in text
    assert "work: 100%" in text
    to_file.close()
    assert "not shown on the console 3" in (tmp_path / "run.log").read_text()

    with pytest.raises(RuntimeError), Progress(2, "work"):
        raise RuntimeError("stop")
    assert logging.root.handlers == handlers  # given back after an exception too


def test_a_users_handler_keeps_its_own_emit_and_bars_nest(monkeypatch: pytest.MonkeyPatch):
    """A handler subclass still runs its own emit above the bar; an inner bar (or one of
    another thread) that closes first leaves the outer one's lines above it; a handler the
    user removes during a bar stays removed."""
    stream = Terminal()
    monkeypatch.setattr(sys, "stderr", stream)

    class Counting(logging.StreamHandler):
        count = 0

        def emit(self, record: logging.LogRecord) -> None:
            Counting.count += 1
            super().emit(record)

    mine, other = Counting(sys.stderr), logging.StreamHandler(sys.stderr)
    monkeypatch.setattr(logging.root, "handlers", [mine, other])
    log = logging.getLogger("megaloc_sfm.demo")
    log.warning("before")
    with Progress(3, "outer") as outer:
        outer.update()
        with Progress(2, "inner") as inner:
            inner.update(2)
        logging.root.removeHandler(other)
        log.warning("after the inner bar")
        outer.update(2)
    assert Counting.count == 2
    assert logging.root.handlers == [mine] and mine.stream is stream and other.stream is stream
    line = [s for s in pieces(stream.getvalue()) if "after the inner" in s]
    assert line == ["after the inner bar"], stream.getvalue()  # once (other is gone), alone


def test_without_log_handlers_warnings_go_above_the_bar(monkeypatch: pytest.MonkeyPatch) -> None:
    """A library caller who set no logging up: Python's last resort prints the warnings."""
    stream = Terminal()
    monkeypatch.setattr(sys, "stderr", stream)
    monkeypatch.setattr(logging.root, "handlers", [])
    last = logging.lastResort
    with Progress(3, "work", "img") as bar:
        for i in range(3):
            bar.update()
            logging.getLogger("megaloc_sfm.demo").warning("image %d: cannot read it", i)
    assert logging.lastResort is last and not logging.root.handlers
    shown = [s for s in pieces(stream.getvalue()) if "cannot read" in s]
    assert shown == [f"image {i}: cannot read it" for i in range(3)], stream.getvalue()


def test_a_bar_in_a_notebook(monkeypatch: pytest.MonkeyPatch, caplog) -> None:
    monkeypatch.setitem(sys.modules, "ipykernel", types.ModuleType("ipykernel"))
    stream = OutStream()
    monkeypatch.setattr(sys, "stderr", stream)
    with caplog.at_level(logging.INFO), Progress(3, "work", "img", every_s=0.0) as bar:
        bar.update(3)
    assert "work: 100%" in stream.getvalue() and "3/3" in stream.getvalue()
    assert not caplog.records  # a bar, no heartbeat
    # the kernel's shell alone tells too (stderr redirected inside the notebook)
    shell = type("ZMQInteractiveShell", (), {})()
    ipython = types.ModuleType("IPython")
    ipython.get_ipython = lambda: shell  # type: ignore[attr-defined]
    monkeypatch.setitem(sys.modules, "IPython", ipython)
    assert progress.under_ipython_kernel(io.StringIO())
    monkeypatch.delitem(sys.modules, "ipykernel")
    assert not progress.under_ipython_kernel(stream)  # a plain python: no kernel
    monkeypatch.setitem(sys.modules, "ipykernel", types.ModuleType("ipykernel"))
    before = stream.getvalue()
    with Progress(3, "off", enabled=False) as bar:  # off is off, in a notebook too
        bar.update(3)
    assert stream.getvalue() == before


def test_extraction_warnings_stay_off_the_bar(
    tmp_path: Path, data_dir: Path, fill_rule_model, monkeypatch: pytest.MonkeyPatch
) -> None:
    from megaloc_sfm import extract

    images = tmp_path / "img"
    images.mkdir()
    photos = sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:3]
    for p in photos:
        shutil.copy(p, images / p.name)
    (images / "broken.jpg").write_bytes(photos[0].read_bytes()[:2000])  # a truncated JPEG
    stream = Terminal()
    cli_logging(monkeypatch, stream)
    conf = {**extract.get_conf("megaloc-max168"), "num_workers": 0, "batch_size": 1}
    extract.run(conf, images, tmp_path / "d.h5", model=fill_rule_model)
    text = stream.getvalue()
    ours = [s for s in pieces(text) if "megaloc_sfm." in s]
    assert any("broken.jpg" in s and "WARNING" in s for s in ours), text
    assert all(LOG_LINE.match(s) for s in ours), text
    assert "megaloc-extract: 100%" in text


def test_top_k_logs_a_heartbeat_in_a_log_file(monkeypatch: pytest.MonkeyPatch, caplog) -> None:
    heartbeat_every_update(monkeypatch)
    x = F.normalize(torch.randn(40, 16, generator=torch.Generator().manual_seed(0)), dim=-1)
    want = topk(x, x, 3, memory_budget_mb=0.01)
    stream = io.StringIO()
    monkeypatch.setattr(sys, "stderr", stream)
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.retrieval"):
        got = topk(x, x, 3, memory_budget_mb=0.01, progress=True)
    assert all(torch.equal(a, b) for a, b in zip(want, got, strict=True))
    lines = [r.getMessage().split(" (")[0] for r in caplog.records]
    n = len(lines)
    assert n > 1 and lines == [f"top-k: {i}/{n} block" for i in range(1, n + 1)]
    assert not stream.getvalue()  # no bar in the log file
    caplog.clear()
    with caplog.at_level(logging.INFO):
        topk(x, x, 3, memory_budget_mb=0.01)  # progress off: silent
    assert not caplog.records


def test_faiss_logs_a_heartbeat_in_a_log_file(monkeypatch: pytest.MonkeyPatch, caplog) -> None:
    pytest.importorskip("faiss")
    from megaloc_sfm.retrieval_faiss import faiss_topk

    heartbeat_every_update(monkeypatch)
    x = F.normalize(torch.randn(30, 16, generator=torch.Generator().manual_seed(1)), dim=-1)
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.retrieval_faiss"):
        _, i = faiss_topk(x, x, 2, batch=10, progress=True)
    assert [r.getMessage().split(" (")[0] for r in caplog.records] == [
        f"faiss: {b}/3 block" for b in (1, 2, 3)
    ]
    assert torch.equal(i[:, 0], torch.arange(30))  # each row's best match is itself
    assert "block/s" in caplog.records[-1].getMessage()
