"""Which stages are done: input fingerprints in a small JSON file beside the outputs.

A stage is skipped when its outputs exist and its fingerprint (a hash of the
stage settings and of every input file's size and mtime, never its path: the same
files given by another spelling, or the folder moved, change nothing) equals the
one recorded when it last finished. A stage that reruns makes the later ones rerun,
because their inputs (its outputs) change.

A stage is recorded as *started*, with the files it owns, before it writes
them, and as finished (with its fingerprint) only after it returns: after an
interruption a rerun knows those partial files are its own and redoes the stage.
The files a stage owns accumulate: one it wrote under earlier settings (e.g. the
pairs file of another retrieval) stays its own.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

STATE_NAME = "stages.json"
NOTES = "_notes"  # the stages.json entry of what is no stage
WRITER = "writer"  # the note of the command that writes the folder (none: megaloc-sfm)


def file_signature(path: Path) -> list[Any]:
    """``[size, mtime_ns]`` of a file, or ``[None, None]`` when it is missing.

    The path itself is left out: a file is the same whichever way it is spelled.
    """
    try:
        st = Path(path).stat()
    except FileNotFoundError:
        return [None, None]
    return [st.st_size, st.st_mtime_ns]


def fingerprint(conf: Mapping[str, Any], files: Iterable[Path] = ()) -> str:
    """SHA-1 of the settings (JSON, sorted keys) and the signatures of ``files``, in order."""
    blob = json.dumps(
        {"conf": conf, "files": [file_signature(Path(f)) for f in files]},
        sort_keys=True,
        default=str,
    )
    return hashlib.sha1(blob.encode()).hexdigest()


class StageState:
    """The ``stages.json`` record of started and finished stages in one output folder."""

    def __init__(self, folder: Path) -> None:
        self.path = Path(folder) / STATE_NAME
        self.data: dict[str, dict[str, Any]] = self._read(warn=True)

    def _read(self, warn: bool = False) -> dict[str, dict[str, Any]]:
        """The record in the file ({} when missing or unreadable)."""
        if not self.path.is_file():
            return {}
        try:
            data = json.loads(self.path.read_text(encoding="utf-8-sig"))
        except (OSError, ValueError):  # JSONDecodeError, UnicodeDecodeError
            data = None
        if not isinstance(data, dict):
            if warn:
                logger.warning("ignoring unreadable %s; every stage will rerun", self.path)
            return {}
        return data

    def changed(self) -> bool:
        """Whether the file no longer holds what this record read or wrote last (another
        run wrote it since)."""
        return self._read() != self.data

    def is_done(self, stage: str, key: str, outputs: Iterable[Path]) -> bool:
        """True when ``stage`` finished with fingerprint ``key`` and its outputs still exist."""
        entry = self.data.get(stage)
        return bool(
            entry
            and not entry.get("started")
            and entry.get("key") == key
            and all(Path(p).exists() for p in outputs)
        )

    def why_redone(self, stage: str, key: str, outputs: Iterable[Path]) -> str:
        """Why a recorded ``stage`` that :meth:`is_done` refuses runs again ("" when no run
        recorded it)."""
        entry = self.data.get(stage)
        if not entry:
            return ""
        if entry.get("started"):
            return "an earlier run was cut short in it"
        if entry.get("key") != key:
            return "its settings or inputs changed since it was built"
        missing = [Path(p).name for p in outputs if not Path(p).exists()]
        return f"{', '.join(missing)} missing" if missing else ""

    def owns(self, stage: str, path: Path) -> bool:
        """True when a run recorded ``path`` (a file in this folder) as written by ``stage``.

        Records from before ownership was kept (no ``owns`` list) cover every file.
        """
        entry = self.data.get(stage)
        if entry is None:
            return False
        owned = entry.get("owns")
        return owned is None or Path(path).name in owned

    def _owned(self, stage: str, owns: Iterable[Path]) -> list[str]:
        """``owns`` (names) with every file that ``stage`` was recorded to own before."""
        before = self.data.get(stage, {}).get("owns") or []
        return sorted({*before, *(Path(p).name for p in owns)})

    def start(self, stage: str, owns: Iterable[Path]) -> None:
        """Record that ``stage`` is about to write ``owns`` (before it writes anything).

        The record is not "done": a rerun redoes the stage. The ``info`` of the
        last finished run is kept (a stage may compare its settings with it), and
        so are the files the stage owned before.
        """
        info = dict(self.data.get(stage, {}).get("info", {}))
        self.data[stage] = {"started": True, "owns": self._owned(stage, owns)}
        if info:
            self.data[stage]["info"] = info
        self._write()

    def mark(self, stage: str, key: str, owns: Iterable[Path] | None = None, **info: Any) -> None:
        """Record that ``stage`` finished (written at once, atomically)."""
        entry: dict[str, Any] = {"key": key, **info}
        if owns is not None or self.data.get(stage, {}).get("owns") is not None:
            entry["owns"] = self._owned(stage, owns or [])
        self.data[stage] = entry
        self._write()

    def note(self, name: str) -> dict[str, Any]:
        """A value remembered between runs that is no stage (e.g. the weights' SHA-256)."""
        return dict(self.data.get(NOTES, {}).get(name) or {})

    def writer(self) -> str | None:
        """The command that wrote the folder: its WRITER note; a record without one is
        megaloc-sfm's, but for a pairs stage that owns ``pairs-extend.txt`` (megaloc-extend's
        first version, before the note); None for a folder no run recorded."""
        if not self.data:
            return None
        noted = self.note(WRITER).get("command")
        if noted:
            return str(noted)
        owned = self.data.get("pairs", {}).get("owns") or []
        return "megaloc-extend" if "pairs-extend.txt" in owned else "megaloc-sfm"

    def drop_other_writer(self, writer: str) -> None:
        """Make the folder ``writer``'s: the pairs files another command's pairs stage wrote
        are removed with its record (the other stages' files are replaced by the run)."""
        if self.writer() in (None, writer):
            return
        for name in self.data.get("pairs", {}).get("owns") or []:
            (self.path.parent / name).unlink(missing_ok=True)
        self.forget("pairs")
        self.set_note(WRITER, {"command": writer})

    def set_note(self, name: str, value: Mapping[str, Any]) -> None:
        notes = self.data.setdefault(NOTES, {})
        if notes.get(name) != dict(value):
            notes[name] = dict(value)
            self._write()

    def forget(self, stage: str) -> None:
        """Drop the record of ``stage``."""
        if self.data.pop(stage, None) is not None:
            self._write()

    def clear_leftovers(self) -> None:
        """Remove the temporary files of killed writers (call with the folder locked)."""
        for tmp in self.path.parent.glob(f"{self.path.name}*.tmp"):
            tmp.unlink(missing_ok=True)

    def _write(self) -> None:
        """Write the record atomically, through a temporary file of this process's own."""
        self.path.parent.mkdir(parents=True, exist_ok=True)
        tmp = self.path.with_name(f"{self.path.name}.{os.getpid()}.tmp")
        try:
            tmp.write_text(json.dumps(self.data, indent=2, sort_keys=True), encoding="utf-8")
            tmp.replace(self.path)
        finally:
            tmp.unlink(missing_ok=True)
