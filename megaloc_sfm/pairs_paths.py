"""Where the pairs stage reads and writes, and what it refuses to write over.

A descriptor argument that is a folder stands for the extraction preset's file
in it; an output that is a folder gets the pairs preset's file name. A pairs
file never replaces a descriptor file: not one of the inputs (also through a
link), not a path named ``.h5``/``.hdf5``, not any existing HDF5 file; and an
existing file is replaced only with ``overwrite``. The CLI calls the same
checks, with its option names in the messages (``labels``).
"""

from __future__ import annotations

import logging
import os
from collections.abc import Iterable, Mapping
from pathlib import Path

from .extract_env import H5_SUFFIXES
from .pairs_conf import PairsError

logger = logging.getLogger(__name__)

#: how messages name the arguments of :func:`megaloc_sfm.pairs.run` (the CLI gives option names)
LABELS: dict[str, str] = {
    "descriptors": "descriptors",
    "db_descriptors": "db_descriptors",
    "output": "output",
    "overwrite": "overwrite=True",
    "image_dir": "image_dir",
    "image_list": "image_list",
    "min_score": "min_score",
}


def labels_for(given: Mapping[str, str] | None) -> dict[str, str]:
    """:data:`LABELS` with ``given`` over it; an unknown key is a programming error."""
    unknown = sorted(set(given or {}) - set(LABELS))
    if unknown:
        raise KeyError(f"unknown label(s) {', '.join(unknown)}; known: {', '.join(LABELS)}")
    return {**LABELS, **(given or {})}


def names_folder(path: str | Path) -> bool:
    """Whether ``path`` stands for a folder: an existing one, or a name ending with a separator."""
    raw = os.fspath(path)
    return raw.endswith(("/", os.sep)) or Path(raw).is_dir()


def resolve_output(path: str | Path, default_name: str, what: str = "pairs file") -> Path:
    """``path``, or ``path/default_name`` when it is an existing folder or ends with a separator.

    hloc passes export folders; this lets ``--output outputs/`` mean
    ``outputs/<default_name>`` (the folder is created when it is missing).
    """
    p = Path(path)
    if names_folder(path):
        p = p / default_name
        logger.info("%s %s is a folder: writing %s", what.capitalize(), os.fspath(path), p)
    return p


def resolve_descriptors(
    paths: Iterable[str | Path], default_name: str, *, must_exist: bool, label: str
) -> list[Path]:
    """Each path, a folder replaced by ``folder/default_name`` (the extraction preset's file).

    With ``must_exist`` a folder without that file is refused (PairsError naming
    ``label`` and the descriptor files the folder does hold).
    """
    out = []
    for given in paths:
        if not names_folder(given):
            out.append(Path(given))
            continue
        folder = Path(given)
        path = folder / default_name
        if must_exist and not path.is_file():
            found = sorted(p.name for p in folder.glob("*") if p.suffix.lower() in H5_SUFFIXES)
            shown = ", ".join(found[:5]) + (" ..." if len(found) > 5 else "")
            raise PairsError(
                f"{label} {os.fspath(given)} is a folder without {default_name}, the descriptor "
                "file a folder stands for; "
                + (f"give one of its files: {shown}" if found else "give a descriptor file")
            )
        logger.info("Descriptors %s is a folder: reading %s", os.fspath(given), path)
        out.append(path)
    return out


def is_hdf5(path: Path) -> bool:
    """Whether ``path`` is a readable file that HDF5 recognises (whatever its name)."""
    import h5py

    try:
        return path.is_file() and bool(h5py.is_hdf5(str(path)))
    except OSError:
        return False


def check_output(
    output: Path,
    descriptors: Iterable[str | Path | None],
    *,
    overwrite: bool,
    labels: Mapping[str, str] | None = None,
) -> None:
    """Refuse, before any work, a pairs ``output`` that would replace what it must not.

    That is a descriptor file (one of ``descriptors``, a name ending in .h5/.hdf5,
    or an existing file in HDF5 format, even with ``overwrite``), a folder, and an
    existing file without ``overwrite``. Raises PairsError.
    """
    lab = labels_for(labels)
    opt = lab["output"]
    if output.suffix.lower() in H5_SUFFIXES:
        raise PairsError(
            f"{opt} {output} ends in {output.suffix}: a pairs file is text, and HDF5 names "
            "are for descriptor files; give a .txt path"
        )
    real = os.path.realpath(output)
    for d in descriptors:
        if d is not None and os.path.realpath(d) == real:
            raise PairsError(f"{opt} {output} is the descriptor file {d}; give another {opt}")
    if output.is_dir():
        raise PairsError(f"{opt} {output} is a folder; give a pairs file path (.txt)")
    if is_hdf5(output):
        raise PairsError(
            f"{opt} {output} is an HDF5 file (descriptors?), not a pairs file: it is not "
            f"replaced, even with {lab['overwrite']}; give another {opt}"
        )
    if output.exists() and not overwrite:
        raise PairsError(f"pairs file {output} exists; pass {lab['overwrite']} or another {opt}")
