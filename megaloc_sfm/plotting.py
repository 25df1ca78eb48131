"""Figures for the pictures, drawn off-screen without pyplot.

Each figure is a ``matplotlib.figure.Figure`` with its own Agg canvas, so drawing one
neither needs a display nor touches pyplot's state: a caller's backend (a notebook's
inline one, ``matplotlib.use("svg")``) and its open figures stay as they were.
"""

from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Any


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
