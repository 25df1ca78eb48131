"""The lock of a megaloc-sfm outputs folder: one writer at a time, no writer while localizing.

megaloc-sfm holds an exclusive ``flock`` on ``OUTPUTS/.megaloc-sfm.lock`` for its
whole run; megaloc-localize and megaloc-extend hold a shared one on the folder of
their reference while they read it. The lock belongs to the process: a killed run's lock goes
with it, and the file that is left is only a name to lock (it is never removed,
since removing it would let two runs lock two different files of that name).
A forked child (a DataLoader worker) gives up its copy of the lock at once,
so that a killed run's orphaned workers cannot keep the next run out.
"""

from __future__ import annotations

import contextlib
import logging
import os
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO

from ..errors import UserError

try:
    import fcntl
except ImportError:  # not POSIX (Windows): nothing is locked, with a warning
    fcntl = None  # type: ignore[assignment]

logger = logging.getLogger(__name__)

LOCK_NAME = ".megaloc-sfm.lock"

_HELD: set[int] = set()  # descriptors of the locks this process holds


class FolderBusyError(UserError):
    """An outputs folder that another megaloc-sfm (or megaloc-localize) is using."""


def lock_file(folder: Path) -> Path:
    """The lock file of an outputs folder."""
    return Path(folder) / LOCK_NAME


def _drop_in_child() -> None:
    """In a forked child: point the inherited lock descriptors at /dev/null.

    The descriptor numbers stay valid (a later close of the copied file object is
    harmless), but the child no longer shares the parent's lock.
    """
    if not _HELD:
        return
    null = os.open(os.devnull, os.O_RDONLY)
    try:
        for fd in list(_HELD):
            with contextlib.suppress(OSError):
                os.dup2(null, fd, inheritable=False)
    finally:
        os.close(null)
    _HELD.clear()


if hasattr(os, "register_at_fork"):
    os.register_at_fork(after_in_child=_drop_in_child)


def _try_lock(f: IO[bytes], shared: bool) -> bool:
    """A non-blocking ``flock`` on ``f``; False when another process holds a conflicting one."""
    if fcntl is None:  # not POSIX
        return True  # type: ignore[unreachable]  # fcntl is None on Windows only
    try:
        fcntl.flock(f.fileno(), (fcntl.LOCK_SH if shared else fcntl.LOCK_EX) | fcntl.LOCK_NB)
    except BlockingIOError:
        return False
    return True


def _held_by_readers(path: Path) -> bool:
    """Whether the lock on ``path`` that refused an exclusive lock is only shared ones."""
    with open(path, "rb") as probe:
        return _try_lock(probe, shared=True)


@contextlib.contextmanager
def _holding(f: IO[bytes]) -> Iterator[None]:
    """Keep ``f``'s lock until the block ends (then close it, which releases it)."""
    _HELD.add(f.fileno())
    try:
        yield
    finally:
        _HELD.discard(f.fileno())
        f.close()


@contextlib.contextmanager
def hold_outputs(folder: Path, writer: str = "megaloc-sfm") -> Iterator[Path]:
    """Hold the exclusive lock of the (existing) outputs ``folder`` for the block
    (``writer``: the command that writes such folders, as a refusal names the other one).

    Raises:
        FolderBusyError: another megaloc-sfm writes the folder, or a
            megaloc-localize reads the model in it.
    """
    path = lock_file(folder)
    if fcntl is None:
        logger.warning(  # type: ignore[unreachable]  # fcntl is None on Windows only
            "no file locks here (fcntl): run one megaloc-sfm in %s at a time", folder
        )
    f = open(path, "ab")  # noqa: SIM115 - closed by _holding
    if not _try_lock(f, shared=False):
        f.close()
        readers = _held_by_readers(path)
        who = (
            "a megaloc-localize (or megaloc-extend) is reading"
            if readers
            else f"another {writer} is writing"
        )
        raise FolderBusyError(
            f"{who} {folder} (lock {path}); wait for it to finish or choose another --outputs"
        )
    with _holding(f):
        yield path


def _lockable(folders: Iterable[Path]) -> list[Path]:
    """The lock files of ``folders`` that exist (megaloc-sfm outputs folders), once each."""
    seen: dict[str, Path] = {}
    for folder in folders:
        path = lock_file(folder)
        if path.is_file():
            seen.setdefault(os.path.realpath(path), path)
    return list(seen.values())


@contextlib.contextmanager
def reading_outputs(
    folders: Iterable[Path], option: str = "--reference", command: str = "megaloc-localize"
) -> Iterator[None]:
    """Hold a shared lock on each of ``folders`` that is a megaloc-sfm outputs folder.

    Folders without a lock file are left alone (nothing is written in them).

    Raises:
        FolderBusyError: a megaloc-sfm run is writing one of them.
    """
    with contextlib.ExitStack() as stack:
        for path in _lockable(folders):
            try:
                f = open(path, "rb")  # noqa: SIM115 - closed by _holding
            except OSError as err:  # unreadable: a lock that cannot be taken is not waited for
                logger.debug("cannot open %s (%s): not locked", path, err)
                continue
            if not _try_lock(f, shared=True):
                f.close()
                raise FolderBusyError(
                    f"megaloc-sfm is writing {path.parent}, the folder of {option} (lock {path}); "
                    f"wait for it to finish, then run {command} again"
                )
            stack.enter_context(_holding(f))
        yield
