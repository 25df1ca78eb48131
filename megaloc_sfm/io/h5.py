"""The descriptor file layout, exactly as hloc reads and writes it.

One HDF5 group per image name (a relative posix path; a ``/`` in the name makes
nested groups), holding the dataset ``global_descriptor`` of shape ``(D,)``
(float32, or float16 with ``as_half``) and ``image_size`` = ``[w, h]`` of the
original image. File-level attributes record the model, the weights and the
preprocessing (see ``megaloc_sfm.extract``).
"""

from __future__ import annotations

from collections.abc import Iterable, Sequence
from pathlib import Path

import h5py
import numpy as np

from ..errors import UserError

DESCRIPTOR_KEY = "global_descriptor"


class DescriptorFileError(UserError, ValueError):
    """A descriptor file that is missing, unreadable or lacks requested names."""


def _open(path: Path) -> h5py.File:
    if not path.is_file():
        raise DescriptorFileError(f"descriptor file not found: {path}")
    try:
        return h5py.File(str(path), "r", libver="latest")
    except OSError as err:
        raise DescriptorFileError(
            f"cannot read descriptor file {path} ({err}); delete it or pass another --descriptors"
        ) from err


def list_names(path: str | Path, key: str = DESCRIPTOR_KEY) -> list[str]:
    """Names of the images that have ``key`` in the file, sorted (hloc's ``visititems`` walk)."""
    names: list[str] = []

    def visit(name: str, obj: h5py.HLObject) -> None:
        if isinstance(obj, h5py.Dataset) and name.rsplit("/", 1)[-1] == key:
            names.append(obj.parent.name.strip("/"))

    with _open(Path(path)) as fd:
        fd.visititems(visit)
    return sorted(set(names))


def read_attrs(path: str | Path) -> dict:
    """File-level attributes (model, weights, preprocessing) as a plain dict."""
    with _open(Path(path)) as fd:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in fd.attrs.items()}


def read_descriptors(
    paths: str | Path | Sequence[str | Path],
    names: Iterable[str] | None = None,
    key: str = DESCRIPTOR_KEY,
) -> tuple[list[str], np.ndarray]:
    """Read descriptors from one or several files as one collection.

    Args:
        paths: one file or a list of files (e.g. shards); a name found in
            several files is taken from the first.
        names: the names to read, in this order; None reads every name, sorted.
    Returns:
        ``(names, descriptors)`` with descriptors float32 ``[N, D]``.
    """
    files = [Path(paths)] if isinstance(paths, str | Path) else [Path(p) for p in paths]
    where: dict[str, Path] = {}
    for f in files:
        for n in list_names(f, key):
            where.setdefault(n, f)
    if names is None:
        wanted = sorted(where)
    else:
        wanted = list(names)
        missing = [n for n in wanted if n not in where]
        if missing:
            shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
            raise DescriptorFileError(
                f"{len(missing)} image(s) have no descriptor in {', '.join(map(str, files))}: {shown}"
            )
    if not wanted:
        return [], np.zeros((0, 0), np.float32)
    out: np.ndarray | None = None
    by_file: dict[Path, list[int]] = {}
    for i, n in enumerate(wanted):
        by_file.setdefault(where[n], []).append(i)
    for f, idx in by_file.items():
        with _open(f) as fd:
            for i in idx:
                vec = fd[wanted[i]][key][()]
                if out is None:
                    out = np.empty((len(wanted), vec.shape[-1]), np.float32)
                out[i] = vec
    assert out is not None
    return wanted, out
