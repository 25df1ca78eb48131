"""Pair lists from a retrieval, pure: top-k rows to ``(query, partner)`` pairs, without
reverse duplicates, plus the sequential neighbours of a walk or video.

:mod:`megaloc_sfm.pairs` does the I/O around them (descriptor files, selections).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)


@dataclass
class Retrieval:
    """Top-k result: ``indices [Nq, k]`` into ``db_names`` (-1 = none), ``scores [Nq, k]``."""

    query_names: list[str]
    db_names: list[str]
    scores: np.ndarray
    indices: np.ndarray
    #: queries and database are photos of two folders whose names may repeat each other's
    #: (``a.jpg`` of one is not ``a.jpg`` of the other): no self-exclusion, no unique default
    two_sets: bool = False


def names_only(queries: Sequence[str], db: Sequence[str] | None = None) -> Retrieval:
    """A Retrieval without partners (``num`` 0): for sequential pairs, which need only names."""
    q = list(queries)
    none = np.zeros((len(q), 0), np.int64)
    return Retrieval(q, list(q if db is None else db), none.astype(np.float32), none)


def unique_pairs(pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """Keep the first of ``(a, b)`` and ``(b, a)``, in order (pure)."""
    if not pairs:
        return []
    ids: dict[str, int] = {}
    a = np.array([ids.setdefault(x, len(ids)) for x, _ in pairs], dtype=np.int64)
    b = np.array([ids.setdefault(y, len(ids)) for _, y in pairs], dtype=np.int64)
    key = np.minimum(a, b) * len(ids) + np.maximum(a, b)
    _, first = np.unique(key, return_index=True)
    return [pairs[i] for i in np.sort(first)]


def sequential_pairs(names: Sequence[str], window: int) -> list[tuple[str, str]]:
    """Each image with its ``window`` successors in sorted order, within its sub-folder (pure)."""
    by_dir: dict[str, list[str]] = {}
    for n in sorted(set(names)):
        by_dir.setdefault(n.rsplit("/", 1)[0] if "/" in n else "", []).append(n)
    out: list[tuple[str, str]] = []
    for group in by_dir.values():
        for i, a in enumerate(group):
            out.extend((a, b) for b in group[i + 1 : i + 1 + window])
    return out


def build_pairs(ret: Retrieval, conf: Mapping[str, Any]) -> list[tuple[str, str]]:
    """Pairs in query order, partners by decreasing score; then unique and sequential rules."""
    db = np.array(ret.db_names, dtype=object)
    pairs: list[tuple[str, str]] = []
    for q, row in zip(ret.query_names, ret.indices, strict=True):
        pairs.extend((q, b) for b in db[row[row >= 0]])
    unique = conf["unique"]
    if unique is None:
        unique = not ret.two_sets and set(ret.query_names) == set(ret.db_names)
    if unique:
        pairs = unique_pairs(pairs)
    window = int(conf["sequential"])
    if window:
        seen = {frozenset(p) for p in pairs}
        extra = [p for p in sequential_pairs(ret.query_names, window) if frozenset(p) not in seen]
        logger.info("Adding %d sequential pair(s) (window %d)", len(extra), window)
        pairs.extend(extra)
    return pairs
