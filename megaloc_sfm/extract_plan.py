"""What a megaloc-extract run has left to do, known without the model.

:func:`plan` splits the names into changed, done and to-do from what the file
records; :func:`pending` reads that from the files; :func:`fold_left_journal`
first folds what a killed run journaled, so that it counts as done.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

from .extract_env import fingerprint
from .extract_io import DescriptorWriter, journal_dir
from .io.h5 import DescriptorFileError, list_names, read_attrs, read_dtypes, read_fingerprints

logger = logging.getLogger(__name__)


def plan(
    names: Sequence[str],
    done: set[str],
    recorded: Mapping[str, tuple[int, int]],
    current: Mapping[str, tuple[int, int]],
    foreign: set[str] | frozenset[str] = frozenset(),
) -> tuple[list[str], list[str], list[str]]:
    """``(changed, skipped, todo)``: names whose file changed, names done, names to extract.

    A name without a recorded fingerprint (older files) counts as unchanged, unless it
    is in ``foreign`` (:func:`foreign_entries`: written by another tool), which is
    described again.
    """
    changed = [
        n
        for n in names
        if n in done and (n in foreign or recorded.get(n, current[n]) != current[n])
    ]
    redo = set(changed)
    skipped = [n for n in names if n in done and n not in redo]
    todo = [n for n in names if n not in done or n in redo]
    return changed, skipped, todo


def foreign_entries(
    path: Path, done: set[str], recorded: Mapping[str, tuple[int, int]]
) -> set[str]:
    """Entries of ``path`` that another tool wrote: no source fingerprint, and stored in
    another dtype than the file says (hloc's extract_features appends float16 entries
    to a float32 file of the same name). Entries of older megaloc_sfm files, which carry
    no fingerprint either but have the file's dtype, are not foreign.
    """
    lacking = sorted(n for n in done if n not in recorded)
    if not lacking or not path.is_file():
        return set()
    want = str(read_attrs(path).get("dtype") or "")
    if not want:
        return set()
    found = {n: dt for n, dt in read_dtypes(path, lacking).items() if dt != want}
    if found:
        logger.warning(
            "%d entr(ies) of %s are %s without a source fingerprint, unlike the file (%s): "
            "written by another tool (e.g. hloc), they are described again: %s",
            len(found),
            path,
            "/".join(sorted(set(found.values()))),
            want,
            ", ".join(sorted(found)[:5]) + (" ..." if len(found) > 5 else ""),
        )
    return set(found)


def pending(
    output: str | Path,
    image_dir: str | Path,
    names: Sequence[str],
    merged: str | Path | None = None,
    current: Mapping[str, tuple[int, int]] | None = None,
) -> list[str]:
    """The ``names`` that a run into ``output`` would extract: missing, or changed since.

    Read without the model or a lock (files written meanwhile are not seen); a journal
    left by an interrupted run, or a file that cannot be read, gives every name. With
    ``merged`` (a torchrun rank's earlier merged file), its names count as done too.
    ``current``: the images' fingerprints when the caller has them (else read here).
    """
    output, image_dir = Path(output), Path(image_dir)
    files = [f for f in (Path(merged) if merged else None, output) if f is not None and f.is_file()]
    if not files or journal_dir(output).exists():
        return list(names)
    done: set[str] = set()
    recorded: dict[str, tuple[int, int]] = {}
    try:
        for f in files:  # the output's entries last: they are the newer
            done |= set(list_names(f))
            recorded.update(read_fingerprints(f))
    except DescriptorFileError:
        return list(names)  # the writer reports it
    if current is None:
        current = {n: fingerprint(image_dir / n) for n in names}
    return plan(names, done, recorded, current, foreign_entries(output, done, recorded))[2]


def fold_left_journal(output: Path) -> None:
    """Fold what an interrupted run journaled into ``output``, without the model.

    The journal's own ``meta.json`` (the interrupted run's attributes) is used, so the
    file is what that run would have made; a journal without readable meta is left
    to :class:`DescriptorWriter` (which redoes it). A live writer's lock raises
    FileBusyError.
    """
    meta = journal_dir(output) / "meta.json"
    try:
        attrs = json.loads(meta.read_text())
    except (OSError, ValueError):
        return
    if not isinstance(attrs, dict):
        return
    writer = DescriptorWriter(output, attrs)
    writer.open()
    writer.close()
    logger.info("folded the journal an interrupted run left into %s", output)
