"""Pictures of a pairs file: the pair graph as an adjacency matrix, and retrieval rows.

- :func:`pair_matrix` / :func:`plot_pair_matrix`: the adjacency matrix, images
  sorted by name (matplotlib, Agg backend selected inside the function);
- :func:`save_pair_rows` (:mod:`megaloc_sfm.viz_pair_rows`): one row per sampled
  query of the pairs file, ranked by the descriptors when given;
- :func:`visualize_pairs`: both (``megaloc-pairs --visualize``).

Everything here is re-exported by :mod:`megaloc_sfm.viz`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .plotting import pyplot, save_figure
from .viz_pair_rows import (
    PAIRS_ONLY_COLOR,
    UNPAIRED_COLOR,
    PairPicturesError,
    _described,
    pair_partners,
    save_pair_rows,
)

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
    db_descriptors: str | Path | Sequence[str | Path] | None = None,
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
        needed = {n for pair in pairs for n in pair}
        if db_descriptors is not None:  # query -> database: each side in its own files
            dfiles, dnames = _described(db_descriptors)
            files = [*files, *dfiles]
            needed = {a for a, _ in pairs} - set(names) | {b for _, b in pairs} - set(dnames)
            names = None  # the matrix's database list: its descriptors, not the queries'
        lacking = sorted(needed - set(names or ()))
        if lacking:
            logger.warning(
                "the rows of %s are drawn unranked: %d of its images have no descriptor in %s "
                "(e.g. %s)", pairs_path, len(lacking), ", ".join(map(str, files)), lacking[0],
            )  # fmt: skip
            descriptors = db_descriptors = names = None
    written = save_pair_rows(
        pairs, image_dir, out_dir / "rows", descriptors, num_queries, k, tile_height, num=num,
        db_descriptors=db_descriptors,
    )  # fmt: skip
    names = names if pair_partners(pairs)[1] else None  # a database list is not known
    written.append(plot_pair_matrix(pairs, out_dir / "pair_matrix.png", names=names))
    logger.info("wrote %d pictures to %s", len(written), out_dir)
    return written
