"""Pictures of a pairs file: the pair graph as an adjacency matrix, and retrieval rows.

- :func:`pair_matrix` / :func:`plot_pair_matrix`: the adjacency matrix, images
  sorted by name (matplotlib, Agg backend selected inside the function);
- :func:`save_pair_rows`: one retrieval row per sampled query of the pairs
  file (drawn by :mod:`megaloc_sfm.viz`);
- :func:`visualize_pairs`: both (``megaloc-pairs --visualize``).

Everything here is re-exported by :mod:`megaloc_sfm.viz`.
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .plotting import pyplot, save_figure

logger = logging.getLogger(__name__)

__all__ = ["pair_matrix", "plot_pair_matrix", "save_pair_rows", "visualize_pairs"]


def pair_matrix(
    pairs: Sequence[tuple[str, str]],
) -> tuple[np.ndarray, list[str], list[str]]:
    """Adjacency matrix of a pairs list, names sorted.

    When the two columns draw on one set of images (mapping pairs), rows and
    columns are the same sorted names and the matrix is symmetric: 1 where the
    pair is listed in one direction, 2 where in both. Otherwise (query ->
    database pairs) rows are the sorted first names, columns the sorted second
    names, and the matrix is 1 where listed.

    Returns:
        ``(matrix uint8 [R, C], row_names, col_names)``.
    """
    firsts = sorted({a for a, _ in pairs})
    seconds = sorted({b for _, b in pairs})
    shared = set(firsts) & set(seconds)
    if shared or not pairs:
        rows = cols = sorted(set(firsts) | set(seconds))
    else:
        rows, cols = firsts, seconds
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


def plot_pair_matrix(
    pairs: Sequence[tuple[str, str]] | str | Path,
    path: str | Path,
    *,
    title: str | None = None,
    size_inches: float = 7.0,
    dpi: int = 120,
) -> Path:
    """Write the adjacency matrix of ``pairs`` (a list or a pairs file) as a PNG.

    The picture is ``size_inches * dpi`` pixels square. Image names label the
    axes when there are at most 40; otherwise the axes show sorted indices.
    """
    from .viz import _shorten

    plt = pyplot()
    from matplotlib.colors import ListedColormap
    from matplotlib.patches import Patch

    if isinstance(pairs, str | Path):
        from .io.pairs import read_pairs

        pairs = read_pairs(pairs)
    mat, rows, cols = pair_matrix(pairs)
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
        if len(cols) <= 40:
            ax.set_xticks(range(len(cols)))
            ax.set_xticklabels([_shorten(n, 18) for n in cols], fontsize=7, rotation=90)
        if len(rows) <= 40:
            ax.set_yticks(range(len(rows)))
            ax.set_yticklabels([_shorten(n, 18) for n in rows], fontsize=7)
        ax.set_xlabel("images (sorted by name)" if symmetric else "database images")
        ax.set_ylabel("images (sorted by name)" if symmetric else "query images")
        linked = mat > 0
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
                Patch(color=cmap(1), label="listed one way"),
                Patch(color=cmap(2), label="listed both ways"),
            ]
            ax.legend(
                handles=handles,
                loc="upper center",
                bbox_to_anchor=(0.5, -0.16),
                ncol=2,
                fontsize=8,
                frameon=False,
            )
        return save_figure(fig, path, dpi)
    finally:
        plt.close(fig)


def save_pair_rows(
    pairs: Sequence[tuple[str, str]] | str | Path,
    image_dir: str | Path,
    out_dir: str | Path,
    descriptors: str | Path | Sequence[str | Path] | None = None,
    num_queries: int = 8,
    k: int = 5,
    tile_height: int = 200,
) -> list[Path]:
    """Retrieval rows of a pairs file (a list or a pairs file): ``out_dir/NNNN_<query>.png``.

    Queries are the first names of the pairs, ``num_queries`` of them sampled
    evenly in name order (``num_queries <= 0``: all); each row shows up to
    ``k`` of a query's partners in file order (the retrieval rank for MegaLoc
    pairs), or by descriptor similarity when ``descriptors`` (h5) is given,
    which also prints the scores. Frames are grey: pairs carry no ground truth.

    Returns:
        the written paths, in query name order.
    """
    from .viz import picture_name, save_retrieval_row

    if k < 1:
        raise ValueError(f"k must be at least 1 (partners per row), got {k}")
    if isinstance(pairs, str | Path):
        from .io.pairs import read_pairs

        pairs = read_pairs(pairs)
    out_dir = Path(out_dir)
    partners: dict[str, list[str]] = {}
    for a, b in pairs:
        partners.setdefault(a, [])
        if b not in partners[a]:
            partners[a].append(b)
    queries = sorted(partners)
    if num_queries > 0 and len(queries) > num_queries:
        pick = np.linspace(0, len(queries) - 1, num_queries).round().astype(int)
        queries = [queries[i] for i in sorted(set(pick.tolist()))]
    desc: dict[str, np.ndarray] = {}
    if descriptors is not None:
        from .io.h5 import read_descriptors

        needed = sorted(set(queries) | {b for q in queries for b in partners[q]})
        names, vecs = read_descriptors(descriptors, needed)
        desc = dict(zip(names, vecs, strict=True))
    written: list[Path] = []
    for i, q in enumerate(queries):
        cands = partners[q]
        scores = None
        if desc:
            sims = np.array([float(desc[q] @ desc[c]) for c in cands])
            order = np.argsort(-sims, kind="stable")[:k]
            cands, scores = [cands[j] for j in order], sims[order].tolist()
        cands = cands[:k]
        written.append(
            save_retrieval_row(
                Path(image_dir) / q,
                [Path(image_dir) / c for c in cands],
                out_dir / picture_name(i, q),
                scores,
                None,
                query_label=q,
                labels=cands,
                tile_height=tile_height,
            )
        )
    return written


def visualize_pairs(
    pairs_path: str | Path,
    image_dir: str | Path,
    out_dir: str | Path,
    descriptors: str | Path | Sequence[str | Path] | None = None,
    num_queries: int = 8,
    k: int = 5,
    tile_height: int = 200,
) -> list[Path]:
    """Pictures of a pairs file: ``out_dir/rows/*.png`` (:func:`save_pair_rows`) and
    ``out_dir/pair_matrix.png`` (:func:`plot_pair_matrix`).

    Returns:
        the written paths, the matrix last.
    """
    from .io.pairs import read_pairs

    pairs = read_pairs(pairs_path)
    out_dir = Path(out_dir)
    written = save_pair_rows(
        pairs, image_dir, out_dir / "rows", descriptors, num_queries, k, tile_height
    )
    written.append(plot_pair_matrix(pairs, out_dir / "pair_matrix.png"))
    logger.info("wrote %d pictures to %s", len(written), out_dir)
    return written
