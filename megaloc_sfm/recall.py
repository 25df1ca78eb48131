"""Recall@N maths for place recognition: pure functions on rankings and positives.

:mod:`megaloc_sfm.evaluate` does the I/O around them; the trainer's validation
(:mod:`megaloc_sfm.train.validate`) calls :func:`first_positive_rank` and
:func:`recall_from_ranks` directly.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .errors import UserError


class EvaluationError(UserError, ValueError):
    """An evaluation that cannot run as asked (no positives, outputs in the way)."""


def first_positive_rank(ranked: np.ndarray, positives: Sequence[np.ndarray]) -> np.ndarray:
    """0-based rank of the first positive in each query's ranking, or -1 if none.

    Args:
        ranked: int ``[Nq, K]`` database indices, best first (-1 = no entry).
        positives: ``Nq`` arrays of positive database indices.
    Returns:
        int64 ``[Nq]``.
    """
    ranked = np.asarray(ranked)
    if len(positives) != len(ranked):
        raise ValueError(f"{len(ranked)} rankings but {len(positives)} positive lists")
    out = np.full(len(ranked), -1, np.int64)
    for i, (row, pos) in enumerate(zip(ranked, positives, strict=True)):
        hit = np.flatnonzero(np.isin(row, np.asarray(pos)) & (row >= 0))
        if hit.size:
            out[i] = hit[0]
    return out


def recall_at_n(
    ranked: np.ndarray, positives: Sequence[np.ndarray], ns: Sequence[int] = (1, 5, 10, 20)
) -> dict[int, float]:
    """Recall@N in percent over the queries given (all must have a positive).

    Args:
        ranked: int ``[Nq, K]`` database indices, best first. With K < N
            (a small database) recall@N uses all K.
        positives: ``Nq`` non-empty arrays of positive database indices.
        ns: the N values.
    Returns:
        ``{N: percent}``.
    """
    if any(len(p) == 0 for p in positives):
        raise ValueError("recall_at_n: every query must have a positive; leave the others out")
    if len(positives) == 0:
        raise ValueError("recall_at_n: no query to evaluate")
    return recall_from_ranks(first_positive_rank(ranked, positives), ns)


def recall_from_ranks(first: np.ndarray, ns: Sequence[int]) -> dict[int, float]:
    """Recall@N in percent from each query's first-positive rank (``-1``: a miss at every N).

    Args:
        first: int ``[Nq]`` 0-based ranks, as :func:`first_positive_rank` gives.
    """
    first = np.asarray(first)
    if first.size == 0:
        raise ValueError("recall: no query to evaluate")
    return {int(n): float(100.0 * np.mean((first >= 0) & (first < n))) for n in ns}


def drop_self(
    indices: np.ndarray, scores: np.ndarray, self_index: np.ndarray, k: int
) -> tuple[np.ndarray, np.ndarray]:
    """Each query's ranking without its own database entry, cut to ``k``.

    Args:
        indices, scores: ``[Nq, K]`` rankings, best first, with ``K >= k + 1`` where
            a query has an entry of its own (``K >= k`` otherwise).
        self_index: int ``[Nq]``: the database index of the query itself, ``-1`` if none.
    Returns:
        ``(indices [Nq, k], scores [Nq, k])``.
    """
    keep = np.asarray(indices) != np.asarray(self_index)[:, None]
    order = np.argsort(~keep, axis=1, kind="stable")[:, :k]  # kept entries first, in order
    return np.take_along_axis(indices, order, 1), np.take_along_axis(scores, order, 1)


def split_recall_ns(ns: Sequence[int], num_database: int) -> tuple[list[int], dict[str, Any]]:
    """The N values worth reporting on a database of ``num_database`` images.

    With N >= the database size every database image is retrieved, so every
    query with a positive counts and recall@N is 100% whatever the model does:
    such N are left out. Returns ``(kept, left_out)``, ``left_out`` being ``{}``
    or ``{"N": [...], "reason": "..."}`` (for the JSON report). Raises
    EvaluationError when no N is left.
    """
    kept = [int(n) for n in ns if n < num_database]
    dropped = [int(n) for n in ns if n >= num_database]
    if not dropped:
        return kept, {}
    listed = ", ".join(f"R@{n}" for n in dropped)
    reason = (
        f"{listed} left out: not smaller than the {num_database} database image(s), so "
        "every query would count (100% whatever the ranking)"
    )
    if not kept:
        raise EvaluationError(
            f"nothing to report: {reason}; use a larger database or smaller recall_at values"
        )
    return kept, {"N": dropped, "reason": reason}


def format_recall_table(result: Mapping[str, Any]) -> str:
    """The terminal table of a result dict (as returned by :func:`evaluate`)."""
    recall = result["recall"]
    keys = list(recall)
    head = "  ".join(f"{'R@' + str(k):>7}" for k in keys)
    vals = "  ".join(f"{recall[k]:7.2f}" for k in keys)
    lines = [
        f"recall on {result['num_evaluated']} queries, {result['num_database']} database images"
        f" (ground truth: {result['ground_truth']})",
        head,
        vals,
    ]
    left_out = result.get("recall_left_out") or {}
    if left_out:
        lines.append(left_out["reason"])
    if result["num_without_positive"]:
        names = result.get("queries_without_positive") or []
        shown = ", ".join(names[:5]) + (" ..." if len(names) > 5 else "")
        how = "left out" if result["num_evaluated"] < result["num_queries"] else "counted as misses"
        lines.append(
            f"{result['num_without_positive']} query image(s) have no positive and were {how}: "
            f"{shown}"
        )
    if result.get("num_self_matches"):
        lines.append(
            f"{result['num_self_matches']} query image(s) are also database images: each was "
            "left out of its own ranking and positives"
        )
    return "\n".join(lines)
