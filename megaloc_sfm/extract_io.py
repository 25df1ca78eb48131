"""Crash-safe, resumable writing of descriptor files.

HDF5 files are not safe against a kill in the middle of a write (the file can
be left unreadable), so the descriptor file is never written in place:

1. Each finished batch goes to a journal file ``FILE.h5.partial/batch-NNNNNNNN.npz``,
   written under a temporary name, flushed to disk and renamed (an atomic step),
   so a journal file is either complete or absent.
2. Journals are *folded* into the HDF5 file by copying it to
   ``FILE.h5.partial/fold.h5.tmp``, adding the journals' entries there and
   ``os.replace``-ing the copy onto ``FILE.h5``; only then are the journals deleted. A kill
   at any step leaves the old or the new file, plus journals that are folded again. A journal
   entry replaces the file's entry of its name (an image changed since it was extracted);
   each carries its source file's fingerprint (``source_size``, ``source_mtime_ns``).
3. Folding happens at the start of a resumed run, at the end of a run, and
   whenever the journal holds at least ``max(fold_every, entries in FILE.h5)``
   descriptors (the geometric rule keeps the total copying within about twice
   the file's final size).

``FILE.h5.partial/meta.json`` records the attributes of the run that started
the journal (a run with other weights or preprocessing is refused even before
anything was folded); ``FILE.h5.partial/lock`` keeps two runs from writing the
same file at once (where the system has ``fcntl``).
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import shutil
import zipfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .config import ConfigError
from .errors import UserError
from .extract_presets import LATER_KEYS
from .io.h5 import (
    FINGERPRINT_KEYS,
    DescriptorFileError,
    list_names,
    read_attrs,
    write_attrs,
    write_entries,
)
from .io.space import check_free_space

logger = logging.getLogger(__name__)

JOURNAL_SUFFIX = ".partial"
#: attributes that must agree for descriptors to share a file
COMPAT_KEYS = ("model", "descriptor_dim", "weights", "preprocessing")
#: attributes whose values are joined (``"bf16,fp32"``) when runs differ
UNION_KEYS = ("precision", "dtype")
#: what to do about a descriptor file that cannot take new descriptors
HINT = (
    "Delete it, start it anew with megaloc-extract --overwrite, or choose another descriptor file."
)


class IncompatibleFileError(UserError, ValueError):
    """An existing descriptor file made with other weights, model or preprocessing."""


class FileBusyError(UserError, RuntimeError):
    """Another process is writing the same descriptor file."""


def journal_dir(output: Path) -> Path:
    """``FILE.h5`` -> ``FILE.h5.partial`` (the journal of an unfinished run)."""
    return output.with_name(output.name + JOURNAL_SUFFIX)


def shard_path(output: Path, rank: int, world_size: int) -> Path:
    """The shard written by one process: ``dir/FILE.h5`` -> ``dir/FILE.rank{r}-of-{w}.h5``."""
    return output.with_name(f"{output.stem}.rank{rank}-of-{world_size}{output.suffix}")


def differences(
    old: dict[str, Any], new: dict[str, Any], labels: tuple[str, str] = ("in the file", "now")
) -> list[str]:
    """The settings of ``COMPAT_KEYS`` on which two attribute sets disagree, described
    (``labels`` name the two sides); weights by SHA-256 when both have one, else by name."""
    lo, ln = labels
    out = []
    for key in COMPAT_KEYS:
        if key == "weights":
            a, b = old.get("weights_sha256") or "", new.get("weights_sha256") or ""
            if a and b:
                if a != b:
                    out.append(
                        f"weights: sha256 {a[:12]}... ({old.get('weights')}) {lo}, "
                        f"{b[:12]}... ({new.get('weights')}) {ln}"
                    )
                continue
            if not new.get("weights") or not old.get("weights"):
                continue
        a, b = old.get(key), new.get(key)
        if str(a) == str(b):
            continue
        if key == "preprocessing":
            try:
                pa, pb = json.loads(a), json.loads(b)  # type: ignore[arg-type]  # None: TypeError
            except (TypeError, ValueError):
                pa = pb = None
            if isinstance(pa, dict) and isinstance(pb, dict):
                pa, pb = ({**LATER_KEYS, **d} for d in (pa, pb))  # keys left out at default
                out.extend(
                    f"preprocessing.{k}: {pa.get(k)} {lo}, {pb.get(k)} {ln}"
                    for k in sorted(set(pa) | set(pb))
                    if pa.get(k) != pb.get(k)
                )
                continue
        out.append(f"{key}: {a} {lo}, {b} {ln}")
    return out


def check_compatible(path: Path, old: dict[str, Any], new: dict[str, Any], hint: str) -> None:
    """Raise IncompatibleFileError naming ``path`` and each differing setting."""
    diff = differences(old, new)
    if diff:
        raise IncompatibleFileError(
            f"{path} was made with other settings, so new descriptors cannot be added to it: "
            + "; ".join(diff)
            + f". {hint}"
        )


def merge_attrs(old: dict[str, Any], new: dict[str, Any]) -> dict[str, Any]:
    """``new`` over ``old``, with the ``UNION_KEYS`` values of both kept."""
    out = {**old, **new}
    for key in UNION_KEYS:
        vals = {v for d in (old, new) for v in str(d.get(key) or "").split(",") if v}
        if vals:
            out[key] = ",".join(sorted(vals))
    return out


def _read_journal(
    path: Path,
) -> tuple[list[str], np.ndarray, np.ndarray, dict[str, np.ndarray] | None]:
    """One journal file: ``(names, descriptors [B, D], image_sizes [B, 2], fingerprints)``."""
    with np.load(path, allow_pickle=False) as z:
        names = [str(n) for n in z["names"]]
        extra = None
        if "fingerprints" in z.files:
            fp = z["fingerprints"]
            extra = {k: fp[:, i] for i, k in enumerate(FINGERPRINT_KEYS)}
        return names, z["descriptors"], z["image_sizes"], extra


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _atomic_bytes(path: Path, write) -> None:
    tmp = path.with_name(path.name + ".tmp")
    with open(tmp, "wb") as f:
        write(f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


class DescriptorWriter:
    """Resumable writer of one descriptor file (see the module docstring).

    Usage: ``done = writer.open()``, then ``writer.add(...)`` per batch and
    ``writer.close()`` (also after an error: it folds what was finished).

    Args:
        output: the HDF5 file.
        attrs: file attributes of this run (model, weights, preprocessing, ...).
        fold_every: journal size (descriptors) that triggers a fold, at least.
        hint: what the user can do when the file is incompatible.
        overwrite: start the file anew: once the lock is held, the file and any
            journal of an earlier run are deleted (``--overwrite``).
    """

    def __init__(
        self,
        output: Path,
        attrs: dict[str, Any],
        *,
        fold_every: int = 2048,
        hint: str = HINT,
        overwrite: bool = False,
    ) -> None:
        self.output = Path(output)
        self.overwrite = overwrite
        self.attrs = dict(attrs)
        if isinstance(fold_every, bool) or not isinstance(fold_every, int) or fold_every < 1:
            raise ConfigError(f"fold_every must be an integer >= 1, not {fold_every!r}")
        self.fold_every = fold_every
        self.hint = hint
        self.dir = journal_dir(self.output)
        self._lock: Any = None
        self._pending = 0
        self._in_file = 0
        self._seq = 0

    # -- life cycle ------------------------------------------------------------------------------

    def open(self) -> set[str]:
        """Lock, check compatibility, fold a previous run's journal; return the names done."""
        created = not self.dir.exists()
        self.dir.mkdir(parents=True, exist_ok=True)
        try:
            return self._open()
        except BaseException:
            self._release_lock()
            if created:  # leave no trace of a refused run
                shutil.rmtree(self.dir, ignore_errors=True)
            raise

    def _open(self) -> set[str]:
        self._acquire_lock()
        meta = self.dir / "meta.json"
        if self.overwrite:  # only now: a running writer's lock makes --overwrite wait its turn
            self.output.unlink(missing_ok=True)
            for old in self.dir.iterdir():
                if old.name != "lock":
                    old.unlink()
        if self.output.exists():
            try:
                existing = read_attrs(self.output)
            except DescriptorFileError as err:
                raise DescriptorFileError(
                    f"{self.output} exists but is not a readable HDF5 file "
                    f"({err.__cause__ or err}). {self.hint}"
                ) from err
            check_compatible(self.output, existing, self.attrs, self.hint)
        if meta.exists():
            try:
                recorded = json.loads(meta.read_text())
            except ValueError:
                recorded = None
            if recorded is not None:
                check_compatible(self.output, recorded, self.attrs, self.hint)
        for stale in self.dir.glob("*.tmp"):
            stale.unlink()
        _atomic_bytes(meta, lambda f: f.write(json.dumps(self.attrs).encode()))
        self.fold()
        done = set(list_names(self.output)) if self.output.exists() else set()
        self._in_file = len(done)
        return done

    def add(
        self,
        names: Sequence[str],
        descriptors: np.ndarray,
        image_sizes: np.ndarray,
        fingerprints: np.ndarray | None = None,
    ) -> None:
        """Journal one batch: ``descriptors [B, D]``, ``image_sizes [B, 2]`` (w, h).

        ``fingerprints [B, 2]`` int64: ``(size, mtime_ns)`` of each source file, or None.
        Names already in the file get their entry replaced at the next fold.
        """
        if not len(names):
            return
        self._seq += 1
        path = self.dir / f"batch-{self._seq:08d}.npz"
        arrays: dict[str, Any] = {  # Any: numpy's savez stub types **kwds against allow_pickle
            "names": np.array(list(names), dtype=str),
            "descriptors": np.asarray(descriptors),
            "image_sizes": np.asarray(image_sizes, dtype=np.int64),
        }
        if fingerprints is not None:
            arrays["fingerprints"] = np.asarray(fingerprints, dtype=np.int64).reshape(-1, 2)
        _atomic_bytes(path, lambda f: np.savez(f, **arrays))
        self._pending += len(names)
        if self._pending >= max(self.fold_every, self._in_file):
            self.fold()

    def close(self) -> None:
        """Fold the journal into the file, remove the journal and release the lock."""
        try:
            if self._lock is not None:
                self.fold()
                if not list(self.dir.glob("batch-*.npz")):
                    shutil.rmtree(self.dir, ignore_errors=True)
        finally:
            self._release_lock()

    # -- folding ---------------------------------------------------------------------------------

    def _journals(self) -> list[Path]:
        return sorted(self.dir.glob("batch-*.npz"))

    def fold(self) -> int:
        """Move every journal's entries into the HDF5 file (atomically). Returns entries added."""
        journals = self._journals()
        if journals:
            self._seq = max(self._seq, int(journals[-1].stem.split("-")[1]))
        if not journals and self.output.exists():
            return 0
        tmp = self.dir / "fold.h5.tmp"
        # the copy, the journals' entries and HDF5's per-entry overhead (about 3 KB)
        size = self.output.stat().st_size if self.output.exists() else 0
        journaled = sum(j.stat().st_size for j in journals)
        check_free_space(self.dir, size + journaled * 3 // 2, f"folding into {self.output}")
        if self.output.exists():
            shutil.copyfile(self.output, tmp)
            old = read_attrs(self.output)
        else:
            tmp.unlink(missing_ok=True)
            old = {}
        added = 0
        with h5py.File(tmp, "a") as fd:
            write_attrs(fd, merge_attrs(old, self.attrs))
            for j in journals:
                try:
                    names, desc, sizes, extra = _read_journal(j)
                except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile) as err:
                    logger.warning("unreadable journal %s (%s); its images are redone", j, err)
                    continue
                # a write error (disk full, ...) is not caught: the journal stays for the next run
                added += write_entries(fd, names, desc, sizes, replace=True, group_attrs=extra)
        with open(tmp, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp, self.output)
        _fsync_dir(self.output.parent)
        for j in journals:
            j.unlink(missing_ok=True)
        self._in_file += added
        self._pending = 0
        if added:
            logger.debug("folded %d descriptors into %s", added, self.output)
        return added

    # -- locking ---------------------------------------------------------------------------------

    def _acquire_lock(self) -> None:
        f = open(self.dir / "lock", "a+")  # noqa: SIM115 - held for the writer's lifetime
        try:
            import fcntl
        except ImportError:  # not POSIX (Windows): the writer works, unlocked
            logger.warning("no file locks here (fcntl): one writer of %s at a time", self.output)
            self._lock = f
            return
        try:
            fcntl.flock(f.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError as err:
            f.close()
            raise FileBusyError(
                f"another process is writing {self.output} (lock {self.dir / 'lock'}); wait for "
                "it to finish or choose another --output"
            ) from err
        self._lock = f
        _HELD_LOCKS.add(f.fileno())

    def _release_lock(self) -> None:
        if self._lock is not None:
            _HELD_LOCKS.discard(self._lock.fileno())
            self._lock.close()
            self._lock = None


_HELD_LOCKS: set[int] = set()  # our locks' descriptors; forked children (workers) close them


def release_inherited_locks() -> None:
    """In a forked child: close the inherited lock descriptors (the parent keeps its lock)."""
    for fd in list(_HELD_LOCKS):
        with contextlib.suppress(OSError):
            os.close(fd)
    _HELD_LOCKS.clear()


def precheck(output: Path, attrs: dict[str, Any], hint: str = HINT) -> None:
    """Refuse early (before the model is loaded) a file or journal made with other settings.

    Only what is readable is checked (an unreadable file is refused by
    :meth:`DescriptorWriter.open`); weights are compared only if ``attrs`` has them.
    """
    if output.is_file():
        with contextlib.suppress(DescriptorFileError):
            check_compatible(output, read_attrs(output), attrs, hint)
    meta = journal_dir(output) / "meta.json"
    if meta.is_file():
        try:
            old = json.loads(meta.read_text())
        except (OSError, ValueError):
            return
        if isinstance(old, dict):
            check_compatible(output, old, attrs, hint)
