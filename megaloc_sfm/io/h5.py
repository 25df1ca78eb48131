"""The descriptor file layout, exactly as hloc reads and writes it.

One HDF5 group per image name (a relative posix path; a ``/`` in the name makes
nested groups), holding the dataset ``global_descriptor`` of shape ``(D,)``
(float32, or float16 with ``as_half``) and ``image_size`` = ``[w, h]`` of the
original image. File-level attributes record the model, the weights and the
preprocessing (see ``megaloc_sfm.extract``).

Each image group may also carry the attributes ``source_size`` (bytes) and
``source_mtime_ns`` of the image file its descriptor was computed from (a
fingerprint; hloc ignores attributes, so the layout stays hloc-readable).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import h5py
import numpy as np

from ..errors import UserError

DESCRIPTOR_KEY = "global_descriptor"
#: group attributes fingerprinting the source image of a descriptor
FINGERPRINT_KEYS = ("source_size", "source_mtime_ns")


class DescriptorFileError(UserError, ValueError):
    """A descriptor file that is missing, unreadable or lacks requested names."""


def _open(path: Path) -> h5py.File:
    if not path.is_file():
        raise DescriptorFileError(f"descriptor file not found: {path}")
    try:
        return h5py.File(str(path), "r", libver="latest")
    except OSError as err:
        raise DescriptorFileError(
            f"cannot read descriptor file {path} ({err}): it is not a readable HDF5 file "
            "(truncated, or another format); recreate it or give another file"
        ) from err


def list_names(path: str | Path, key: str = DESCRIPTOR_KEY) -> list[str]:
    """Names of the images that have ``key`` in the file, sorted (hloc's ``visititems`` walk)."""
    names: list[str] = []
    tail = ("/" + key).encode()

    # h5o.visit with object info: the same walk as hloc's visititems, without
    # creating a Python object (and a File) per node, which is ~5x slower
    undecodable: list[bytes] = []

    def visit(name: bytes, info: h5py.h5o.ObjInfo) -> None:
        if info.type == h5py.h5o.TYPE_DATASET and name.endswith(tail):
            try:
                names.append(name[: -len(tail)].decode())
            except UnicodeDecodeError:
                undecodable.append(name[: -len(tail)])

    with _open(Path(path)) as fd:
        h5py.h5o.visit(fd.id, visit, info=True)
    if undecodable:
        shown = ", ".join(repr(n) for n in undecodable[:3])
        raise DescriptorFileError(
            f"{path} holds {len(undecodable)} entry name(s) that are not UTF-8 ({shown}); "
            "image names must be UTF-8 text: rename those images and describe them again"
        )
    return sorted(set(names))


def read_attrs(path: str | Path) -> dict:
    """File-level attributes (model, weights, preprocessing) as a plain dict."""
    with _open(Path(path)) as fd:
        return {k: (v.decode() if isinstance(v, bytes) else v) for k, v in fd.attrs.items()}


def read_fingerprints(path: str | Path, key: str = DESCRIPTOR_KEY) -> dict[str, tuple[int, int]]:
    """``name -> (source_size, source_mtime_ns)`` for the entries that record them.

    Entries written without a fingerprint (older files, other tools) are left out.
    """
    out: dict[str, tuple[int, int]] = {}
    names = list_names(path, key)
    with _open(Path(path)) as fd:
        for n in names:
            a = fd[n].attrs
            if all(k in a for k in FINGERPRINT_KEYS):
                out[n] = (int(a[FINGERPRINT_KEYS[0]]), int(a[FINGERPRINT_KEYS[1]]))
    return out


def read_dtypes(
    path: str | Path, names: Iterable[str], key: str = DESCRIPTOR_KEY
) -> dict[str, str]:
    """``name -> dtype`` (e.g. ``"float32"``) of the ``key`` dataset of each entry of ``names``."""
    with _open(Path(path)) as fd:
        return {n: str(fd[n][key].dtype) for n in names if n in fd and key in fd[n]}


def read_descriptors(
    paths: str | Path | Sequence[str | Path],
    names: Iterable[str] | None = None,
    key: str = DESCRIPTOR_KEY,
) -> tuple[list[str], np.ndarray]:
    """Read descriptors from one or several files as one collection.

    Args:
        paths: one file or a list of files (e.g. shards); a name found in
            several files must have the same descriptor in each (see
            :func:`_check_copies`).
        names: the names to read, in this order; None reads every name, sorted.
    Returns:
        ``(names, descriptors)`` with descriptors float32 ``[N, D]``.
    """
    files = [Path(paths)] if isinstance(paths, str | Path) else [Path(p) for p in paths]
    where: dict[str, Path] = {}
    copies: dict[str, list[Path]] = {}  # names found again in later files
    for f in files:
        for n in list_names(f, key):
            if where.setdefault(n, f) != f:
                copies.setdefault(n, []).append(f)
    if names is None:
        wanted = sorted(where)
    else:
        wanted = list(names)
        missing = [n for n in wanted if n not in where]
        if missing:
            shown = ", ".join(missing[:5]) + (" ..." if len(missing) > 5 else "")
            where_txt = ", ".join(map(str, files))
            raise DescriptorFileError(
                f"{len(missing)} image(s) have no descriptor in {where_txt}: {shown}"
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
                # low-level open + read into the output row (no intermediate array)
                ds = h5py.h5d.open(fd.id, f"{wanted[i]}/{key}".encode())
                if out is None:
                    out = np.empty((len(wanted), ds.shape[-1] if ds.shape else 0), np.float32)
                if ds.shape != out.shape[1:]:  # reading into the row would overrun it
                    raise DescriptorFileError(
                        _shape_message(f, wanted[i], key, ds.shape, out.shape[1:], files)
                    )
                ds.read(h5py.h5s.ALL, h5py.h5s.ALL, out[i])
    assert out is not None
    if copies:
        _check_copies(wanted, out, where, copies, key)
    return wanted, out


def _check_copies(
    wanted: list[str],
    out: np.ndarray,
    where: dict[str, Path],
    copies: dict[str, list[Path]],
    key: str,
) -> None:
    """Refuse a name whose copies in several files differ (a stale shard would win silently).

    Within 1e-5 (megaloc-merge's default) between float32 files; within 5e-3 where either
    file was computed in bf16/fp16 or stored as float16 (two bf16 runs of one image
    differ by about 1e-3). Each file is opened once.
    """
    index = {n: i for i, n in enumerate(wanted)}
    by_file: dict[Path, list[str]] = {}
    for n, files in copies.items():
        if n in index:
            for f in files:
                by_file.setdefault(f, []).append(n)
    exact: dict[Path, bool] = {}

    def is_exact(f: Path, name: str) -> bool:
        """Computed in fp32 and stored as float32 (another tool's file: by ``name``'s dtype)."""
        if f not in exact:
            attrs = read_attrs(f)
            dtype = attrs.get("dtype")
            if dtype is None:
                with _open(f) as fd:
                    dtype = str(fd[name][key].dtype)
            # merged or appended files list several values: "float16,float32", "bf16,fp32"
            precisions = str(attrs.get("precision") or "fp32").split(",")
            exact[f] = set(precisions) == {"fp32"} and "float16" not in str(dtype).split(",")
        return exact[f]

    for f, names in by_file.items():
        with _open(f) as fd:
            for n in names:
                other = fd[n][key][()]
                both = is_exact(f, n) and is_exact(where[n], n) and other.dtype != np.float16
                row = out[index[n]]
                if other.shape != row.shape or not np.allclose(
                    other, row, rtol=0, atol=1e-5 if both else 5e-3
                ):
                    raise DescriptorFileError(
                        f"{n!r} is in {where[n]} and {f} with different descriptors; give only "
                        "one of them (megaloc-merge joins files and names every such conflict)"
                    )


def _shape_message(
    path: Path, name: str, key: str, shape: tuple, expected: tuple, files: Sequence[Path]
) -> str:
    where = "these files" if len(files) > 1 else "this file"
    return (
        f"{path}: {name}/{key} has shape {tuple(shape)}, but the descriptors read before it "
        f"from {where} have shape {tuple(expected)}; descriptors of one collection must come "
        "from one model (e.g. all MegaLoc, 8448-d). Leave out the file of the other model."
    )


# --- writers -------------------------------------------------------------------------------------


def write_attrs(fd: h5py.File, attrs: dict) -> None:
    """Set file-level attributes (str, int, float or bool values; None is stored as "")."""
    for k, v in attrs.items():
        fd.attrs[k] = "" if v is None else v


def write_entries(
    fd: h5py.File,
    names: Sequence[str],
    descriptors: np.ndarray,
    image_sizes: np.ndarray | None = None,
    key: str = DESCRIPTOR_KEY,
    *,
    replace: bool = False,
    group_attrs: Mapping[str, Sequence | np.ndarray] | None = None,
) -> int:
    """Write one group per name, as hloc's ``extract_features`` does.

    Args:
        fd: a file open for writing.
        names: image names; a ``/`` makes nested groups.
        descriptors: ``[N, D]`` float32 or float16, written as given.
        image_sizes: ``[N, 2]`` ``(w, h)`` of the original images, or None.
        replace: replace the entries of names already holding ``key``
            (default: leave them as they are).
        group_attrs: ``attribute -> [N] values`` set on each name's group
            (e.g. the ``FINGERPRINT_KEYS``).
    Returns:
        The number of names written (replaced ones included).
    """
    written = 0
    for i, name in enumerate(names):
        if name in fd and key in fd[name]:
            if not replace:
                continue
            del fd[name][key]
            for k in FINGERPRINT_KEYS:  # a stale fingerprint must not survive a replacement
                if k in fd[name].attrs:
                    del fd[name].attrs[k]
        grp = fd.require_group(name)
        grp.create_dataset(key, data=descriptors[i])
        if image_sizes is not None:
            if "image_size" in grp:
                del grp["image_size"]
            grp.create_dataset("image_size", data=np.asarray(image_sizes[i], dtype=np.int64))
        for k, values in (group_attrs or {}).items():
            v = values[i]
            grp.attrs[k] = v.item() if isinstance(v, np.generic) else v
        written += 1
    return written


def read_entries(
    path: str | Path, key: str = DESCRIPTOR_KEY
) -> tuple[list[str], np.ndarray, np.ndarray]:
    """Every entry of one file in its stored dtype.

    Returns:
        ``(names, descriptors [N, D] as stored, image_sizes [N, 2] int64; -1 where absent)``.
    """
    names = list_names(path, key)
    sizes = np.full((len(names), 2), -1, np.int64)
    desc: np.ndarray | None = None
    with _open(Path(path)) as fd:
        for i, n in enumerate(names):
            vec = fd[n][key][()]
            if desc is None:
                desc = np.empty((len(names), vec.shape[-1] if vec.shape else 0), vec.dtype)
            if vec.shape != desc.shape[1:]:
                raise DescriptorFileError(
                    _shape_message(Path(path), n, key, vec.shape, desc.shape[1:], [Path(path)])
                )
            desc[i] = vec
            if "image_size" in fd[n]:
                sizes[i] = fd[n]["image_size"][()]
    if desc is None:
        desc = np.zeros((0, 0), np.float32)
    return names, desc, sizes
