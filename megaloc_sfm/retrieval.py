"""Exact top-k retrieval by inner product, in chunks bounded by a memory budget.

The full ``query x database`` similarity matrix is never held: queries are
taken in blocks, each block is scored against database blocks, and only a
running top-k per query is kept. Order is lexicographic — higher score first,
equal scores by lower database index — so the result does not depend on the
chunking. Database entries can be excluded per query (e.g. the query itself)
and scores below ``min_score`` are dropped; missing entries are returned as
score ``-inf`` and index ``-1``.

``precision="bf16"`` scores with a bfloat16 product (float32 accumulation),
keeps ``k + margin`` candidates per query, re-scores them exactly in float32,
and recomputes in float32 every query whose k-th exact score is not safely
above the best score left out (see :func:`_certified`). The result then equals
the float32 one except when bfloat16 errors exceed that safety bound
(``BF16_ABS_TOL`` plus ``BF16_REL_TOL`` of the score), which the benchmark
checks.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass

import torch

from .devices import exact_fp32
from .progress import Progress

logger = logging.getLogger(__name__)

BF16_ABS_TOL = 1e-3
"""Allowance for bfloat16 input rounding in a score of unit-norm vectors (observed max ~2e-4)."""
BF16_REL_TOL = 2.0**-7
"""Allowance for rounding the bfloat16 product's output (half an ulp is at most 2**-8 relative)."""
GROUP = 64
"""Columns per group in the two-stage top-k (:func:`_select_grouped`)."""
BYTES_PER_SCORE = 12
"""Working memory per score in a block: the float32 score, masks and top-k temporaries."""


@dataclass
class TopkStats:
    """What a :func:`topk` call did (for logs and benchmarks)."""

    blocks: int = 0
    query_block: int = 0
    db_block: int = 0
    recomputed: int = 0
    """Queries recomputed in float32 because the bfloat16 result was not certified."""


def block_sizes(
    num_query: int, num_db: int, memory_budget_mb: float, max_db_block: int = 16384
) -> tuple[int, int]:
    """Query and database block sizes whose score block fits ``memory_budget_mb``."""
    elems = max(1, int(memory_budget_mb * 2**20 / BYTES_PER_SCORE))
    db_block = max(1, min(num_db, max_db_block, elems))
    q_block = max(1, min(num_query, elems // db_block))
    return q_block, db_block


def _select(
    scores: torch.Tensor, k: int, exact_ties: bool = True
) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k of each row in lexicographic order (score desc, column asc).

    Args:
        scores: ``[B, C]`` (not modified).
        exact_ties: where ties straddle the k-th place, keep the lowest columns
            (False: any of them, as ``torch.topk`` does; for candidate sets).
    Returns:
        ``(values [B, k], columns [B, k])``.
    """
    k = min(k, scores.shape[1])
    vals, cols = torch.topk(scores, k, dim=1, sorted=False)
    kth = vals.min(dim=1, keepdim=True).values
    # torch.topk picks arbitrarily among entries tied with the k-th value: where
    # such ties straddle the boundary, keep the lowest columns instead.
    if exact_ties:
        straddling = ((scores >= kth).sum(dim=1) > k).nonzero().flatten()
    else:
        straddling = torch.zeros(0, dtype=torch.long)
    for r0 in range(0, straddling.numel(), 256):
        rows = straddling[r0 : r0 + 256]
        sub = scores[rows]
        t = kth[rows]
        gt = sub > t
        need = k - gt.sum(dim=1, keepdim=True)
        eq = sub == t
        keep = gt | (eq & (eq.cumsum(dim=1) <= need))
        sel = keep.nonzero()[:, 1].view(-1, k)
        cols[rows] = sel
        vals[rows] = sub.gather(1, sel)
    cols, order = cols.sort(dim=1)
    vals = vals.gather(1, order)
    vals, order = vals.sort(dim=1, descending=True, stable=True)
    return vals, cols.gather(1, order)


def _select_grouped(
    scores: torch.Tensor, k: int, exact_ties: bool = True, group: int = GROUP
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`_select` through the maxima of column groups (same result, less work).

    The top-k entries of a row lie in the ``k`` groups of ``group`` columns
    with the largest maxima (without a tie at the k-th group maximum: rows
    with one take the plain path), so only ``k * group`` entries are ranked.
    """
    B, C = scores.shape
    n = C // group
    if n <= k + 1:
        return _select(scores, k, exact_ties)
    body = scores[:, : n * group].view(B, n, group)
    gmax = body.amax(dim=2)
    top = torch.topk(gmax, k + 1, dim=1).values  # sorted: compare k-th and (k+1)-th
    tail = scores[:, n * group :]
    tail_hi = tail.amax(dim=1) if tail.shape[1] else torch.full_like(top[:, 0], -math.inf)
    # plain path where groups tie at the boundary, the row has -inf there, or
    # the tail (columns past the last full group) could hold a top-k entry
    plain = (top[:, k - 1] == top[:, k]) | torch.isinf(top[:, k - 1]) | (tail_hi >= top[:, k - 1])
    gidx = torch.topk(gmax, k, dim=1).indices.sort(dim=1).values  # [B, k], columns ascending
    cand = body.gather(1, gidx[:, :, None].expand(B, k, group)).reshape(B, k * group)
    v, c = _select(cand, k, exact_ties)
    cols = gidx.gather(1, c // group) * group + c % group
    rows = plain.nonzero().flatten()
    if rows.numel():
        pv, pc = _select(scores[rows], k, exact_ties)
        v[rows], cols[rows] = pv, pc
    return v, cols


def _merge(
    run_v: torch.Tensor, run_i: torch.Tensor, new_v: torch.Tensor, new_i: torch.Tensor, k: int
) -> tuple[torch.Tensor, torch.Tensor]:
    """Merge two lexicographically sorted candidate lists whose indices are ``run < new``."""
    v = torch.cat([run_v, new_v], dim=1)
    i = torch.cat([run_i, new_i], dim=1)
    v, order = v.sort(dim=1, descending=True, stable=True)
    return v[:, :k], i.gather(1, order)[:, :k]


def _mask_block(
    s: torch.Tensor,
    exclude: torch.Tensor | None,
    d0: int,
    min_score: float | None,
) -> None:
    """Set excluded entries (``exclude`` ``[B, m]`` global db indices, -1 = none) to -inf."""
    if min_score is not None:
        s.masked_fill_(s < min_score, -math.inf)
    if exclude is not None and exclude.numel():
        local = exclude - d0
        ok = (local >= 0) & (local < s.shape[1])
        if ok.any():
            rows = torch.arange(s.shape[0], device=s.device)[:, None].expand_as(local)
            s[rows[ok], local[ok]] = -math.inf


def _scan(
    q: torch.Tensor,
    db: torch.Tensor,
    k: int,
    exclude: torch.Tensor | None,
    min_score: float | None,
    db_block: int,
    dtype: torch.dtype,
    device: torch.device,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Top-k of one query block (on ``device``) against the whole database, block by block."""
    B = q.shape[0]
    run_v = torch.full((B, 0), -math.inf, device=device)
    run_i = torch.full((B, 0), -1, dtype=torch.long, device=device)
    qd = q.to(dtype)
    # one score buffer for all blocks: fresh large allocations cost page faults
    buf = torch.empty(B * min(db_block, db.shape[0]), dtype=dtype, device=device)
    fbuf = buf if dtype == torch.float32 else torch.empty(buf.shape, device=device)
    for d0 in range(0, db.shape[0], db_block):
        blk = db[d0 : d0 + db_block].to(device=device, dtype=dtype, non_blocking=True)
        C = blk.shape[0]
        s = torch.mm(qd, blk.T, out=buf[: B * C].view(B, C))
        if dtype != torch.float32:
            s = fbuf[: B * C].view(B, C).copy_(s)
        _mask_block(s, exclude, d0, min_score)
        v, i = _select_grouped(s, k, exact_ties=dtype == torch.float32)
        run_v, run_i = _merge(run_v, run_i, v, i + d0, k)
    return run_v, run_i


def _rerank(
    q: torch.Tensor, db: torch.Tensor, cand: torch.Tensor, k: int, sub: int = 64
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact float32 scores of candidates ``cand [B, c]`` (-1 = none), then their top-k."""
    B, c = cand.shape
    exact = torch.full((B, c), -math.inf, device=q.device)
    buf = torch.empty(min(B, sub) * c, db.shape[1], dtype=db.dtype, device=db.device)
    for s in range(0, B, sub):
        idx = cand[s : s + sub]
        n = idx.shape[0]
        vecs = torch.index_select(db, 0, idx.clamp(min=0).flatten().to(db.device), out=buf[: n * c])
        vecs = vecs.to(q.device, torch.float32).view(n, c, -1)
        sc = torch.bmm(vecs, q[s : s + sub, :, None])[..., 0]
        exact[s : s + sub] = sc.masked_fill(idx < 0, -math.inf)
    # lexicographic: sort candidates by index (invalid last), then stably by score
    key = torch.where(cand >= 0, cand, torch.iinfo(torch.long).max)
    key, order = key.sort(dim=1)
    exact = exact.gather(1, order)
    exact, order2 = exact.sort(dim=1, descending=True, stable=True)
    idx = cand.gather(1, order).gather(1, order2)
    return exact[:, :k], idx[:, :k]


def _certified(
    exact_kth: torch.Tensor, left_out_best: torch.Tensor, min_score: float | None
) -> torch.Tensor:
    """Whether no entry left out of the bfloat16 candidates can beat the k-th exact score.

    ``left_out_best`` ``[B]`` is the lowest bfloat16 score among the candidates
    (every entry left out scores at most that); -inf when none was left out.
    """
    bound = left_out_best + BF16_ABS_TOL + BF16_REL_TOL * left_out_best.abs()
    ok = (exact_kth > bound) | torch.isinf(left_out_best)
    if min_score is not None:
        ok |= bound < min_score
    return ok


def _place(
    db: torch.Tensor, dev: torch.device, bf16: bool, memory_budget_mb: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The database as scanned (bfloat16 or float32) and as re-ranked (float32), and where.

    On a GPU each copy moves there when it fits in the free memory beside the
    score blocks; one that does not stays in host memory and is streamed to
    the GPU block by block (slower, but any database size works).
    """
    scan_dtype = torch.bfloat16 if bf16 else torch.float32
    if dev.type == "cpu":
        return db.to(scan_dtype), db.float()
    free = torch.cuda.mem_get_info(dev)[0] if dev.type == "cuda" else float("inf")
    room = 0.9 * free - 4 * memory_budget_mb * 2**20
    scan_bytes = db.numel() * (2 if bf16 else 4)
    f32_bytes = db.numel() * 4 if bf16 else 0
    if scan_bytes > room:
        logger.info(
            "the %.1f GB database does not fit in %s's free memory: streamed from host memory",
            scan_bytes / 1e9, dev,
        )  # fmt: skip
        return db.to(scan_dtype), db.float()
    scan = db.to(dev, dtype=scan_dtype)
    if not bf16:
        return scan, scan
    if scan_bytes + f32_bytes > room:
        logger.info("float32 copy for re-ranking kept in host memory (the GPU holds the bf16 one)")
        return scan, db.float()
    return scan, db.to(dev, dtype=torch.float32)


def topk(
    query: torch.Tensor,
    db: torch.Tensor,
    k: int,
    *,
    exclude: torch.Tensor | None = None,
    min_score: float | None = None,
    memory_budget_mb: float = 512.0,
    device: str | torch.device | None = None,
    precision: str = "fp32",
    margin: int | None = None,
    progress: bool = False,
    stats: TopkStats | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Exact top-k database entries of each query by inner product.

    Args:
        query: ``[Nq, D]`` descriptors (float32 or float16; CPU or device).
        db: ``[Nd, D]`` descriptors.
        k: partners per query (clamped to ``Nd``).
        exclude: ``[Nq]`` or ``[Nq, m]`` database indices never returned for
            that query (-1 pads), e.g. the query's own index.
        min_score: scores below it are dropped.
        memory_budget_mb: bound on one score block and its temporaries.
        device: where to compute (default: CUDA when available, else CPU).
        precision: ``"fp32"`` (exact) or ``"bf16"`` (bfloat16 product, float32
            re-ranking of ``k + margin`` candidates, float32 fallback).
        margin: extra bfloat16 candidates (default ``max(k, 16)``).
    Returns:
        ``(scores [Nq, k] float32, indices [Nq, k] int64)`` on the CPU, each row
        sorted by decreasing score (ties by lower index); missing entries are
        ``-inf`` / ``-1``.
    """
    if query.ndim != 2 or db.ndim != 2 or query.shape[1] != db.shape[1]:
        raise ValueError(f"need [Nq, D] and [Nd, D], got {tuple(query.shape)}, {tuple(db.shape)}")
    if precision not in ("fp32", "bf16"):
        raise ValueError(f"precision must be 'fp32' or 'bf16', not {precision!r}")
    dev = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    Nq, Nd = query.shape[0], db.shape[0]
    k = min(int(k), Nd)
    stats = stats if stats is not None else TopkStats()
    out_v = torch.full((Nq, k), -math.inf)
    out_i = torch.full((Nq, k), -1, dtype=torch.long)
    if Nq == 0 or k <= 0:
        return out_v, out_i
    if exclude is not None:
        exclude = exclude.reshape(Nq, -1).long()
    bf16 = precision == "bf16"
    kc = min(Nd, k + (max(k, 16) if margin is None else int(margin))) if bf16 else k
    qb, dbb = block_sizes(Nq, Nd, memory_budget_mb)
    stats.query_block, stats.db_block = qb, dbb
    db_dev, db_f32 = _place(db, dev, bf16, memory_budget_mb)
    dtype = db_dev.dtype  # bfloat16 or float32: the scanned copy's
    blocks = range(0, Nq, qb)
    bar = Progress(len(blocks), "top-k", "block", enabled=progress, log=logger)
    with bar, exact_fp32():  # float32 products stay float32 (no TF32) whatever the caller set
        for q0 in blocks:
            q = query[q0 : q0 + qb].to(dev, dtype=torch.float32)
            ex = exclude[q0 : q0 + qb].to(dev) if exclude is not None else None
            if not bf16:
                v, i = _scan(q, db_dev, k, ex, min_score, dbb, dtype, dev)
            else:
                cv, ci = _scan(q, db_dev, kc, ex, None, dbb, dtype, dev)
                ci = ci.masked_fill(torch.isinf(cv), -1)
                v, i = _rerank(q, db_f32, ci, k)
                if min_score is not None:
                    low = v < min_score
                    v, i = v.masked_fill(low, -math.inf), i.masked_fill(low, -1)
                left_out = cv[:, -1] if kc < Nd else torch.full_like(cv[:, -1], -math.inf)
                bad = (~_certified(v[:, -1], left_out, min_score)).nonzero().flatten()
                if bad.numel():
                    stats.recomputed += int(bad.numel())
                    exb = ex[bad] if ex is not None else None
                    v[bad], i[bad] = _scan(
                        q[bad], db_f32, k, exb, min_score, dbb, torch.float32, dev
                    )
            i = i.masked_fill(torch.isinf(v), -1)
            out_v[q0 : q0 + qb] = v.cpu()
            out_i[q0 : q0 + qb] = i.cpu()
            stats.blocks += 1
            bar.update()
    logger.debug("top-%d: %s", k, stats)
    return out_v, out_i
