"""Stage: join descriptor files (e.g. the shards of a torchrun extraction) into one.

Inputs must agree on model, weights and preprocessing (the attributes that
``megaloc-extract`` records); a name found in several inputs must have the
same descriptor there (within ``atol``), else the merge is refused. The output
is written to a temporary file and renamed, so an interrupted merge leaves
the previous output (if any) untouched. An existing output is completed (its
entries kept) unless ``overwrite``.
"""

from __future__ import annotations

import logging
import math
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import h5py
import numpy as np

from .config import merge_conf
from .errors import UserError
from .extract_env import ExtractError, check_output
from .extract_io import IncompatibleFileError, differences, journal_dir, merge_attrs
from .io.h5 import DESCRIPTOR_KEY, FINGERPRINT_KEYS, list_names, read_attrs, write_attrs
from .io.space import check_free_space

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "atol": 1e-5,  # largest difference allowed between duplicates (float32 inputs)
}
_SHARD = re.compile(r"\.rank(\d+)-of-(\d+)$")


class MergeError(UserError, ValueError):
    """Inputs that cannot be joined (missing, unfinished, incompatible, conflicting)."""


def check_atol(value: Any) -> float:
    """``value`` as the duplicate tolerance: a finite number >= 0, else MergeError (``inf``
    would let any two descriptors of one name pass, ``nan`` none)."""
    ok = isinstance(value, int | float) and not isinstance(value, bool)
    if not (ok and math.isfinite(value) and value >= 0):
        raise MergeError(
            f"--atol / atol must be a finite number >= 0 (default {default_conf['atol']:g}), "
            f"got {value!r}"
        )
    return float(value)


def find_shards(output: str | Path) -> list[Path]:
    """The complete shard set ``FILE.rank{r}-of-{w}.h5`` of ``FILE.h5``, by rank.

    Raises MergeError when there is none, several world sizes, or missing ranks.
    """
    output = Path(output)
    found: dict[int, dict[int, Path]] = {}
    for p in output.parent.glob(f"{output.stem}.rank*-of-*{output.suffix}"):
        m = _SHARD.search(p.name[: len(p.name) - len(output.suffix)])
        if m:
            found.setdefault(int(m.group(2)), {})[int(m.group(1))] = p
    if not found:
        raise MergeError(
            f"no shard {output.stem}.rank<r>-of-<w>{output.suffix} found in {output.parent}; "
            "pass the shard files explicitly"
        )
    if len(found) > 1:
        raise MergeError(
            f"shards of several world sizes ({', '.join(map(str, sorted(found)))}) found for "
            f"{output}; pass the shard files explicitly"
        )
    world, ranks = next(iter(found.items()))
    missing = [r for r in range(world) if r not in ranks]
    if missing:
        raise MergeError(
            f"shard set of {output} is incomplete: rank(s) {', '.join(map(str, missing))} of "
            f"{world} missing; run megaloc-extract for them (RANK/WORLD_SIZE) first"
        )
    return [ranks[r] for r in range(world)]


def _check_shard_sets(inputs: Sequence[Path], attrs: Sequence[Mapping[str, Any]]) -> None:
    """Refuse shards (attribute ``shard = "r/w"``) whose set of ``w`` ranks is incomplete."""
    sets: dict[int, dict[int, Path]] = {}
    for p, a in zip(inputs, attrs, strict=True):
        m = re.fullmatch(r"(\d+)/(\d+)", str(a.get("shard") or ""))
        if m:
            sets.setdefault(int(m.group(2)), {})[int(m.group(1))] = p
    for world, ranks in sets.items():
        missing = [r for r in range(world) if r not in ranks]
        if missing:
            raise MergeError(
                f"incomplete shard set: {', '.join(map(str, ranks.values()))} "
                f"{'is' if len(ranks) == 1 else 'are'} of {world} shards, rank(s) "
                f"{', '.join(map(str, missing))} missing; pass every shard (or merge the whole "
                "set with megaloc-merge --output FILE.h5 alone)"
            )


def _check_inputs(inputs: Sequence[Path], completing: bool = False) -> list[dict[str, Any]]:
    """Every input's attributes, after checking they can be joined.

    ``completing``: the first input is the existing output, which the others complete
    (then a partial shard set is allowed: the rest is in the output already).
    """
    attrs = []
    for p in inputs:
        if not p.is_file():
            raise MergeError(f"descriptor file not found: {p}")
        if journal_dir(p).exists():
            raise MergeError(
                f"{p} belongs to an unfinished run ({journal_dir(p)} exists); rerun the same "
                "megaloc-extract command to complete it before merging"
            )
        attrs.append(read_attrs(p))
    if not completing:
        _check_shard_sets(inputs, attrs)
    for p, a in zip(inputs[1:], attrs[1:], strict=True):
        diff = differences(attrs[0], a, (f"in {inputs[0]}", f"in {p}"))
        if diff:
            raise IncompatibleFileError(
                f"{p} and {inputs[0]} were made with other settings and cannot be merged: "
                + "; ".join(diff)
                + ". Merge only files of one megaloc-extract setting (preset, weights)."
            )
    return attrs


def main(
    conf: Mapping[str, Any] | None,
    inputs: Sequence[str | Path],
    output: str | Path,
    *,
    overwrite: bool = False,
) -> Path:
    """Join ``inputs`` into ``output`` and return its path.

    Args:
        conf: ``{"atol": float}`` (see ``default_conf``).
        inputs: descriptor files; the first one's attributes are the reference.
        output: the joined file; when it exists it is completed (its entries
            kept, its settings checked) unless ``overwrite``.
    """
    conf = merge_conf(default_conf, conf)
    atol = check_atol(conf["atol"])
    try:
        check_output(output)
    except ExtractError as err:
        raise MergeError(str(err)) from None
    output = Path(output)
    if output.is_symlink():  # update the file the link points to, keep the link
        output = output.resolve()
    paths = [Path(p) for p in inputs]
    if not paths:
        raise MergeError("no input file to merge")
    completing = output.exists() and not overwrite
    if completing and output.resolve() not in {p.resolve() for p in paths}:
        paths = [output, *paths]
    attrs = _check_inputs(paths, completing)
    merged: dict[str, Any] = {}
    for a in attrs:
        merged = merge_attrs(merged, a) if merged else dict(a)
    merged.pop("shard", None)

    output.parent.mkdir(parents=True, exist_ok=True)
    needed = sum(p.stat().st_size for p in paths)  # at most: duplicates are written once
    check_free_space(output.parent, needed, f"merging into {output}")
    tmp = output.with_name(f"{output.name}.merge-{os.getpid()}.tmp")  # its own: runs side by side
    where: dict[str, Path] = {}
    try:
        with h5py.File(tmp, "w") as out:
            write_attrs(out, merged)
            for p in paths:
                _copy(p, out, where, atol)
        os.replace(tmp, output)
    finally:
        tmp.unlink(missing_ok=True)
    logger.info("merged %d descriptors from %d file(s) into %s", len(where), len(paths), output)
    return output


def _copy(src: Path, out: h5py.File, where: dict[str, Path], atol: float) -> None:
    """Add the entries of ``src`` to ``out``; ``where``: name -> the file it came from.

    A name already there is checked: the same descriptor (within ``atol``) is kept; a
    different one replaces it when the two entries record different source files (the
    image changed and this entry describes the newer file, by modification time), else
    the merge is refused.
    """
    names = list_names(src)
    with h5py.File(src, "r") as fd:
        for name in names:
            grp = fd[name]
            vec = grp[DESCRIPTOR_KEY][()]
            if name in where:
                if _same_vector(out[name][DESCRIPTOR_KEY][()], vec, atol):
                    continue
                newer = _newer_source(out[name].attrs, grp.attrs)
                if newer is None:
                    raise MergeError(
                        f"'{name}' is in {where[name]} and {src} with different descriptors "
                        "of the same image file; remove it from one of them"
                    )
                if not newer:
                    continue  # the entry already merged describes the newer file
                logger.info("%s: %s describes a newer version of the image; it is kept", name, src)
                del out[name]
            dst = out.require_group(name)
            for k, v in grp.attrs.items():  # e.g. the source fingerprint
                dst.attrs[k] = v
            dst.create_dataset(DESCRIPTOR_KEY, data=vec)
            if "image_size" in grp:
                dst.create_dataset("image_size", data=grp["image_size"][()])
            where[name] = src


def _same_vector(old: np.ndarray, vec: np.ndarray, atol: float) -> bool:
    tol = atol + (1e-3 if np.float16 in (old.dtype, vec.dtype) else 0.0)
    return old.shape == vec.shape and np.allclose(
        old.astype(np.float32), vec.astype(np.float32), rtol=0, atol=tol
    )


def _newer_source(old: Mapping[str, Any], new: Mapping[str, Any]) -> bool | None:
    """Whether ``new`` describes a newer version of the image file than ``old``.

    From the recorded source modification times (``FINGERPRINT_KEYS``); None when they
    are missing or equal (one file with two descriptors: a conflict).
    """
    if not all(k in old and k in new for k in FINGERPRINT_KEYS):
        return None
    a, b = (int(old[FINGERPRINT_KEYS[1]]), int(new[FINGERPRINT_KEYS[1]]))
    return None if a == b else b > a
