"""Retrieval rows of a pairs file: each sampled query with its partners, ranked by the
descriptors when they are given (drawn by :mod:`megaloc_sfm.viz`; re-exported by
:mod:`megaloc_sfm.viz_pairs` and :mod:`megaloc_sfm.viz`)."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import UserError

__all__ = ["PAIRS_ONLY_COLOR", "UNPAIRED_COLOR", "PairPicturesError", "pair_partners",
           "save_pair_rows"]  # fmt: skip

# frame colours, RGB, of the rows of a pairs file ranked by descriptors
PAIRS_ONLY_COLOR: tuple[int, int, int] = (235, 140, 0)  # a partner outside the retrieved
UNPAIRED_COLOR: tuple[int, int, int] = (210, 210, 210)  # retrieved, but not in the pairs file
_CHUNK = 4096  # descriptors read at a time when ranking


class PairPicturesError(UserError, ValueError):
    """Pairs, names, images or descriptors that do not fit together."""


def pair_partners(
    pairs: Sequence[tuple[str, str]], mapping: bool | None = None
) -> tuple[dict[str, list[str]], bool]:
    """Each query's partners in file order, and whether the pairs are mapping pairs.

    Mapping pairs (by default: the two columns share images): every image with the
    images it is paired with in either column (``--unique`` lists ``15 21`` and drops
    ``21 15``: 15 is still 21's partner). Query -> database pairs (``mapping=False``,
    e.g. queries in a folder of their own, whose names may repeat the database's):
    each first name with its second names.
    """
    if mapping is None:
        mapping = bool({a for a, _ in pairs} & {b for _, b in pairs})
    partners: dict[str, dict[str, None]] = {}
    for a, b in pairs:
        if a == b and mapping:  # an image with itself; of two folders, two photos
            continue
        partners.setdefault(a, {})[b] = None
        if mapping:
            partners.setdefault(b, {})[a] = None
    return {q: list(v) for q, v in partners.items()}, mapping


def _described(descriptors: str | Path | Sequence[str | Path]) -> tuple[list[Path], list[str]]:
    """``(files, sorted names)`` of descriptor file(s)."""
    from .io.h5 import list_names

    descriptors = [descriptors] if isinstance(descriptors, str | Path) else descriptors
    files = [Path(f) for f in descriptors]
    return files, sorted({n for f in files for n in list_names(f)})


def _similarities(
    descriptors: str | Path | Sequence[str | Path], queries: Sequence[str],
    partners: dict[str, list[str]], mapping: bool,
    db_descriptors: str | Path | Sequence[str | Path] | None = None, two_folders: bool = False,
) -> tuple[list[str], np.ndarray]:  # fmt: skip
    """``(candidates, sims [Q, N])``: every name of the database descriptor file(s)
    (``db_descriptors``; default ``descriptors`` but the queries of query -> database
    pairs) scored against each query, read a chunk at a time; a query's own entry of a
    shared file is -inf (not when the queries are photos of another folder:
    ``two_folders``, or files recording other ``image_root``s). The queries and their
    partners must have a descriptor."""
    from .io.h5 import read_descriptors
    from .pairs_select import two_photo_sets

    qfiles, qknown = _described(descriptors)
    dfiles, dknown = (qfiles, qknown) if db_descriptors is None else _described(db_descriptors)
    exclude = set() if mapping or db_descriptors is not None else set(partners)
    missing = sorted(set(queries) - set(qknown))
    missing += sorted({n for q in queries for n in partners[q]} - set(dknown))
    if missing:
        raise PairPicturesError(
            f"{len(missing)} image(s) of the pairs have no descriptor in "
            f"{', '.join(map(str, dict.fromkeys([*qfiles, *dfiles])))}, e.g. {missing[0]}; give "
            "the descriptor file(s) of every image of the pairs (queries and database)"
        )
    _, qv = read_descriptors(qfiles, queries)
    cands = [n for n in dknown if n not in exclude]
    sims = np.full((len(queries), len(cands)), -np.inf, np.float32)
    for i in range(0, len(cands), _CHUNK):
        _, vecs = read_descriptors(dfiles, cands[i : i + _CHUNK])
        sims[:, i : i + len(vecs)] = qv @ vecs.T
    # a query is never its own candidate, unless the two sides are photos of two folders
    two_sets = two_folders or (db_descriptors is not None and two_photo_sets(qfiles, dfiles))
    where = {} if two_sets else {n: j for j, n in enumerate(cands)}
    for qi, q in enumerate(queries):
        if q in where:
            sims[qi, where[q]] = -np.inf
    return cands, sims


def _ranked_row(
    q: str, partners: list[str], cands: list[str], sims: np.ndarray, k: int, num: int
) -> dict[str, Any]:
    """The tiles of one query ranked by descriptors: its top ``k``, then (orange) up to ``k``
    partners of the pairs file outside its top ``num``, by rank."""
    order = [int(j) for j in np.argsort(-sims, kind="stable") if np.isfinite(sims[j])]
    rank = {cands[j]: (r + 1, float(sims[j])) for r, j in enumerate(order)}
    top, shown = {cands[j] for j in order[:num]}, min(k, len(order))
    first = {cands[j] for j in order[:k]}  # drawn already: not again in orange
    extra = sorted((p for p in partners if p not in top and p not in first),
                   key=lambda p: rank.get(p, (1 << 62,)))  # fmt: skip
    names = [cands[j] for j in order[:k]] + extra[:k]
    notes = ["" if n in partners else "not in pairs" for n in names[:shown]]
    notes += ["pairs only"] * (len(names) - shown)
    colors = {"": None, "not in pairs": UNPAIRED_COLOR, "pairs only": PAIRS_ONLY_COLOR}
    more = (
        f"; orange: {min(k, len(extra))} of its {len(extra)} pairs-file partner(s) outside the "
        f"top {num} (not retrieved: sequential or other partners)"
        if extra
        else f"; every pairs-file partner is in the top {num}"
    )
    return {
        "names": names,
        "ranks": [rank[n][0] if n in rank else None for n in names],
        "scores": [rank[n][1] if n in rank else None for n in names],
        "notes": notes,
        "colors": [colors[t] for t in notes],
        "title": f"{q}: top {shown} of {len(order)} images by descriptor similarity (true "
        f"ranks; grey: in the pairs file, light grey: not in it){more}",
    }


def save_pair_rows(
    pairs: Sequence[tuple[str, str]] | str | Path,
    image_dir: str | Path,
    out_dir: str | Path,
    descriptors: str | Path | Sequence[str | Path] | None = None,
    num_queries: int = 8,
    k: int = 5,
    tile_height: int = 200,
    *,
    query_dir: str | Path | None = None,
    num: int | None = None,
    db_descriptors: str | Path | Sequence[str | Path] | None = None,
) -> list[Path]:
    """Rows of a pairs file (a list or a pairs file): ``out_dir/NNNN_<query>.png``.

    Queries (:func:`pair_partners`: every image of mapping pairs, the first names
    of query -> database pairs) are sampled evenly in name order, ``num_queries``
    of them (``<= 0``: all). Without ``descriptors`` a row shows the first ``k``
    partners in file order, captioned ``partner`` (a pairs file holds no rank). With
    ``descriptors`` (h5 files of every image) a row shows the query's top ``k`` by
    similarity among the descriptors' images (but the other queries of query ->
    database pairs), captioned with their true rank and score, light grey when the
    pair is not in the file; then, framed orange, up to ``k`` partners of the file
    outside the top ``num`` (default ``k``; megaloc-pairs' ``--num``): the partners
    that were not retrieved (``--sequential``, other sources). A title line says so.

    Args:
        query_dir: where the queries are read (default ``image_dir``, where the
            partners are): the pairs are then query -> database pairs of two folders,
            whose names may repeat each other.
        db_descriptors: the database's descriptor file(s), when ``descriptors`` are
            the queries' only (their names may repeat the database's).
    Returns:
        the written paths, in query name order.
    """
    from .viz import picture_name, save_retrieval_row

    if k < 1:
        raise ValueError(f"k must be at least 1 (partners per row), got {k}")
    if isinstance(pairs, str | Path):
        from .io.pairs import read_pairs

        pairs = read_pairs(pairs)
    num = k if num is None else num
    out_dir, image_dir = Path(out_dir), Path(image_dir)
    two_sets = query_dir is not None or db_descriptors is not None
    query_dir = image_dir if query_dir is None else Path(query_dir)
    partners, mapping = pair_partners(pairs, False if two_sets else None)
    queries = sorted(partners)
    if num_queries > 0 and len(queries) > num_queries:
        pick = np.linspace(0, len(queries) - 1, num_queries).round().astype(int)
        queries = [queries[i] for i in sorted(set(pick.tolist()))]
    if descriptors is not None:
        two_folders = query_dir.resolve() != image_dir.resolve()
        repeated = set(partners) & {n for ps in partners.values() for n in ps}
        if two_folders and db_descriptors is None and repeated:
            raise PairPicturesError(
                f"queries and database images of the pairs share names ({sorted(repeated)[0]}"
                ", ...): one descriptor file cannot hold both; give the database's descriptors "
                "apart (--db-descriptors)"
            )
        cands, sims = _similarities(
            descriptors, queries, partners, mapping, db_descriptors, two_folders
        )
    rows = []
    for i, q in enumerate(queries):
        if descriptors is not None:
            row = _ranked_row(q, partners[q], cands, sims[i], k, num)
        else:
            names = partners[q][:k]
            both = " (either column)" if mapping else ""
            title = (
                f"{q}: {len(partners[q])} partner(s) in the pairs file{both}, the first "
                f"{len(names)} in file order; no retrieval rank (give descriptors to rank them)"
            )
            row = {"names": names, "ranks": [None] * len(names), "scores": None, "title": title}
        names = row.pop("names")
        paths = [query_dir / q] + [image_dir / n for n in names]
        lost = [str(p) for p in paths if not p.is_file()]
        if lost:  # before any picture is drawn
            raise PairPicturesError(
                f"image not found: {lost[0]}; give the folder the pairs' names are relative "
                "to (and the queries' folder when they are elsewhere)"
            )
        rows.append((i, q, paths, names, row))
    written: list[Path] = []
    for i, q, paths, names, row in rows:
        scores = row.pop("scores")
        written.append(save_retrieval_row(paths[0], paths[1:], out_dir / picture_name(i, q),
                                          scores, None, query_label=q, labels=names,
                                          tile_height=tile_height, **row))  # fmt: skip
    return written
