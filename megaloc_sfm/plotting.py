"""Figures and captions for the pictures, drawn off-screen without pyplot.

Each figure is a ``matplotlib.figure.Figure`` with its own Agg canvas, so drawing one
neither needs a display nor touches pyplot's state: a caller's backend (a notebook's
inline one, ``matplotlib.use("svg")``) and its open figures stay as they were.

Captions are drawn with Pillow in DejaVu Sans, the font matplotlib ships (so it is
there wherever the package is): Latin, Greek and Cyrillic names are drawn as they
are; a character the font lacks (CJK, for one) is written as its Python escape
(``写真.jpg`` -> ``\\u5199\\u771f.jpg``), which names it exactly. Text is wrapped to the
width it is given, so a caption never runs into the next tile or off the picture.
"""

from __future__ import annotations

import contextlib
import functools
import logging
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

logger = logging.getLogger(__name__)

_BREAKS = " /_-."  # a wrapped line preferably ends after one of these


def subplots(nrows: int = 1, ncols: int = 1, **fig_kw: Any) -> tuple[Any, Any]:
    """``(figure, axes)`` as ``pyplot.subplots`` gives them, on a private Agg canvas.

    ``fig_kw`` goes to ``Figure`` (``figsize``, ``dpi``, ...); the figure is not
    registered with pyplot, so it needs no closing and is freed with its last reference.
    """
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(**fig_kw)
    FigureCanvasAgg(fig)
    return fig, fig.subplots(nrows, ncols)


def close(fig: Any) -> None:
    """Free what ``fig`` holds (its artists); the counterpart of ``pyplot.close``."""
    fig.clear()


class _Figures:
    """The two pyplot calls the pictures make (``subplots``, ``close``), without pyplot."""

    subplots = staticmethod(subplots)
    close = staticmethod(close)


def pyplot() -> Any:
    """A stand-in for ``matplotlib.pyplot`` with its ``subplots`` and ``close``.

    Kept for the callers written against pyplot; it selects no backend.
    """
    return _Figures()


def save_figure(fig: Any, path: str | Path, dpi: int) -> Path:
    """Lay out ``fig``, write it as PNG at ``path`` (folders created) and return the path.

    Written to a temporary name first and renamed: a failed write (a full disk) leaves
    no partial picture at ``path``.
    """
    fig.tight_layout()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
    try:
        fig.savefig(tmp, dpi=dpi, format="png")
        os.replace(tmp, path)
    finally:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
    return path


def _font_path(bold: bool) -> str:
    import matplotlib

    name = "DejaVuSans-Bold.ttf" if bold else "DejaVuSans.ttf"
    return os.path.join(matplotlib.get_data_path(), "fonts", "ttf", name)


@functools.lru_cache(maxsize=64)
def caption_font(size: int, bold: bool = False) -> Any:
    """DejaVu Sans (matplotlib's own copy) at ``size`` pixels, as a Pillow font."""
    from PIL import ImageFont

    return ImageFont.truetype(_font_path(bold), max(1, int(size)))


@functools.lru_cache(maxsize=1)
def _drawable_codepoints() -> frozenset[int]:
    from fontTools.ttLib import TTFont

    with TTFont(_font_path(False), lazy=True) as font:
        return frozenset(font.getBestCmap())


def drawable_text(text: str) -> str:
    """``text`` with each character the caption font cannot draw as its Python escape."""
    have = _drawable_codepoints()
    return "".join(ch if ch.isprintable() and ord(ch) in have else ascii(ch)[1:-1] for ch in text)


def text_width(text: str, font: Any) -> int:
    """Width in pixels of ``text`` drawn in ``font`` (rounded up)."""
    return int(np.ceil(font.getlength(text))) if text else 0


def wrap_text(text: str, font: Any, width: int, breaks: bool = True) -> list[str]:
    """``text`` cut into lines no wider than ``width`` pixels (but a lone character).

    With ``breaks``, a line ends after a space, ``/``, ``_``, ``-`` or ``.`` when one
    falls in it; the lines joined give ``text`` back, but for the spaces a line starts with.
    """
    lines: list[str] = []
    rest = text
    while rest:
        if text_width(rest, font) <= width:
            lines.append(rest)
            break
        lo, hi = 1, len(rest)  # the longest prefix that fits (at least one character)
        while lo < hi:
            mid = (lo + hi + 1) // 2
            lo, hi = (mid, hi) if text_width(rest[:mid], font) <= width else (lo, mid - 1)
        cut = max((rest.rfind(c, 0, lo) + 1 for c in _BREAKS), default=0) if breaks else 0
        cut = cut if cut > 0 else lo
        lines.append(rest[:cut].rstrip(" ") or rest[:cut])
        rest = rest[cut:].lstrip(" ")
    return lines


def fit_name(name: str, font: Any, width: int, max_lines: int = 3) -> list[str]:
    """An image name in at most ``max_lines`` lines of ``width`` pixels.

    The whole name when it fits (cut at ``_``, ``.`` ... or, if need be, anywhere);
    else its last path part (the file name); else that with its middle left out
    (``…``), so that both ends of the file stem stay.
    """
    name = drawable_text(name)
    for text in (name, name.rsplit("/", 1)[-1]):
        for breaks in (True, False):
            lines = wrap_text(text, font, width, breaks)
            if len(lines) <= max_lines:
                return lines
    lo, hi = 1, len(text)  # characters kept around the ellipsis
    while lo < hi:
        mid = (lo + hi + 1) // 2
        short = text[: (mid + 1) // 2] + "\u2026" + text[len(text) - mid // 2 :]
        ok = len(wrap_text(short, font, width, False)) <= max_lines
        lo, hi = (mid, hi) if ok else (lo, mid - 1)
    short = text[: (lo + 1) // 2] + "\u2026" + text[len(text) - lo // 2 :]
    return wrap_text(short, font, width, False)


def draw_texts(
    canvas: np.ndarray, texts: Sequence[tuple[int, int, str, Any, tuple[int, int, int]]]
) -> np.ndarray:
    """Draw ``(x, y, text, font, rgb)`` items (``y`` the top of the line) into a uint8 RGB
    ``canvas``, in place; returns it."""
    from PIL import Image, ImageDraw

    if not texts:
        return canvas
    image = Image.fromarray(canvas)
    draw = ImageDraw.Draw(image)
    for x, y, text, font, color in texts:
        draw.text((x, y), text, font=font, fill=tuple(color))
    canvas[...] = np.asarray(image)
    return canvas
