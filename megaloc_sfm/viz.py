"""Pictures of retrieval results and of pair graphs (PNG).

- retrieval rows (here): the query, then its top-k retrieved images, each
  framed green when it is a positive, red when it is not (grey without ground
  truth), captioned with rank and score, as in the MegaLoc paper's figures;
- the pair graph as an adjacency matrix, images sorted by name, and the rows
  of a pairs file (:mod:`megaloc_sfm.viz_pairs`, re-exported here);
- a top-down view of a reconstruction, and megaloc-localize's retrievals
  (:mod:`megaloc_sfm.viz_sfm`, re-exported).

Rows are drawn into arrays (so the frame colours are exact and testable), their
captions with Pillow (:mod:`megaloc_sfm.plotting`: wrapped to each tile's width,
non-Latin characters the font lacks written as escapes); the matrix and the
reconstruction plot are matplotlib figures on a private Agg canvas.
"""

from __future__ import annotations

import contextlib
import logging
import re
from collections.abc import Sequence
from pathlib import Path
from typing import cast

import numpy as np

from .progress import Progress
from .viz_pairs import (
    PAIRS_ONLY_COLOR,
    UNPAIRED_COLOR,
    pair_matrix,
    pair_partners,
    plot_pair_matrix,
    save_pair_rows,
    visualize_pairs,
)
from .viz_sfm import plot_reconstruction_topdown, save_localization_rows, topdown_frame

logger = logging.getLogger(__name__)

__all__ = [
    "NEGATIVE_COLOR",
    "PAIRS_ONLY_COLOR",
    "POSITIVE_COLOR",
    "QUERY_COLOR",
    "UNKNOWN_COLOR",
    "UNPAIRED_COLOR",
    "compose_retrieval_row",
    "pair_matrix",
    "pair_partners",
    "plot_pair_matrix",
    "plot_reconstruction_topdown",
    "save_localization_rows",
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


def _frame_colors(
    k: int,
    positives: Sequence[bool | None] | None,
    colors: Sequence[tuple[int, int, int] | None] | None,
) -> list[tuple[int, int, int]]:
    pos = [None] * k if positives is None else list(positives)
    out = [UNKNOWN_COLOR if p is None else POSITIVE_COLOR if p else NEGATIVE_COLOR for p in pos]
    for i, c in enumerate(colors or []):
        out[i] = out[i] if c is None else cast("tuple[int, int, int]", tuple(c))
    return out


def _ink(color: tuple[int, int, int]) -> tuple[int, int, int]:
    """The caption colour of a frame colour: light ones darkened to stay readable on white."""
    light = 0.299 * color[0] + 0.587 * color[1] + 0.114 * color[2] > 140
    return cast("tuple[int, int, int]", tuple(int(c * 0.6) for c in color)) if light else color


def compose_retrieval_row(
    query: np.ndarray,
    retrieved: Sequence[np.ndarray],
    scores: Sequence[float | None] | None = None,
    positives: Sequence[bool | None] | None = None,
    *,
    query_label: str = "",
    labels: Sequence[str] | None = None,
    tile_height: int = 240,
    border: int | None = None,
    ranks: Sequence[int | None] | None = None,
    notes: Sequence[str] | None = None,
    colors: Sequence[tuple[int, int, int] | None] | None = None,
    title: str = "",
    title_color: tuple[int, int, int] = (0, 0, 0),
) -> tuple[np.ndarray, list[tuple[int, int, int, int]]]:
    """Draw one retrieval row into an array.

    Args:
        query: uint8 RGB ``[H, W, 3]``; retrieved: k such images, in rank order.
        scores: k similarities (printed with 3 decimals; None entries print none) or None.
        positives: per retrieved image True (green frame), False (red) or
            None (grey: no ground truth); None means all unknown.
        query_label / labels: names printed under the tiles, wrapped to the
            tile's width (at most 3 lines; a longer one keeps its file name's ends).
        tile_height: image height in pixels; border: frame width (default
            tile_height // 30, at least 4).
        ranks: the rank printed for each retrieved image (``#r``; default its
            position); a None entry prints ``partner`` (no rank claimed).
        notes: a line per retrieved image under its rank, in its frame colour.
        colors: frame colours that replace those of ``positives`` (None entries keep them).
        title / title_color: a line (wrapped) above the row, and its colour.
    Returns:
        ``(canvas, boxes)``: uint8 RGB canvas, and for the query then each
        retrieved image the outer box ``(x0, y0, x1, y1)`` of its frame
        (exclusive ends); the frame is the ``border``-wide band inside it. Each
        tile's captions lie within the columns of its slot, at least as wide
        as its box, so that no caption reaches a neighbour or the picture's edge.
    """
    from .plotting import caption_font, draw_texts, fit_name, text_width, wrap_text

    k = len(retrieved)
    for what, seq in (("positives", positives), ("scores", scores), ("ranks", ranks),
                      ("notes", notes), ("colors", colors), ("labels", labels)):  # fmt: skip
        if seq is not None and len(seq) != k:
            raise ValueError(f"retrieved and {what} must have the same length ({k} != {len(seq)})")
    b = max(4, tile_height // 30) if border is None else border
    tiles = [_fit(query, tile_height)] + [_fit(im, tile_height) for im in retrieved]
    frame = [QUERY_COLOR, *_frame_colors(k, positives, colors)]
    size = max(10, round(tile_height / 13))
    head_font, name_font = caption_font(size, bold=True), caption_font(max(9, round(0.85 * size)))
    line_h = round(1.3 * size)
    heads, captions = ["query"], []
    for i in range(k):
        rank = (i + 1) if ranks is None else ranks[i]
        score = None if scores is None else scores[i]
        head = "partner" if rank is None else f"#{rank}"
        heads.append(head + ("" if score is None else f"  {float(score):.3f}"))
    least = max(text_width(h, head_font) for h in heads) + 4  # every slot fits any rank line
    slots = [max(t.shape[1] + 2 * b, least) for t in tiles]
    for i, slot in enumerate(slots):
        note = "" if i == 0 or notes is None else notes[i - 1]
        name = query_label if i == 0 else ("" if labels is None else labels[i - 1])
        ink = _ink(frame[i])
        lines = [(heads[i], head_font, ink)]
        lines += [
            (t, name_font, ink) for t in (wrap_text(note, name_font, slot - 4) if note else [])
        ]
        lines += [
            (t, name_font, (0, 0, 0)) for t in (fit_name(name, name_font, slot - 4) if name else [])
        ]
        captions.append(lines)
    width = _GAP + sum(s + _GAP for s in slots)
    title_lines = wrap_text(title, head_font, width - 2 * _GAP) if title else []
    title_h = len(title_lines) * line_h + (_GAP // 2 if title_lines else 0)
    caption_h = max(2, *(len(c) for c in captions)) * line_h + 8  # rank and name at least
    top = _GAP + title_h
    height = top + tile_height + 2 * b + caption_h + _GAP
    canvas = np.full((height, width, 3), _BACKGROUND, np.uint8)
    texts = [
        (_GAP, _GAP + j * line_h, t, head_font, title_color) for j, t in enumerate(title_lines)
    ]
    boxes: list[tuple[int, int, int, int]] = []
    x = _GAP
    for tile, color, slot, lines in zip(tiles, frame, slots, captions, strict=True):
        tw = tile.shape[1]
        x0 = x + (slot - tw - 2 * b) // 2  # the frame centred in its slot
        box = (x0, top, x0 + tw + 2 * b, top + tile_height + 2 * b)
        canvas[box[1] : box[3], box[0] : box[2]] = color
        canvas[box[1] + b : box[3] - b, box[0] + b : box[2] - b] = tile
        boxes.append(box)
        texts += [(x + 2, box[3] + 4 + j * line_h, t, f, c) for j, (t, f, c) in enumerate(lines)]
        x += slot + _GAP
    return draw_texts(canvas, texts), boxes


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
    scores: Sequence[float | None] | None = None,
    positives: Sequence[bool | None] | None = None,
    *,
    query_label: str | None = None,
    labels: Sequence[str] | None = None,
    tile_height: int = 240,
    ranks: Sequence[int | None] | None = None,
    notes: Sequence[str] | None = None,
    colors: Sequence[tuple[int, int, int] | None] | None = None,
    title: str = "",
    title_color: tuple[int, int, int] = (0, 0, 0),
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
        ranks=ranks,
        notes=notes,
        colors=colors,
        title=title,
        title_color=title_color,
    )
    return save_png(canvas, path)


_UNSAFE = re.compile(r'[\s\x00-\x1f\x7f/\\:*?"<>|]+')  # separators, controls, Windows' reserved
_MAX_NAME_BYTES = 200  # under the 255 bytes a file name may take, in UTF-8


def picture_name(index: int, name: str) -> str:
    """File name of one query's picture: ``0007_sub_dir_img.png``, ``0008_写真.png``.

    Path separators, white space, control characters and the characters Windows
    refuses (``:*?"<>|``) become ``_``; every other character (letters of any
    script included) is kept. A long stem keeps its end, within 200 bytes.
    """
    stem = _UNSAFE.sub("_", name.rsplit(".", 1)[0]).strip("_")[-80:]
    while len(stem.encode()) > _MAX_NAME_BYTES:
        stem = stem[1:]
    return f"{index:04d}_{stem}.png"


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
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    select = range(len(query_names)) if select is None else select
    written: list[Path] = []
    # a bar (or, off a terminal, a log line now and then) for many pictures
    bar = Progress(len(select), "pictures", "query", enabled=len(select) >= 20, log=logger)
    with bar:
        for qi in select:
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
            bar.update()
    return written
