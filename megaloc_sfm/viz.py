"""Pictures of retrieval results and of pair graphs (PNG).

- retrieval rows (here): the query, then its top-k retrieved images, each
  framed green when it is a positive, red when it is not (grey without ground
  truth), captioned with rank and score, as in the MegaLoc paper's figures;
- the pair graph as an adjacency matrix, images sorted by name, and the rows
  of a pairs file (:mod:`megaloc_sfm.viz_pairs`, re-exported here);
- a top-down view of a reconstruction (:mod:`megaloc_sfm.viz_sfm`, re-exported).

Rows are drawn with OpenCV into arrays (so the frame colours are exact and
testable); the matrix and the reconstruction plot use matplotlib with the Agg
backend, selected inside the functions.
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .viz_pairs import pair_matrix, plot_pair_matrix, save_pair_rows, visualize_pairs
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
    "save_pair_rows",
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
    try:
        Image.fromarray(image).save(tmp, format="PNG")
        tmp.replace(path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)  # a failed write (a full disk) leaves nothing behind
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
