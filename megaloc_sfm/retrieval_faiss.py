"""Top-k through FAISS (optional: ``pip install faiss-cpu``), same contract as ``retrieval.topk``.

``factory="Flat"`` is an exact inner-product search. IVF/PQ strings
(``"IVF1024,Flat"``, ``"IVF1024,PQ64"``, see ``faiss.index_factory``) are
approximate: the index is trained on (a sample of) the database and searched
with ``nprobe`` lists; ``benchmarks/retrieval_scale.py --faiss`` measures
their recall against the exact result.
"""

from __future__ import annotations

import logging
import math
import re

import numpy as np
import torch

from .errors import UserError
from .progress import Progress

logger = logging.getLogger(__name__)


class FaissMissingError(UserError, ImportError):
    """``--index faiss`` without the faiss package."""


def import_faiss():
    """The faiss module, or FaissMissingError saying how to install it."""
    try:
        import faiss
    except ImportError as err:
        raise FaissMissingError(
            "--index faiss needs the faiss package: pip install faiss-cpu (or faiss-gpu), "
            "or use the default --index torch"
        ) from err
    return faiss


# faiss warns below this many training points per IVF list
TRAIN_POINTS_PER_LIST = 39


def _ivf_lists(faiss, index) -> int | None:
    """The number of IVF lists of ``index``, or None when it has no IVF stage."""
    try:
        return int(faiss.extract_index_ivf(index).nlist)
    except (RuntimeError, AttributeError, TypeError):
        return None


def build_index(db: np.ndarray, factory: str = "Flat", nprobe: int = 32, seed: int = 0):
    """A FAISS inner-product index over ``db`` (float32 ``[Nd, D]``), trained if needed.

    Raises UserError naming ``--faiss-factory`` for a string faiss refuses, or
    an IVF<k> index with fewer than k database descriptors to train on.
    """
    faiss = import_faiss()
    try:
        index = faiss.index_factory(db.shape[1], factory, faiss.METRIC_INNER_PRODUCT)
    except RuntimeError as err:
        raise UserError(
            f"invalid --faiss-factory {factory!r}: {_first_line(err)} (e.g. Flat, IVF1024,Flat "
            "or IVF1024,PQ64; see faiss.index_factory)"
        ) from err
    nlist = _ivf_lists(faiss, index)
    if nlist is not None and len(db) < nlist:
        fit = len(db) // TRAIN_POINTS_PER_LIST
        hint = f"fewer lists (e.g. IVF{fit},Flat) or " if fit >= 2 else ""
        raise UserError(
            f"--faiss-factory {factory!r}: IVF{nlist} needs at least {nlist} database "
            f"descriptors (about {TRAIN_POINTS_PER_LIST * nlist} to train well), the database "
            f"has {len(db)}; use {hint}the exact Flat or --index torch"
        )
    if nlist is not None and len(db) < TRAIN_POINTS_PER_LIST * nlist:
        logger.warning(
            "--faiss-factory %s: %d database descriptors train IVF%d poorly (about %d wanted)",
            factory,
            len(db),
            nlist,
            TRAIN_POINTS_PER_LIST * nlist,
        )
    try:
        if not index.is_trained:
            ntrain = min(len(db), max(256 * 64, 64 * (nlist or 1)))
            sample = db
            if ntrain < len(db):
                rng = np.random.default_rng(seed)
                sample = db[np.sort(rng.choice(len(db), ntrain, replace=False))]
            logger.info("Training FAISS %s on %d vectors", factory, len(sample))
            index.train(np.ascontiguousarray(sample))
        index.add(np.ascontiguousarray(db))
    except RuntimeError as err:
        raise UserError(
            f"--faiss-factory {factory!r} cannot be built on {len(db)} database descriptor(s): "
            f"{_first_line(err)}; choose a smaller index (fewer IVF lists, fewer PQ bits) or "
            "Flat / --index torch"
        ) from err
    if nlist is not None:
        faiss.ParameterSpace().set_index_parameter(index, "nprobe", int(nprobe))
    return index


def _first_line(err: BaseException) -> str:
    """The informative part of a faiss error (its C++ text starts with 'Error in <function>')."""
    text = " ".join(ln.strip() for ln in str(err).splitlines() if ln.strip())
    text = re.sub(r"^Error in .*? at \S+:\d+: ", "", text)
    text = re.sub(r"^Error: '.*?' failed: ", "", text)
    return text or type(err).__name__


def faiss_topk(
    query: torch.Tensor,
    db: torch.Tensor,
    k: int,
    *,
    exclude: torch.Tensor | None = None,
    min_score: float | None = None,
    factory: str = "Flat",
    nprobe: int = 32,
    batch: int = 4096,
    progress: bool = False,
    index=None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Like :func:`megaloc_sfm.retrieval.topk`, searched with a FAISS index.

    Returns ``(scores [Nq, k], indices [Nq, k])``, rows by decreasing score
    (ties by lower index), ``-inf``/``-1`` where fewer than ``k`` remain.
    """
    q = np.ascontiguousarray(query.float().numpy())
    d = np.ascontiguousarray(db.float().numpy())
    Nq, k = len(q), min(int(k), len(d))
    ex = None if exclude is None else exclude.reshape(Nq, -1).long().numpy()
    extra = 0 if ex is None else ex.shape[1]
    kk = min(len(d), k + extra)
    index = build_index(d, factory, nprobe) if index is None else index
    out_v = np.full((Nq, k), -math.inf, np.float32)
    out_i = np.full((Nq, k), -1, np.int64)
    blocks = range(0, Nq, batch)
    with Progress(len(blocks), "faiss", "block", enabled=progress, log=logger) as bar:
        for s in blocks:
            rows = np.arange(s, min(s + batch, Nq))
            width = kk
            while rows.size:
                exr = None if ex is None else ex[rows]
                v, i, last = _search(index, q[rows], width, exr, min_score)
                out_v[rows], out_i[rows] = v[:, :k], i[:, :k]
                # FAISS cuts ties at its k-th result arbitrarily: where the last result
                # returned ties with the k-th kept one, search those rows wider
                if width >= len(d):
                    break
                rows = rows[np.isfinite(v[:, k - 1]) & (last == v[:, k - 1])]
                width = min(len(d), 2 * width)
            bar.update()
    return torch.from_numpy(out_v), torch.from_numpy(out_i)


def _search(index, q: np.ndarray, width: int, ex: np.ndarray | None, min_score: float | None):
    """One search of ``width`` results; rows sorted (score desc, index asc), invalid = -inf/-1.

    Also returns the raw score of the last result FAISS returned per row.
    """
    v, i = index.search(q, width)
    v = np.where(i < 0, -math.inf, v).astype(np.float32)
    last = v[:, -1].copy()
    if ex is not None:
        hit = (i[:, :, None] == ex[:, None, :]).any(-1) & (i >= 0)
        v[hit] = -math.inf
    if min_score is not None:
        v[v < min_score] = -math.inf
    i = np.where(np.isinf(v), np.iinfo(np.int64).max, i)
    order = np.lexsort((i, -v), axis=1)  # score desc, then index asc
    v = np.take_along_axis(v, order, 1)
    i = np.take_along_axis(i, order, 1)
    i[np.isinf(v)] = -1
    return v, i, last
