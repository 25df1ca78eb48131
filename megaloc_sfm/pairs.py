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
from collections.abc import Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .config import ConfigError
from .devices import pick_device
from .extract_io import journal_dir
from .io.h5 import list_names, read_descriptors
from .io.pairs import check_pair_names, write_pairs
from .pair_lists import Retrieval, build_pairs, names_only, sequential_pairs, unique_pairs
from .pairs_conf import PairsError, confs, default_conf, get_conf, output_name
from .pairs_paths import check_output, labels_for, resolve_descriptors, resolve_output
from .pairs_select import check_same_model, model_names, paths_of, select_names, two_photo_sets
from .retrieval import TopkStats, topk

__all__ = [
    "ConfigError",
    "PairsError",
    "PairsReport",
    "Retrieval",
    "build_pairs",
    "check_output",
    "check_same_model",
    "confs",
    "default_conf",
    "get_conf",
    "main",
    "model_names",
    "names_only",
    "output_name",
    "resolve_output",
    "retrieve",
    "run",
    "sequential_pairs",
    "unique_pairs",
]

logger = logging.getLogger(__name__)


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
    qfiles = paths_of(descriptors)
    dfiles = qfiles if db_descriptors is None else paths_of(db_descriptors)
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
    queries = select_names(qpool, query_prefix, query_list, "query", qwhere, unreadable)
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
        db = select_names(dpool, db_prefix, db_list, "db", dwhere, unreadable)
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
    two_sets = db_descriptors is not None and two_photo_sets(qfiles, dfiles)
    if two_sets:
        logger.info("queries and database are photos of two folders (their files' image_root)")
    # a query is its database namesake, unless they are photos of two folders
    exclude = torch.tensor([-1 if two_sets else dpos.get(n, -1) for n in queries])
    # a query in the database cannot pair with itself: at most N_db - 1
    # partners; a query outside it can get all N_db (those rows are -1-padded)
    inside = int((exclude >= 0).sum())
    most = len(db) if inside < len(queries) else len(db) - 1
    if num > most:
        logger.warning(
            "num %d is more than the %d database image(s) available per query; using %d%s",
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
    return Retrieval(list(queries), list(db), scores.numpy(), idx.numpy(), two_sets)


@dataclass
class PairsReport:
    """What :func:`run` wrote. ``descriptors``: the query descriptor file read (or completed
    from ``image_dir``), None for sequential pairs from names alone; ``failed``: images of
    ``image_dir`` that could not be read (name -> reason), which get no pairs."""

    output: Path
    descriptors: Path | None
    num_pairs: int
    num_queries: int
    failed: dict[str, str] = field(default_factory=dict)


def run(
    conf: str | Mapping[str, Any] | None,
    descriptors: str | Path | Sequence[str | Path] | None,
    output: str | Path | None = None,
    *,
    overwrite: bool = False,
    image_dir: str | Path | None = None,
    image_list: str | Path | Sequence[str] | None = None,
    extract_conf: str | Mapping[str, Any] | None = None,
    weights: str | Path | None = None,
    labels: Mapping[str, str] | None = None,
    **kwargs: Any,
) -> PairsReport:
    """Write the pairs of :func:`retrieve` to a pairs file (see :func:`main`).

    ``image_dir``: complete the one ``descriptors`` file (default: the extraction
    preset's file beside ``output``) with the images of that folder first, with
    ``extract_conf`` (a preset of :mod:`megaloc_sfm.extract`, default ``megaloc``;
    its device, when ``auto``, follows ``conf["device"]``) and ``weights``;
    ``image_list`` restricts the folder. ``labels``: how messages name the
    arguments (see :data:`megaloc_sfm.pairs_paths.LABELS`; the CLI gives its options).
    """
    from .extract_conf import get_conf as extraction_conf

    lab = labels_for(labels)
    conf = get_conf(conf)
    selection, overrides = _split_kwargs(kwargs)
    if overrides:
        conf = get_conf({**conf, **overrides})
    # as given: a trailing "/" (a folder to create) must reach resolve_descriptors
    given: list[str | Path]
    if descriptors is None:
        given = []
    elif isinstance(descriptors, str | Path):
        given = [descriptors]
    else:
        given = list(descriptors)
    if image_dir is None and not given:
        raise PairsError(
            f"give {lab['image_dir']} (extracts what is missing) or {lab['descriptors']}"
        )
    if image_dir is None and image_list is not None:
        raise PairsError(f"{lab['image_list']} needs {lab['image_dir']}")
    if image_dir is not None and len(given) > 1:
        raise PairsError(
            f"{lab['descriptors']} takes one file with {lab['image_dir']} (the missing "
            f"descriptors are written there); several files are for reading only, without "
            f"{lab['image_dir']}"
        )
    ext = extraction_conf(extract_conf or "megaloc")
    if ext["device"] == "auto":
        ext["device"] = conf["device"]
    default_h5 = f"{ext['output']}.h5"
    paths = resolve_descriptors(
        given, default_h5, must_exist=image_dir is None, label=lab["descriptors"]
    )
    if output is None:  # beside the descriptors, else here
        output = (paths[0].parent if paths else Path.cwd()) / output_name(conf)
    else:
        output = resolve_output(output, output_name(conf))
    if image_dir is not None and not paths:
        paths = [output.parent / default_h5]
    db_files = selection.get("db_descriptors")
    db_paths = [] if db_files is None else paths_of(db_files)
    check_output(output, [*paths, *db_paths], overwrite=overwrite, labels=lab)
    retrieval = int(conf["num"]) > 0  # else sequential pairs only: names, no descriptors
    failed: dict[str, str] = {}
    ret = None
    if image_dir is not None:
        from .io.images import list_images

        names = list_images(image_dir, image_list)
        if retrieval:
            failed = _complete(ext, Path(image_dir), paths[0], names, weights)
            keep = set(names) - set(failed)
            if selection.get("query_pool") is not None:
                keep &= set(selection["query_pool"])
            selection["query_pool"] = [n for n in names if n in keep]
            selection["unreadable"] = sorted({*failed, *selection.get("unreadable", ())})
        else:
            pool = selection.get("query_pool")
            names = names if pool is None else [n for n in names if n in set(pool)]
            queries = select_names(
                names, selection.get("query_prefix"), selection.get("query_list"), "query",
                str(image_dir),
            )  # fmt: skip
            ret = names_only(queries)
    if ret is None:
        ret = retrieve(conf, paths, **selection)
    pairs = build_pairs(ret, conf)
    if not pairs:
        raise PairsError(
            f"no pair found (a single image, or {lab['min_score']} too high); nothing written "
            f"to {output}"
        )
    write_pairs(output, pairs, overwrite=overwrite, check=False)
    logger.info("Wrote %d pairs for %d query(s) to %s", len(pairs), len(ret.query_names), output)
    first = paths[0] if paths and paths[0].is_file() else None
    return PairsReport(output, first, len(pairs), len(ret.query_names), failed)


def _complete(
    ext: Mapping[str, Any], image_dir: Path, h5: Path, names: list[str], weights: Any
) -> dict[str, str]:
    """Extract the descriptors of ``names`` missing from ``h5``; the unreadable images."""
    from .extract import run as extract_run

    h5.parent.mkdir(parents=True, exist_ok=True)
    report = extract_run(ext, image_dir, h5, image_list=names, weights=weights)
    if report.failed:
        logger.error("%d image(s) could not be read and get no pairs", len(report.failed))
    return dict(report.failed)


def main(
    conf: str | Mapping[str, Any] | None,
    descriptors: str | Path | Sequence[str | Path] | None,
    output: str | Path | None = None,
    *,
    overwrite: bool = False,
    **kwargs: Any,
) -> Path:
    """Write the pairs of :func:`retrieve` to ``output``; returns the pairs file.

    ``descriptors``: one or several HDF5 files; a folder means the extraction
    preset's file in it (``global-feats-megaloc.h5``). ``output`` may be a folder
    (existing, or ending with ``/``): the file is then ``output/<output_name(conf)>``,
    e.g. ``pairs-megaloc-top20.txt``; None puts that name beside the descriptors.
    A pairs file never replaces a descriptor file (an input, any .h5/.hdf5 name, any
    HDF5 file) and replaces another file only with ``overwrite``.
    ``kwargs``: :func:`retrieve`'s selection arguments, :func:`run`'s extraction
    arguments (``image_dir``, ...), and conf keys (e.g. ``num=5``) merged strictly
    onto ``conf`` like hloc's ``num_matched``.
    """
    return run(conf, descriptors, output, overwrite=overwrite, **kwargs).output


def _split_kwargs(kwargs: Mapping[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """(selection arguments of :func:`retrieve`, conf overrides); TypeError on anything else.

    hloc's ``num_matched`` is the conf's ``num``."""
    if "num_matched" in kwargs:
        if "num" in kwargs:
            raise TypeError("pairs.main(): give num or hloc's num_matched, not both")
        kwargs = {("num" if k == "num_matched" else k): v for k, v in kwargs.items()}
    params = [
        n for n, p in inspect.signature(retrieve).parameters.items() if p.kind is p.KEYWORD_ONLY
    ]
    selection = {k: v for k, v in kwargs.items() if k in params}
    overrides = {k: v for k, v in kwargs.items() if k in default_conf and k not in params}
    unknown = sorted(set(kwargs) - set(selection) - set(overrides))
    if unknown:
        raise TypeError(
            f"pairs.main() got unexpected keyword argument(s) {', '.join(unknown)}; accepted: "
            f"{', '.join(_RUN_ARGS)}, {', '.join(params)} and the conf keys "
            f"{', '.join(default_conf)}"
        )
    return selection, overrides


#: keyword arguments of :func:`run` besides the selection and the conf keys
_RUN_ARGS = ("overwrite", "image_dir", "image_list", "extract_conf", "weights", "labels")
