"""Runs or skips megaloc-sfm's stages: timing, ownership of their files, "still working" logs."""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import pycolmap

from ..errors import UserError
from .state import StageState

logger = logging.getLogger(__name__)

RUN_RECORD = "run"  # the stages.json entry that owns the files of the run as a whole
HEARTBEAT_S = 60.0  # a stage still running logs so every this many seconds
LOG_PREFIX = "pycolmap-"
LOG_INFO = "pycolmap_log"  # a stage's info: the pycolmap log it was built with
COLMAP_STAGES = ("features", "matching", "mapping")  # the stages that run pycolmap


class OutputExistsError(UserError):
    """An output file that this pipeline did not write (or cannot vouch for)."""


class Heartbeat:
    """Logs "stage NAME still running (N s)" every ``every`` seconds until stopped.

    pycolmap's SIFT, matching and mapping release the GIL, so this thread keeps
    logging while they work (their own progress goes to the pycolmap log file).
    """

    def __init__(self, name: str, every: float | None = None) -> None:
        self.name = name
        self.every = float(HEARTBEAT_S if every is None else every)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._beat, name=f"heartbeat-{name}", daemon=True)
        self._tic = time.perf_counter()

    def _beat(self) -> None:
        while not self._stop.wait(self.every):
            logger.info(
                "stage %s still running (%.0f s)", self.name, time.perf_counter() - self._tic
            )

    def __enter__(self) -> Heartbeat:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()


class Runner:
    """Runs or skips stages, timing them, and refuses to replace foreign files."""

    def __init__(self, outputs: Path, overwrite: bool) -> None:
        self.state = StageState(outputs)
        self.overwrite = overwrite
        self.seconds: dict[str, float] = {}  # this run (0 for a skipped stage)
        self.built: dict[str, float] = {}  # the run that built each output
        self.skipped: list[str] = []

    def foreign(self, plan: Mapping[str, Sequence[Path]]) -> list[Path]:
        """The files in ``plan`` (stage -> files it writes) that exist but no run recorded."""
        # a folder from before the run files were recorded: its stages.json vouches for them
        legacy = bool(self.state.data) and RUN_RECORD not in self.state.data
        return [
            p
            for name, paths in plan.items()
            for p in paths
            if p.exists() and not self.state.owns(name, p) and not (legacy and name == RUN_RECORD)
        ]

    def check_foreign(self, plan: Mapping[str, Sequence[Path]]) -> list[Path]:
        """Refuse (before anything is written) when a file of any stage is foreign.

        Returns the foreign files (replaced, as ``overwrite`` allows).
        """
        found = self.foreign(plan)
        if found and not self.overwrite:
            more = f" (and {len(found) - 1} more: {', '.join(p.name for p in found[1:4])})"
            raise OutputExistsError(
                f"{found[0]} exists but no earlier megaloc-sfm run in this folder recorded it"
                f"{more if len(found) > 1 else ''}; pass --overwrite to replace it or choose "
                "another --outputs"
            )
        return found

    def stage(
        self,
        name: str,
        key: str,
        outputs: Sequence[Path],
        body: Callable[[], dict[str, Any]],
        owns: Sequence[Path] | None = None,
        final_key: Callable[[], str] | None = None,
    ) -> dict[str, Any]:
        """Run ``body`` unless ``name`` is recorded with ``key`` and ``outputs`` exist.

        ``owns``: the files the stage writes (default ``outputs``; empty for a
        stage that adds to an earlier stage's file). They are recorded as the
        stage's before ``body`` runs, and the stage as done only after it
        returns: an interrupted stage is redone by the next run. ``final_key``:
        the key to record, when the stage only knows it once done (default ``key``).
        """
        if self.state.is_done(name, key, outputs):
            logger.info("stage %s: up to date, skipped", name)
            self.skipped.append(name)
            self.seconds[name] = 0.0
            self.built[name] = float(self.state.data[name].get("seconds", 0.0))
            return dict(self.state.data[name].get("info", {}))
        why = self.state.why_redone(name, key, outputs)
        owns = list(outputs if owns is None else owns)
        self.state.start(name, owns)
        logger.info("stage %s ...%s", name, f" (again: {why})" if why else "")
        tic = time.perf_counter()
        with Heartbeat(name):
            info = body()
        self.seconds[name] = self.built[name] = round(time.perf_counter() - tic, 3)
        done_key = final_key() if final_key is not None else key
        self.state.mark(name, done_key, owns=owns, info=info, seconds=self.seconds[name])
        return info


class PycolmapStderr:
    """What pycolmap (glog) prints on stderr while the ``with`` block runs: every message
    with ``verbose``, else errors only (with ``errors=False``, none but FATAL ones, which glog
    always prints). The earlier ``alsologtostderr`` and ``stderrthreshold`` are put back on
    leaving, error or not. (pycolmap's default, ``alsologtostderr`` True, prints every INFO
    line: a library caller's terminal would fill with them.) Entering it also turns glog's
    per-level files in ``$TMPDIR`` off for the process (:func:`glog_files_off`): enter it
    before pointing pycolmap's log at a file, as :class:`ColmapLog` does."""

    def __init__(self, verbose: bool = False, errors: bool = True) -> None:
        self.verbose, self.errors = bool(verbose), bool(errors)
        self._saved: tuple[bool, int] | None = None

    def __enter__(self) -> PycolmapStderr:
        glog_files_off()  # glog cannot say where its files went before: they stay off
        glog = pycolmap.logging
        if self._saved is None:
            self._saved = (bool(glog.alsologtostderr), int(glog.stderrthreshold))
        glog.alsologtostderr = self.verbose
        if not self.verbose and not self.errors:
            glog.stderrthreshold = max(self._saved[1], int(glog.FATAL))
        return self

    def __exit__(self, *exc: object) -> None:
        if self._saved is not None:
            also, threshold = self._saved
            self._saved = None
            pycolmap.logging.alsologtostderr = also
            pycolmap.logging.stderrthreshold = threshold


def glog_files_off() -> None:
    """Make pycolmap (glog) write no log file: by default it leaves one file per level in
    ``$TMPDIR`` (``<program>.<host>.<user>.log.<LEVEL>.<time>.<pid>``) each run. Its messages
    still reach stderr as ``pycolmap.logging.stderrthreshold`` and ``alsologtostderr`` say."""
    for level in (
        pycolmap.logging.INFO,
        pycolmap.logging.WARNING,
        pycolmap.logging.ERROR,
        pycolmap.logging.FATAL,
    ):
        pycolmap.logging.set_log_destination(level, "")


class ColmapLog:
    """pycolmap's (glog) log, ``outputs/pycolmap-<time>.<pid>``, started by the first stage
    that runs pycolmap.

    glog opens the file with the first message, so a run that skips every
    pycolmap stage writes no log (no-op reruns leave none behind); each stage
    that runs records in its info the log it wrote to.

    Creating it points pycolmap's log at ``outputs``; while it is open, pycolmap prints
    nothing on stderr (its errors included: the log holds them, and megaloc-sfm's own error
    line says what failed) unless ``verbose``, which prints every message there too. Leaving
    the ``with`` block (or :meth:`close`) gives the log back, error or not, and puts back
    the earlier ``pycolmap.logging.alsologtostderr`` and ``stderrthreshold``. glog cannot
    report where its log went before, so it goes back to stderr alone (as those two say),
    with no log file, nor glog's per-level files in ``$TMPDIR``.
    """

    def __init__(self, outputs: Path, verbose: bool = False) -> None:
        self.outputs = outputs
        self.before = set(outputs.glob(LOG_PREFIX + "*"))
        self.started = False
        self.closed = False
        # pycolmap's own messages, if any, go there too (the INFO file holds every level)
        self._stderr = PycolmapStderr(verbose, errors=False).__enter__()  # glog's files off
        pycolmap.logging.set_log_destination(pycolmap.logging.INFO, str(outputs / LOG_PREFIX))

    def __enter__(self) -> ColmapLog:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        """Close the log file and stop sending pycolmap's log to ``outputs`` (idempotent)."""
        if not self.closed:
            self.closed = True
            # "" is glog's "no file for this level": the file is flushed and closed
            try:
                pycolmap.logging.set_log_destination(pycolmap.logging.INFO, "")
            finally:
                self._stderr.__exit__(None, None, None)

    def wrap(self, body: Callable[[], dict[str, Any]]) -> Callable[[], dict[str, Any]]:
        """``body``, run with the log started, its info naming the log (``LOG_INFO``)."""

        def logged() -> dict[str, Any]:
            if not self.started:
                self.started = True
                pycolmap.logging.info(f"megaloc-sfm writing to {self.outputs}")
            info = body()
            return {**info, LOG_INFO: self.name()}

        return logged

    def name(self) -> str | None:
        """The log's file name: the newest one this run made, else this process's newest
        (glog keeps its file when the destination is set to the same prefix again)."""
        found = set(self.outputs.glob(LOG_PREFIX + "*")) - self.before
        found = found or set(self.outputs.glob(f"{LOG_PREFIX}*.{os.getpid()}"))
        return max(p.name for p in found) if found else None


def logs_built_with(run: Runner) -> dict[str, Any]:
    """summary.json's logs: ``pycolmap_logs`` (stage -> the log of the run that built it)
    and ``pycolmap_log``, the log of the run that built the model (else the newest stage)."""
    logs = {
        stage: run.state.data.get(stage, {}).get("info", {}).get(LOG_INFO)
        for stage in COLMAP_STAGES
    }
    built = [logs[s] for s in reversed(COLMAP_STAGES) if logs[s]]
    return {"pycolmap_log": built[0] if built else None, "pycolmap_logs": logs}
