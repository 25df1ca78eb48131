"""Pictures of retrieval results and of pair graphs (PNG).

- retrieval rows: the query, then its top-k retrieved images, each framed
  green when it is a positive, red when it is not (grey without ground
  truth), captioned with rank and score, as in the MegaLoc paper's figures;
- the pair graph as an adjacency matrix, images sorted by name.

Rows are drawn with OpenCV into arrays (so the frame colours are exact and
testable); the matrix and the reconstruction plot (:mod:`megaloc_sfm.viz_sfm`,
re-exported here) use matplotlib with the Agg backend, selected inside the
functions.
"""

from __future__ import annotations

import logging
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .viz_sfm import plot_reconstruction_topdown, topdown_frame

logger = logging.getLogger(__name__)

__all__ = [
    "NEGATIVE_COLOR",
    "POSITIVE_COLOR",
    "QUERY_COLOR",
    "UNKNOWN_COLOR",
    "compose_retrieval_row",
    "pair_matrix",
    "plot_pair_matrix",
    "plot_reconstruction_topdown",
    "save_retrieval_row",
    "save_retrieval_rows",
    "topdown_frame",
    "visualize_pairs",
]

# frame colours, RGB
POSITIVE_COLOR: tuple[int, int, int] = (0, 170, 0)
NEGATIVE_COLOR: tuple[int, int, int] = (220, 0, 0)
QUERY_COLOR: tuple[int, int, int] = (40, 90, 200)
UNKNOWN_COLOR: tuple[int, int, int] = (150, 150, 150)
_BACKGROUND = 255
_GAP = 12


def _fit(image: np.ndarray, height: int, max_aspect: float = 2.0) -> np.ndarray:
    """Resize to ``height`` keeping the aspect; centre-crop wider than ``max_aspect``."""
    import cv2

    h, w = image.shape[:2]
    width = max(1, round(w * height / h))
    interp = cv2.INTER_AREA if height < h else cv2.INTER_LINEAR
    out = cv2.resize(image, (width, height), interpolation=interp)
    limit = round(max_aspect * height)
    if width > limit:
        x0 = (width - limit) // 2
        out = out[:, x0 : x0 + limit]
    return np.ascontiguousarray(out)


def _shorten(text: str, max_chars: int) -> str:
    return text if len(text) <= max_chars else "..." + text[-(max_chars - 3) :]


def compose_retrieval_row(
    query: np.ndarray,
    retrieved: Sequence[np.ndarray],
    scores: Sequence[float] | None = None,
    positives: Sequence[bool | None] | None = None,
    *,
    query_label: str = "",
    labels: Sequence[str] | None = None,
    tile_height: int = 240,
    border: int | None = None,
) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """Draw one retrieval row into an array.

    Args:
        query: uint8 RGB ``[H, W, 3]``; retrieved: k such images, in rank order.
        scores: k similarities (printed with 3 decimals) or None.
        positives: per retrieved image True (green frame), False (red) or
            None (grey: no ground truth); None means all unknown.
        query_label / labels: names printed under the tiles (shortened).
        tile_height: image height in pixels; border: frame width (default
            tile_height // 30, at least 4).
    Returns:
        ``(canvas, boxes)``: uint8 RGB canvas, and for the query then each
        retrieved image the outer box ``(x0, y0, x1, y1)`` of its frame
        (exclusive ends); the frame is the ``border``-wide band inside it.
    """
    import cv2

    k = len(retrieved)
    positives = [None] * k if positives is None else list(positives)
    if len(positives) != k or (scores is not None and len(scores) != k):
        raise ValueError("retrieved, scores and positives must have the same length")
    b = max(4, tile_height // 30) if border is None else border
    tiles = [_fit(query, tile_height)] + [_fit(im, tile_height) for im in retrieved]
    colors = [QUERY_COLOR] + [
        UNKNOWN_COLOR if p is None else POSITIVE_COLOR if p else NEGATIVE_COLOR for p in positives
    ]
    scale = max(0.35, tile_height / 480.0)
    line_h = round(30 * scale)
    caption_h = 2 * line_h + 8
    width = _GAP + sum(t.shape[1] + 2 * b + _GAP for t in tiles)
    height = _GAP + tile_height + 2 * b + caption_h + _GAP
    canvas = np.full((height, width, 3), _BACKGROUND, np.uint8)
    boxes: list[tuple[int, int, int, int]] = []
    x = _GAP
    for i, (tile, color) in enumerate(zip(tiles, colors, strict=True)):
        tw = tile.shape[1]
        box = (x, _GAP, x + tw + 2 * b, _GAP + tile_height + 2 * b)
        canvas[box[1] : box[3], box[0] : box[2]] = color
        canvas[box[1] + b : box[3] - b, box[0] + b : box[2] - b] = tile
        boxes.append(box)
        if i == 0:
            first, second = "query", query_label
        else:
            first = f"#{i}" + ("" if scores is None else f"  {float(scores[i - 1]):.3f}")
            second = "" if labels is None else labels[i - 1]
        max_chars = max(6, int((tw + 2 * b) / (18 * scale)))
        for j, text in enumerate((first, _shorten(second, max_chars))):
            if not text:
                continue
            org = (x + 2, box[3] + (j + 1) * line_h)
            cv2.putText(
                canvas,
                text,
                org,
                cv2.FONT_HERSHEY_SIMPLEX,
                0.8 * scale if j else scale,
                (0, 0, 0) if j else color,
                max(1, round(2 * scale)) if j == 0 else 1,
                cv2.LINE_AA,
            )
        x = box[2] + _GAP
    return canvas, boxes


def save_png(image: np.ndarray, path: str | Path) -> Path:
    """Write a uint8 RGB array as PNG (atomically: a temporary file, then a rename)."""
    from PIL import Image

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    Image.fromarray(image).save(tmp, format="PNG")
    tmp.replace(path)
    return path


def save_retrieval_row(
    query_image: str | Path,
    retrieved_images: Sequence[str | Path],
    path: str | Path,
    scores: Sequence[float] | None = None,
    positives: Sequence[bool | None] | None = None,
    *,
    query_label: str | None = None,
    labels: Sequence[str] | None = None,
    tile_height: int = 240,
) -> Path:
    """Read the images and write one retrieval row as PNG (see :func:`compose_retrieval_row`)."""
    from .io.images import read_image

    canvas, _ = compose_retrieval_row(
        read_image(query_image),
        [read_image(p) for p in retrieved_images],
        scores,
        positives,
        query_label=Path(query_image).name if query_label is None else query_label,
        labels=[Path(p).name for p in retrieved_images] if labels is None else labels,
        tile_height=tile_height,
    )
    return save_png(canvas, path)


def picture_name(index: int, name: str) -> str:
    """File name of one query's picture: ``0007_sub_dir_img.png``."""
    stem = re.sub(r"[^A-Za-z0-9._-]+", "_", name.rsplit(".", 1)[0]).strip("_")
    return f"{index:04d}_{stem[-80:]}.png"


def save_retrieval_rows(
    query_dir: str | Path,
    query_names: Sequence[str],
    db_dir: str | Path,
    db_names: Sequence[str],
    indices: np.ndarray,
    scores: np.ndarray | None,
    out_dir: str | Path,
    *,
    select: Sequence[int] | None = None,
    positives: Sequence[np.ndarray] | None = None,
    k: int = 5,
    tile_height: int = 240,
) -> list[Path]:
    """One PNG per selected query: its top-``k`` database images.

    Args:
        indices: int ``[Nq, >=k]`` database indices in rank order (-1 = none);
            scores: ``[Nq, >=k]`` or None.
        select: query indices to draw (default all).
        positives: per query, the database indices that are positives; None
            draws grey frames (no ground truth).
    Returns:
        the written paths, in ``select`` order.
    """
    from tqdm import tqdm

    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    select = range(len(query_names)) if select is None else select
    written: list[Path] = []
    for qi in tqdm(list(select), desc="pictures", unit="query", disable=len(select) < 20):
        row = [int(j) for j in indices[qi][:k] if int(j) >= 0]
        pos_set = None if positives is None else {int(p) for p in positives[qi]}
        written.append(
            save_retrieval_row(
                Path(query_dir) / query_names[qi],
                [Path(db_dir) / db_names[j] for j in row],
                out_dir / picture_name(qi, query_names[qi]),
                None if scores is None else [float(s) for s in scores[qi][: len(row)]],
                None if pos_set is None else [j in pos_set for j in row],
                query_label=query_names[qi],
                labels=[db_names[j] for j in row],
                tile_height=tile_height,
            )
        )
    return written


# ----------------------------------------------------------------------------- pair graph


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
    import matplotlib

    matplotlib.use("Agg", force=False)
    import matplotlib.pyplot as plt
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
        fig.tight_layout()
        path = Path(path)
        path.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(path, dpi=dpi, format="png")
    finally:
        plt.close(fig)
    return path


def visualize_pairs(
    pairs_path: str | Path,
    image_dir: str | Path,
    out_dir: str | Path,
    descriptors: str | Path | Sequence[str | Path] | None = None,
    num_queries: int = 8,
    k: int = 5,
    tile_height: int = 200,
) -> list[Path]:
    """Pictures of a pairs file: retrieval rows for a sample of queries, and the matrix.

    Queries are the first names of the pairs, sampled evenly in name order;
    each row shows a query's partners in file order (the retrieval rank for
    MegaLoc pairs), or by descriptor similarity when ``descriptors`` (h5) is
    given, which also prints the scores. Frames are grey: pairs carry no
    ground truth. Writes ``out_dir/rows/*.png`` and ``out_dir/pair_matrix.png``.

    Returns:
        the written paths, the matrix last.
    """
    from .io.pairs import read_pairs

    pairs = read_pairs(pairs_path)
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
    written: list[Path] = []
    desc: dict[str, np.ndarray] = {}
    if descriptors is not None:
        from .io.h5 import read_descriptors

        needed = sorted(set(queries) | {b for q in queries for b in partners[q]})
        names, vecs = read_descriptors(descriptors, needed)
        desc = dict(zip(names, vecs, strict=True))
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
                out_dir / "rows" / picture_name(i, q),
                scores,
                None,
                query_label=q,
                labels=cands,
                tile_height=tile_height,
            )
        )
    written.append(plot_pair_matrix(pairs, out_dir / "pair_matrix.png"))
    logger.info("wrote %d pictures to %s", len(written), out_dir)
    return written
