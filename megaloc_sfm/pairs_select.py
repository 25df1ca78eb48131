"""Which images the pairs stage pairs: hloc's query/database selection and file checks.

:func:`select_names` is hloc's ``parse_names`` (a prefix, a list, or everything);
:func:`model_names` lists the images of a COLMAP reconstruction;
:func:`check_same_model` refuses descriptor files that cannot be compared.
"""

from __future__ import annotations

import logging
from collections.abc import Collection, Sequence
from pathlib import Path
from typing import Any

from .io.h5 import read_attrs
from .io.images import normalise_name
from .io.pairs import read_image_list
from .pairs_conf import PairsError

logger = logging.getLogger(__name__)


def select_names(
    pool: Sequence[str],
    prefix: str | Sequence[str] | None,
    names: str | Path | Sequence[str] | None,
    role: str,
    where: str,
    unreadable: Collection[str] = (),
) -> list[str]:
    """hloc's ``parse_names``: a prefix filter over ``pool``, else a list, else the pool.

    Listed names are normalised as ``megaloc-extract --image-list`` normalises them
    (``./a.jpg`` is ``a.jpg``). Listed names in ``unreadable`` (images that could not be
    read, already reported) are left out instead of refused.
    """
    if prefix is not None:
        pre = (prefix,) if isinstance(prefix, str) else tuple(prefix)
        out = [n for n in pool if n.startswith(pre)]
        if not out:
            raise PairsError(
                f"no {role} image in {where} starts with {', '.join(map(repr, pre))} "
                f"(--{role}-prefix); names look like {', '.join(map(repr, pool[:3]))}"
            )
        return out
    if names is not None:
        if isinstance(names, str | Path):
            out = read_image_list(names)
        else:
            out = list(dict.fromkeys(normalise_name(str(n).strip()) for n in names))
        missing = sorted(set(out) - set(pool))
        if unreadable and missing:
            gone = set(missing) & set(unreadable)
            out = [n for n in out if n not in gone]
            missing = [n for n in missing if n not in gone]
            if gone:
                logger.warning(
                    "%d %s image(s) of --%s-list could not be read and get no pairs",
                    len(gone), role, role,
                )  # fmt: skip
        if missing:
            shown = ", ".join(map(repr, missing[:5])) + (" ..." if len(missing) > 5 else "")
            raise PairsError(
                f"{len(missing)} {role} image(s) of --{role}-list are not in {where}: {shown}"
            )
        if not out:
            raise PairsError(f"the {role} list names no image")
        return out
    if not pool:
        raise PairsError(f"no {role} image: {where} holds no descriptor")
    return list(pool)


def model_names(path: str | Path) -> list[str]:
    """Names of the images registered in a COLMAP reconstruction (folder of .bin/.txt files)."""
    import pycolmap

    path = Path(path)
    if not path.is_dir():
        raise PairsError(f"--db-model: reconstruction folder not found: {path}")
    try:
        rec = pycolmap.Reconstruction(str(path))
    except Exception as err:  # pycolmap raises plain RuntimeError/ValueError
        raise PairsError(f"--db-model: cannot read a COLMAP model in {path}: {err}") from err
    names = sorted(rec.images[i].name for i in rec.reg_image_ids())
    if not names:
        raise PairsError(f"--db-model: the reconstruction in {path} has no registered image")
    return names


#: file attributes that must agree for descriptors of two files to be compared
SAME_MODEL_KEYS = ("model", "descriptor_dim", "weights_sha256")


def check_same_model(files: Sequence[Path]) -> None:
    """Refuse descriptor files made by different models or weights (PairsError).

    Compared where both files record the attribute (files of other tools may not);
    weights by SHA-256.
    """
    seen: dict[str, tuple[Path, Any]] = {}
    for f in dict.fromkeys(files):
        attrs = read_attrs(f)
        for key in SAME_MODEL_KEYS:
            value = attrs.get(key)
            if value in (None, ""):
                continue
            first = seen.setdefault(key, (f, value))
            if str(first[1]) != str(value):
                raise PairsError(
                    f"{first[0]} and {f} were made with different {key.replace('_sha256', '')} "
                    f"({first[1]} vs {value}), so their descriptors cannot be compared; "
                    "extract both with the same model and weights"
                )


def paths_of(p: str | Path | Sequence[str | Path]) -> list[Path]:
    """One path or several, as a list of Paths."""
    return [Path(p)] if isinstance(p, str | Path) else [Path(x) for x in p]


def image_roots(files: Sequence[Path]) -> list[str | None]:
    """The image folder each descriptor file records (``image_root``, resolved), None where
    it records none (hloc's files)."""
    import os

    roots = [read_attrs(f).get("image_root") for f in files]
    return [os.path.realpath(str(r)) if r else None for r in roots]


def two_photo_sets(qfiles: Sequence[Path], dfiles: Sequence[Path]) -> bool:
    """Whether query and database descriptor files describe two folders of photos (every file
    records its ``image_root``, and the two sides share none): their names may then repeat
    each other's and mean other photos. Files without the attribute (hloc's) are one set."""
    import os

    if {os.path.realpath(f) for f in qfiles} & {os.path.realpath(f) for f in dfiles}:
        return False
    q, d = image_roots(qfiles), image_roots(dfiles)
    return None not in q and None not in d and not (set(q) & set(d))
