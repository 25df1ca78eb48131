"""Progress of long loops: a tqdm bar on a terminal, a log line now and then elsewhere.

tqdm turns its bar off when stderr is not a terminal (``disable=None``), so a run
whose output goes to a log file would say nothing for minutes. :class:`Progress`
then logs ``desc: n/total unit`` at INFO every ``every_s`` seconds instead.
"""

from __future__ import annotations

import logging
import time
from types import TracebackType

from tqdm import tqdm

logger = logging.getLogger(__name__)


class Progress:
    """A counter shown as a tqdm bar on a terminal, as periodic INFO lines otherwise.

    Use it as a context manager and call :meth:`update`; ``enabled=False`` shows nothing.
    """

    def __init__(
        self,
        total: int,
        desc: str,
        unit: str = "it",
        enabled: bool = True,
        every_s: float = 30.0,
        log: logging.Logger | None = None,
    ) -> None:
        self.total, self.desc, self.unit, self.n = int(total), desc, unit, 0
        self.bar = tqdm(total=total, desc=desc, unit=unit, disable=None if enabled else True)
        self.heartbeat = enabled and bool(self.bar.disable)  # enabled, but not a terminal
        self.every_s = float(every_s)
        self.log = log or logger
        self._start = self._last = time.monotonic()

    def update(self, n: int = 1) -> None:
        """Count ``n`` more items done."""
        self.n += n
        self.bar.update(n)
        if self.heartbeat:
            now = time.monotonic()
            if now - self._last >= self.every_s:
                self._last = now
                self.log.info(
                    "%s: %d/%d %s (%.0f s)", self.desc, self.n, self.total, self.unit,
                    now - self._start,
                )  # fmt: skip

    def close(self) -> None:
        """Close the bar."""
        self.bar.close()

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.close()


__all__ = ["Progress"]
