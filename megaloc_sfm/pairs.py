"""Image pairs from global descriptors (hloc's ``pairs_from_retrieval``, at scale).

Queries come from ``descriptors``, the database from ``db_descriptors``
(default: the same file), both narrowed like hloc: a name prefix (one or
several), a list file, or — for the database — the images registered in a
COLMAP reconstruction (``db_model``). Each query gets its ``num`` most
similar database images, never itself, in decreasing similarity. With
``unique`` (default when queries and database are the same set) the reverse
duplicate of a pair is dropped; ``sequential`` adds temporal neighbours.
"""

from __future__ import annotations

import inspect
import logging
import os
from collections.abc import Collection, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import ConfigError
from .devices import pick_device
from .extract_io import journal_dir
from .io.h5 import list_names, read_attrs, read_descriptors
from .io.pairs import check_pair_names, read_image_list, write_pairs
from .pair_lists import Retrieval, build_pairs, names_only, sequential_pairs, unique_pairs
from .pairs_conf import PairsError, confs, default_conf, get_conf, output_name
from .retrieval import TopkStats, topk

__all__ = [
    "ConfigError",
    "PairsError",
    "Retrieval",
    "build_pairs",
    "confs",
    "default_conf",
    "get_conf",
    "main",
    "names_only",
    "output_name",
    "retrieve",
    "sequential_pairs",
    "unique_pairs",
]

logger = logging.getLogger(__name__)


def _select(
    pool: Sequence[str],
    prefix: str | Sequence[str] | None,
    names: str | Path | Sequence[str] | None,
    role: str,
    where: str,
    unreadable: Collection[str] = (),
) -> list[str]:
    """hloc's ``parse_names``: a prefix filter over ``pool``, else a list, else the pool.

    Listed names in ``unreadable`` (images that could not be read, already reported)
    are left out instead of refused.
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
            out = list(dict.fromkeys(names))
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


def resolve_output(path: str | Path, default_name: str, what: str = "pairs file") -> Path:
    """``path``, or ``path/default_name`` when it is an existing folder or ends with a separator.

    hloc passes export folders; this lets ``--output outputs/`` mean
    ``outputs/<default_name>`` (the folder is created when it is missing).
    """
    raw = str(path)
    p = Path(path)
    if p.is_dir() or raw.endswith(("/", os.sep)):
        p = p / default_name
        logger.info("%s %s is a folder: writing %s", what.capitalize(), raw, p)
    return p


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


def _paths(p: str | Path | Sequence[str | Path]) -> list[Path]:
    return [Path(p)] if isinstance(p, str | Path) else [Path(x) for x in p]


def retrieve(
    conf: Mapping[str, Any],
    descriptors: str | Path | Sequence[str | Path],
    *,
    query_pool: Sequence[str] | None = None,
    query_prefix: str | Sequence[str] | None = None,
    query_list: str | Path | Sequence[str] | None = None,
    db_prefix: str | Sequence[str] | None = None,
    db_list: str | Path | Sequence[str] | None = None,
    db_model: str | Path | None = None,
    db_descriptors: str | Path | Sequence[str | Path] | None = None,
    unreadable: Collection[str] = (),
    progress: bool = True,
) -> Retrieval:
    """Select queries and database like hloc and run the top-k (see module doc).

    ``query_pool`` restricts the names taken from ``descriptors`` (and the
    database when ``db_descriptors`` is None), e.g. to the images of a folder.
    ``unreadable``: images that could not be read (so have no descriptor); a list
    or reconstruction naming them leaves them out instead of failing.
    """
    conf = get_conf(conf)
    # a device this machine lacks is refused before any file is read
    device = pick_device(conf["device"]) if conf["index"] == "torch" else None
    if device is None and conf["device"] not in ("auto", "cpu"):
        logger.warning("--index faiss runs on the CPU (faiss-cpu): --device %s is not used",
                       conf["device"])  # fmt: skip
    qfiles = _paths(descriptors)
    dfiles = qfiles if db_descriptors is None else _paths(db_descriptors)
    qwhere = ", ".join(map(str, qfiles))
    dwhere = ", ".join(map(str, dfiles))
    for f in dict.fromkeys([*qfiles, *dfiles]):
        if journal_dir(f).exists():
            logger.warning(
                "%s belongs to an unfinished extraction (%s exists): only its finished "
                "descriptors are used; rerun the megaloc-extract command to complete it",
                f, journal_dir(f),
            )  # fmt: skip
    qpool = sorted({n for f in qfiles for n in list_names(f)})
    dpool = qpool if db_descriptors is None else sorted({n for f in dfiles for n in list_names(f)})
    if query_pool is not None:
        keep = set(query_pool)
        qpool = [n for n in qpool if n in keep]
        if db_descriptors is None:
            dpool = qpool
    check_same_model(qfiles if db_descriptors is None else [*qfiles, *dfiles])
    queries = _select(qpool, query_prefix, query_list, "query", qwhere, unreadable)
    if db_model is not None:
        gone = set(unreadable) - set(dpool)
        db = [n for n in model_names(db_model) if n not in gone]
        missing = sorted(set(db) - set(dpool))
        if missing:
            raise PairsError(
                f"{len(missing)} image(s) of the reconstruction {db_model} have no descriptor "
                f"in {dwhere}: {', '.join(missing[:5])}{' ...' if len(missing) > 5 else ''}"
            )
    else:
        db = _select(dpool, db_prefix, db_list, "db", dwhere, unreadable)
    check_pair_names([*queries, *db], f"{qwhere} / {dwhere}")
    if int(conf["num"]) == 0:  # sequential pairs only: the names suffice
        logger.info("num is 0: no retrieval, %d query name(s) for sequential pairs", len(queries))
        return names_only(queries, db)

    # one read when both sides come from the same files: database first, then
    # the queries that are not in it, so the database is a view of the array
    dpos = {n: i for i, n in enumerate(db)}
    if db_descriptors is None:
        extra = [n for n in queries if n not in dpos]
        _, X = read_descriptors(qfiles, db + extra)
        db_x = X[: len(db)]
        pos = {**dpos, **{n: len(db) + i for i, n in enumerate(extra)}}
        qi = np.array([pos[n] for n in queries])
        same_order = len(qi) <= len(db) and np.array_equal(qi, np.arange(len(qi)))
        q_x = X[: len(qi)] if same_order else X[qi]
    else:
        _, db_x = read_descriptors(dfiles, db)
        _, q_x = read_descriptors(qfiles, queries)
    if q_x.shape[1] != db_x.shape[1]:
        raise PairsError(
            f"the query descriptors ({qwhere}) have {q_x.shape[1]} dimensions and the database "
            f"descriptors ({dwhere}) {db_x.shape[1]}: they come from different models and "
            "cannot be compared"
        )
    for x, names, where in ((db_x, db, dwhere), (q_x, queries, qwhere)):
        bad = [names[i] for i in np.flatnonzero(~np.isfinite(x).all(axis=1))]
        if bad:
            raise PairsError(
                f"the descriptors of {len(bad)} image(s) in {where} hold NaN or infinite values "
                f"({', '.join(bad[:5])}{' ...' if len(bad) > 5 else ''}): describe them again "
                "(megaloc-extract --overwrite, with weights that are intact)"
            )

    num = int(conf["num"])
    exclude = torch.tensor([dpos.get(n, -1) for n in queries], dtype=torch.long)
    # a query in the database cannot pair with itself: at most N_db - 1
    # partners; a query outside it can get all N_db (those rows are -1-padded)
    inside = int((exclude >= 0).sum())
    most = len(db) if inside < len(queries) else len(db) - 1
    if num > most:
        logger.warning(
            "--num %d is more than the %d database image(s) available per query; using %d%s",
            num,
            most,
            most,
            f" (at most {len(db) - 1} for the {inside} query(s) in the database)"
            if 0 < inside < len(queries)
            else "",
        )
        num = most
    logger.info("Retrieving top-%d of %d database image(s) for %d query(s)", num, len(db), len(q_x))
    q_t, d_t = torch.from_numpy(q_x), torch.from_numpy(db_x)
    min_score = None if conf["min_score"] is None else float(conf["min_score"])
    if num <= 0:
        scores = torch.zeros((len(queries), 0))
        idx = torch.zeros((len(queries), 0), dtype=torch.long)
    elif conf["index"] == "faiss":
        from .retrieval_faiss import faiss_topk

        scores, idx = faiss_topk(
            q_t, d_t, num, exclude=exclude, min_score=min_score,
            factory=conf["faiss_factory"], nprobe=int(conf["nprobe"]), progress=progress,
        )  # fmt: skip
    else:
        stats = TopkStats()
        scores, idx = topk(
            q_t, d_t, num, exclude=exclude, min_score=min_score,
            memory_budget_mb=float(conf["memory_budget_mb"]), device=device,
            precision=conf["precision"], progress=progress, stats=stats,
        )  # fmt: skip
        if stats.recomputed:
            logger.info("bf16: %d query(s) recomputed in float32", stats.recomputed)
    return Retrieval(list(queries), list(db), scores.numpy(), idx.numpy())


def main(
    conf: str | Mapping[str, Any] | None,
    descriptors: str | Path | Sequence[str | Path],
    output: str | Path,
    *,
    overwrite: bool = False,
    **kwargs: Any,
) -> Path:
    """Write the pairs of :func:`retrieve` to ``output``; returns the pairs file.

    ``output`` may be a folder (existing, or ending with ``/``): the file is
    then ``output/<output_name(conf)>``, e.g. ``pairs-megaloc-top20.txt``.
    ``kwargs``: :func:`retrieve`'s selection arguments, and conf keys (e.g.
    ``num=5``) merged strictly onto ``conf`` like hloc's ``num_matched``.
    """
    conf = get_conf(conf)
    selection, overrides = _split_kwargs(kwargs)
    if overrides:
        conf = get_conf({**conf, **overrides})
    output = resolve_output(output, output_name(conf))
    if output.exists() and not overwrite:
        raise PairsError(f"pairs file {output} exists; pass --overwrite or another --output")
    ret = retrieve(conf, descriptors, **selection)
    pairs = build_pairs(ret, conf)
    if not pairs:
        raise PairsError(
            f"no pair found (min_score too high, or a single image?); nothing written to {output}"
        )
    output.parent.mkdir(parents=True, exist_ok=True)
    write_pairs(output, pairs, overwrite=overwrite, check=False)
    logger.info("Wrote %d pairs to %s", len(pairs), output)
    return output


def _split_kwargs(kwargs: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(selection arguments of :func:`retrieve`, conf overrides); TypeError on anything else."""
    params = [
        n for n, p in inspect.signature(retrieve).parameters.items() if p.kind is p.KEYWORD_ONLY
    ]
    selection = {k: v for k, v in kwargs.items() if k in params}
    overrides = {k: v for k, v in kwargs.items() if k in default_conf and k not in params}
    unknown = sorted(set(kwargs) - set(selection) - set(overrides))
    if unknown:
        raise TypeError(
            f"pairs.main() got unexpected keyword argument(s) {', '.join(unknown)}; accepted: "
            f"overwrite, {', '.join(params)} and the conf keys {', '.join(default_conf)}"
        )
    return selection, overrides
