"""Pictures of a pairs file: the pair graph as an adjacency matrix, and retrieval rows.

- :func:`pair_matrix` / :func:`plot_pair_matrix`: the adjacency matrix, images
  sorted by name (matplotlib, Agg backend selected inside the function);
- :func:`save_pair_rows`: one row per sampled query of the pairs file, its
  partners in both columns, ranked by the descriptors when given (drawn by
  :mod:`megaloc_sfm.viz`);
- :func:`visualize_pairs`: both (``megaloc-pairs --visualize``).

Everything here is re-exported by :mod:`megaloc_sfm.viz`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .errors import UserError
from .plotting import pyplot, save_figure

logger = logging.getLogger(__name__)

__all__ = [
    "PAIRS_ONLY_COLOR",
    "UNPAIRED_COLOR",
    "pair_matrix",
    "pair_partners",
    "plot_pair_matrix",
    "save_pair_rows",
    "visualize_pairs",
]

# frame colours, RGB, of the rows of a pairs file ranked by descriptors
PAIRS_ONLY_COLOR: tuple[int, int, int] = (235, 140, 0)  # a partner outside the retrieved
UNPAIRED_COLOR: tuple[int, int, int] = (210, 210, 210)  # retrieved, but not in the pairs file
_CHUNK = 4096  # descriptors read at a time when ranking


class PairPicturesError(UserError, ValueError):
    """Pairs, names, images or descriptors that do not fit together."""


def _check_names(listed: Sequence[str], given: Sequence[str], what: str) -> None:
    missing = sorted(set(listed) - set(given))
    if missing:
        raise PairPicturesError(
            f"{len(missing)} {what} of the pairs are not among the {len(given)} names given, "
            f"e.g. {missing[0]}; give the full list the pairs were made from"
        )


def pair_matrix(
    pairs: Sequence[tuple[str, str]],
    names: Sequence[str] | None = None,
    query_names: Sequence[str] | None = None,
) -> tuple[np.ndarray, list[str], list[str]]:
    """Adjacency matrix of a pairs list, names sorted.

    When the two columns draw on one set of images (mapping pairs), rows and
    columns are the same sorted names and the matrix is symmetric: 1 where the
    pair is listed in one direction, 2 where in both. Otherwise (query ->
    database pairs, or whenever ``query_names`` is given) rows are the sorted
    queries, columns the sorted database images, and the matrix is 1 where listed.

    Args:
        names: every image (mapping pairs) or every database image, when known:
            those in no pair get an empty row/column. Default: the names in the pairs.
        query_names: every query image, when known (query -> database pairs).
    Returns:
        ``(matrix uint8 [R, C], row_names, col_names)``.
    """
    firsts = sorted({a for a, _ in pairs})
    seconds = sorted({b for _, b in pairs})
    shared = set(firsts) & set(seconds)
    if query_names is None and (shared or not pairs):
        rows = cols = sorted(set(firsts) | set(seconds) | set(names or []))
        if names is not None:
            _check_names(rows, names, "image(s)")
    else:
        rows = sorted(set(firsts) | set(query_names or []))
        cols = sorted(set(seconds) | set(names or []))
        if query_names is not None:
            _check_names(firsts, query_names, "query image(s)")
        if names is not None:
            _check_names(seconds, names, "database image(s)")
    r_idx = {n: i for i, n in enumerate(rows)}
    c_idx = {n: i for i, n in enumerate(cols)}
    mat = np.zeros((len(rows), len(cols)), np.uint8)
    if rows is cols:
        directed = {(a, b) for a, b in pairs if a != b}
        for a, b in directed:
            both = (b, a) in directed
            mat[r_idx[a], c_idx[b]] = mat[r_idx[b], c_idx[a]] = 2 if both else 1
    else:
        for a, b in pairs:
            mat[r_idx[a], c_idx[b]] = 1
    return mat, rows, cols


def _axis_label(what: str, count: int, known: bool, unpaired: int) -> str:
    """``database images: 111 of 111 shown, sorted by name (25 in no pair)``, or, when the
    full list is not known, how many of the pairs' own are shown."""
    if known:
        return f"{what}: {count} of {count} shown, sorted by name ({unpaired} in no pair)"
    return f"{what}: {count} shown, those in the pairs (total not known), sorted by name"


def _ticks(axis: Any, names: Sequence[str], rotation: int) -> None:
    """Every name as a tick label up to 40 names, else 8 names spread evenly."""
    from .viz import _shorten

    n = len(names)
    at = list(range(n)) if n <= 40 else sorted({int(i) for i in np.linspace(0, n - 1, 8).round()})
    axis.set_ticks(at)
    axis.set_ticklabels([_shorten(names[i], 18) for i in at], fontsize=7, rotation=rotation)


def plot_pair_matrix(
    pairs: Sequence[tuple[str, str]] | str | Path,
    path: str | Path,
    *,
    title: str | None = None,
    size_inches: float = 7.0,
    dpi: int = 120,
    names: Sequence[str] | None = None,
    query_names: Sequence[str] | None = None,
) -> Path:
    """Write the adjacency matrix of ``pairs`` (a list or a pairs file) as a PNG.

    The picture is ``size_inches * dpi`` pixels square. ``names`` / ``query_names``
    are the full lists of images / database images and of queries when known (see
    :func:`pair_matrix`); the axis labels say how many images are shown, and of how
    many when the list is known. Image names label every tick up to 40 images,
    otherwise 8 ticks spread along the axis.
    """
    plt = pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    if isinstance(pairs, str | Path):
        from .io.pairs import read_pairs

        pairs = read_pairs(pairs)
    mat, rows, cols = pair_matrix(pairs, names, query_names)
    symmetric = rows is cols
    cmap = ListedColormap(["#ffffff", "#8fb8e8", "#08306b"])
    fig, ax = plt.subplots(figsize=(size_inches, size_inches), dpi=dpi)
    try:
        ax.imshow(
            mat,
            cmap=cmap,
            vmin=0,
            vmax=2,
            interpolation="nearest",
            aspect="equal" if symmetric else "auto",
        )
        _ticks(ax.xaxis, cols, 90)
        _ticks(ax.yaxis, rows, 0)
        linked = mat > 0
        row_free, col_free = int((~linked.any(1)).sum()), int((~linked.any(0)).sum())
        x_what, y_what = ("images", "images") if symmetric else ("database images", "queries")
        y_known = names is not None if symmetric else query_names is not None
        ax.set_xlabel(_axis_label(x_what, len(cols), names is not None, col_free), fontsize=9)
        ax.set_ylabel(_axis_label(y_what, len(rows), y_known, row_free), fontsize=9)
        n_img = len(rows) if symmetric else len(rows) + len(cols)
        n_distinct = int(linked.sum()) // 2 if symmetric else int(linked.sum())
        per = float(linked.sum(1).mean()) if len(rows) else 0.0
        ax.set_title(
            title
            or f"{len(pairs)} pairs ({n_distinct} distinct), {n_img} images, "
            f"{per:.1f} partners per {'image' if symmetric else 'query'}"
        )
        if symmetric:
            handles = [
                Patch(color=cmap(i), label=f"listed {w}")
                for i, w in ((1, "one way"), (2, "both ways"))
            ]
            ax.legend(handles=handles, loc="upper center", bbox_to_anchor=(0.5, -0.16), ncol=2,
                      fontsize=8, frameon=False)  # fmt: skip
        return save_figure(fig, path, dpi)
    finally:
        plt.close(fig)


def pair_partners(pairs: Sequence[tuple[str, str]]) -> tuple[dict[str, list[str]], bool]:
    """Each query's partners in file order, and whether the pairs are mapping pairs.

    Mapping pairs (the two columns share images): every image with the images it is
    paired with in either column (``--unique`` lists ``15 21`` and drops ``21 15``: 15
    is still 21's partner). Query -> database pairs: each first name with its second
    names.
    """
    mapping = bool({a for a, _ in pairs} & {b for _, b in pairs})
    partners: dict[str, dict[str, None]] = {}
    for a, b in pairs:
        if a == b:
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
) -> tuple[list[str], np.ndarray]:  # fmt: skip
    """``(candidates, sims [Q, N])``: every name of the descriptor file(s) (but the queries
    of query -> database pairs) scored against each query, read a chunk at a time; a
    query's own entry is -inf. The queries and their partners must have a descriptor."""
    from .io.h5 import read_descriptors

    files, known = _described(descriptors)
    exclude = set() if mapping else set(partners)
    missing = sorted({n for q in queries for n in (q, *partners[q])} - set(known))
    if missing:
        raise PairPicturesError(
            f"{len(missing)} image(s) of the pairs have no descriptor in "
            f"{', '.join(map(str, files))}, e.g. {missing[0]}; give the descriptor file(s) of "
            "every image of the pairs (queries and database)"
        )
    _, qv = read_descriptors(files, queries)
    cands = [n for n in known if n not in exclude]
    sims = np.full((len(queries), len(cands)), -np.inf, np.float32)
    for i in range(0, len(cands), _CHUNK):
        _, vecs = read_descriptors(files, cands[i : i + _CHUNK])
        sims[:, i : i + len(vecs)] = qv @ vecs.T
    where = {n: j for j, n in enumerate(cands)}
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
    extra = sorted((p for p in partners if p not in top), key=lambda p: rank.get(p, (1 << 62,)))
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
            partners are): query -> database pairs of two folders.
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
    query_dir = image_dir if query_dir is None else Path(query_dir)
    partners, mapping = pair_partners(pairs)
    queries = sorted(partners)
    if num_queries > 0 and len(queries) > num_queries:
        pick = np.linspace(0, len(queries) - 1, num_queries).round().astype(int)
        queries = [queries[i] for i in sorted(set(pick.tolist()))]
    if descriptors is not None:
        cands, sims = _similarities(descriptors, queries, partners, mapping)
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


def visualize_pairs(
    pairs_path: str | Path,
    image_dir: str | Path,
    out_dir: str | Path,
    descriptors: str | Path | Sequence[str | Path] | None = None,
    num_queries: int = 8,
    k: int = 5,
    tile_height: int = 200,
    *,
    num: int | None = None,
) -> list[Path]:
    """Pictures of a pairs file: ``out_dir/rows/*.png`` (:func:`save_pair_rows`) and
    ``out_dir/pair_matrix.png`` (:func:`plot_pair_matrix`; with ``descriptors`` that
    name every image of mapping pairs, the images in no pair are shown too). Descriptors
    that lack images of the pairs (the queries' only, of query -> database pairs) are
    not used: the rows are then drawn unranked, with a warning.

    Returns:
        the written paths, the matrix last.
    """
    from .io.pairs import read_pairs

    pairs = read_pairs(pairs_path)
    out_dir = Path(out_dir)
    names = None
    if descriptors is not None:
        files, names = _described(descriptors)
        lacking = sorted({n for pair in pairs for n in pair} - set(names))
        if lacking:
            logger.warning(
                "the rows of %s are drawn unranked: %d of its images have no descriptor in %s "
                "(e.g. %s)", pairs_path, len(lacking), ", ".join(map(str, files)), lacking[0],
            )  # fmt: skip
            descriptors = names = None
    written = save_pair_rows(
        pairs, image_dir, out_dir / "rows", descriptors, num_queries, k, tile_height, num=num
    )
    names = names if pair_partners(pairs)[1] else None  # a database list is not known
    written.append(plot_pair_matrix(pairs, out_dir / "pair_matrix.png", names=names))
    logger.info("wrote %d pictures to %s", len(written), out_dir)
    return written
