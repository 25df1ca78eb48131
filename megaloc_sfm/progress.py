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
import time
from types import TracebackType
from typing import TextIO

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


class _AboveBar(logging.StreamHandler):
    """A console handler's stand-in while a bar is drawn: each record via ``tqdm.write``."""

    def __init__(self, original: logging.StreamHandler, bar_class: type[tqdm]) -> None:
        super().__init__(original.stream)
        self.original, self.bar_class = original, bar_class
        self.setLevel(original.level)
        self.setFormatter(original.formatter)
        for f in original.filters:
            self.addFilter(f)

    def emit(self, record: logging.LogRecord) -> None:
        try:
            self.bar_class.write(self.format(record), file=self.stream)
            self.flush()
        except RecursionError:
            raise
        except Exception:
            self.handleError(record)


def _is_console(handler: logging.Handler) -> bool:
    return (
        isinstance(handler, logging.StreamHandler)
        and not isinstance(handler, (logging.FileHandler, _AboveBar))
        and handler.stream in (sys.stdout, sys.stderr)
    )


def _redirect_console(bar_class: type[tqdm]) -> list[_AboveBar]:
    """Swap the root logger's console handlers (and ``logging.lastResort``, which prints
    warnings where no handler is set up) for :class:`_AboveBar` ones; return those."""
    root = logging.getLogger()
    swapped = [_AboveBar(h, bar_class) if _is_console(h) else h for h in root.handlers]
    root.handlers = swapped
    out = [h for h in swapped if isinstance(h, _AboveBar)]
    last = logging.lastResort
    if isinstance(last, logging.StreamHandler) and not isinstance(last, _AboveBar):
        logging.lastResort = _AboveBar(last, bar_class)
        out.append(logging.lastResort)
    return out


def _restore_console(swapped: list[_AboveBar]) -> None:
    """Put back the handlers that :func:`_redirect_console` replaced (where they still are)."""
    if not swapped:
        return
    root = logging.getLogger()
    back = {id(h): h.original for h in swapped}
    root.handlers = [back.get(id(h), h) for h in root.handlers]
    if id(logging.lastResort) in back:
        logging.lastResort = back[id(logging.lastResort)]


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
        self._swapped = [] if self.bar.disable else _redirect_console(bar_class)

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
            _restore_console(self._swapped)
            self._swapped = []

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
