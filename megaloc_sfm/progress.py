"""Progress of long loops: a bar on a terminal or in a notebook, a log line now and then elsewhere.

tqdm turns its bar off when stderr is not a terminal (``disable=None``), so a run
whose output goes to a log file would say nothing for minutes. :class:`Progress`
then logs ``desc: n/total unit`` at INFO every ``every_s`` seconds instead.

Under an IPython kernel (Jupyter) stderr is no terminal either, but a bar is what the
user sees there: :class:`Progress` then draws ``tqdm.auto``'s (a widget where
ipywidgets is installed). While a bar is drawn, the console handlers of the root logger
(the CLIs' ``logging.basicConfig`` one) write through ``tqdm.write``, so that log lines
land above the bar instead of being glued to its end; they keep their format, level and
filters, and the handlers are put back when the bar closes.
"""

from __future__ import annotations

import logging
import sys
import threading
import time
from types import TracebackType
from typing import TextIO, TypeGuard

from tqdm import tqdm

logger = logging.getLogger(__name__)


def under_ipython_kernel(stream: TextIO | None = None) -> bool:
    """Whether this process is an IPython kernel (Jupyter, VS Code notebooks, Colab).

    True when ipykernel is loaded and ``stream`` (default: ``sys.stderr``) is its
    ``OutStream`` or the running shell is its ``ZMQInteractiveShell``; nothing is imported.
    """
    if "ipykernel" not in sys.modules:
        return False
    stream = sys.stderr if stream is None else stream
    if type(stream).__module__.startswith("ipykernel"):
        return True
    get_ipython = getattr(sys.modules.get("IPython"), "get_ipython", None)
    shell = get_ipython() if callable(get_ipython) else None
    return type(shell).__name__ == "ZMQInteractiveShell"


class _AboveBars:
    """A console stream's stand-in while bars are drawn: each write goes through
    ``tqdm.write``, which clears the bars, writes and draws them again."""

    def __init__(self, stream: TextIO, bar_class: type[tqdm]) -> None:
        self.stream, self.bar_class = stream, bar_class

    def write(self, text: str) -> int:
        self.bar_class.write(text, file=self.stream, end="")
        return len(text)

    def flush(self) -> None:
        self.stream.flush()

    def __getattr__(self, name: str) -> object:  # isatty, encoding, fileno...: the stream's
        if name == "stream":  # not set yet (a copy being made)
            raise AttributeError(name)
        return getattr(self.stream, name)


_console_lock = threading.Lock()
_bars_drawn = 0  # bars open now, in every thread
_redirected: list[tuple[logging.StreamHandler, TextIO]] = []  # (handler, its own stream)
_last_resort: logging.Handler | None = None  # logging.lastResort while bars are drawn


def _is_console(handler: logging.Handler) -> TypeGuard[logging.StreamHandler]:
    return (
        isinstance(handler, logging.StreamHandler)
        and not isinstance(handler, logging.FileHandler)
        and getattr(handler, "stream", None) in (sys.stdout, sys.stderr)
    )


def _redirect_console(bar_class: type[tqdm]) -> None:
    """With the first bar drawn, the root logger's console handlers (the same objects: their
    level, format, filters and own ``emit`` are kept) write through :class:`_AboveBars`, and
    so does Python's ``logging.lastResort`` (warnings where no handler is set up)."""
    global _bars_drawn, _last_resort
    with _console_lock:
        _bars_drawn += 1
        if _bars_drawn > 1:
            return
        for h in logging.getLogger().handlers:
            if _is_console(h):
                _redirected.append((h, h.stream))
                h.setStream(_AboveBars(h.stream, bar_class))
        last = logging.lastResort
        if last is not None:
            _last_resort = last
            stand_in = logging.StreamHandler(_AboveBars(sys.stderr, bar_class))
            stand_in.setLevel(last.level)
            logging.lastResort = stand_in


def _restore_console() -> None:
    """With the last bar closed, every console handler gets its own stream back (unless it
    was given another one meanwhile), and ``logging.lastResort`` is Python's again."""
    global _bars_drawn, _last_resort
    with _console_lock:
        _bars_drawn -= 1
        if _bars_drawn > 0:
            return
        for h, stream in _redirected:
            if isinstance(h.stream, _AboveBars):
                h.setStream(stream)
        _redirected.clear()
        if _last_resort is not None:
            logging.lastResort, _last_resort = _last_resort, None


class Progress:
    """A counter shown as a bar on a terminal or in a notebook, as periodic INFO lines otherwise.

    Use it as a context manager and call :meth:`update`; ``enabled=False`` shows nothing.
    ``initial`` is the count already done (a resumed run); :meth:`set_postfix` adds
    ``key=value`` fields (a loss) to the bar and to the log lines.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "it",
        enabled: bool = True,
        every_s: float = 30.0,
        log: logging.Logger | None = None,
        initial: int = 0,
    ) -> None:
        self.total, self.desc, self.unit = int(total), desc, unit
        self.n = self.initial = int(initial)
        self.postfix = ""
        bar_class: type[tqdm] = tqdm
        disable: bool | None = None if enabled else True
        if enabled and under_ipython_kernel():
            from tqdm.auto import tqdm as bar_class  # a widget with ipywidgets, else text

            disable = False  # the kernel's stderr is no terminal, yet the bar is seen
        self.bar = bar_class(
            total=self.total, desc=desc, unit=unit, disable=disable, initial=self.initial
        )
        self.heartbeat = enabled and bool(self.bar.disable)  # enabled, but not a terminal
        self.every_s = float(every_s)
        self.log = log or logger
        self._start = self._last = time.monotonic()
        self._redirected = not self.bar.disable
        if self._redirected:
            _redirect_console(bar_class)

    def set_postfix(self, **fields: str) -> None:
        """Show ``key=value`` fields after the count (drawn at the next update)."""
        self.postfix = ", ".join(f"{k}={v}" for k, v in fields.items())
        if not self.bar.disable:
            self.bar.set_postfix(fields, refresh=False)

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items done."""
        self.n += n
        self.bar.update(n)
        if self.heartbeat:
            now = time.monotonic()
            if now - self._last >= self.every_s:
                self._last = now
                took = now - self._start
                rate = (self.n - self.initial) / took if took > 0 else 0.0
                extra = f", {self.postfix}" if self.postfix else ""
                self.log.info(
                    "%s: %d/%d %s%s (%.0f s, %.3g %s/s)", self.desc, self.n, self.total,
                    self.unit, extra, took, rate, self.unit,
                )  # fmt: skip

    def close(self) -> None:
        """Close the bar and give the console log handlers back."""
        try:
            self.bar.close()
        finally:
            if self._redirected:
                self._redirected = False
                _restore_console()

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


__all__ = ["Progress", "under_ipython_kernel"]
