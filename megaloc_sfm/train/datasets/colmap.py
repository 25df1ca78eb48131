"""``colmap``: quadruplets from COLMAP reconstructions (MegaScenes-style), e.g. a user's own maps.

Two registered images *overlap* when they share at least ``min_overlap``
(default 1%) of their 3D points: ``shared / max(n_i, n_j) >= min_overlap``,
i.e. each of the two sees at least that fraction of its points in the other.
A quadruplet is four pairwise-overlapping images. Each reconstruction, or
with ``classes: component`` each connected cluster of the overlap graph, is
a class; several quadruplets may come from one class only when they do not
overlap each other.

Options: ``root`` (the image folder; image names are relative to it),
``reconstructions`` (one model folder with cameras/images/points3D, or a
folder of such folders like ``sparse/0``, ``sparse/1``, or a list of them;
default: ``sparse/`` inside or next to ``root``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..sampler import CovisGraph, GraphSource
from .base import DatasetError, ImageRef, TrainSource, need_number, require_dir

default_conf: dict[str, Any] = {
    "root": None,
    "reconstructions": None,
    "min_overlap": 0.01,
    "classes": "component",
}

_MODEL_FILES = ("images.bin", "images.txt")


def find_models(paths: str | Path | list) -> list[Path]:
    """Model folders under ``paths`` (a model, a folder of models, or a list of either)."""
    items = paths if isinstance(paths, list | tuple) else [paths]
    out: list[Path] = []
    for item in items:
        p = Path(item)
        if any((p / f).is_file() for f in _MODEL_FILES):
            out.append(p)
        elif p.is_dir():
            subs = sorted(
                d
                for d in p.iterdir()
                if d.name[0] != "." and any((d / f).is_file() for f in _MODEL_FILES)
            )
            out.extend(subs)
        else:
            raise DatasetError(f"COLMAP reconstruction not found: {p}")
    if not out:
        raise DatasetError(f"no COLMAP model (images.bin or images.txt) in {items}")
    return out


def overlap_matrix(point_ids: list[np.ndarray]):
    """Sparse pairwise overlap ``[N, N]`` (scipy CSR): shared 3D points over the larger count.

    ``point_ids[i]`` holds the distinct 3D point ids seen by image ``i``.
    """
    import scipy.sparse as sp

    n = len(point_ids)
    counts = np.array([len(p) for p in point_ids], np.float64)
    if n == 0 or counts.sum() == 0:
        return sp.csr_matrix((n, n))
    _, cols = np.unique(np.concatenate(point_ids), return_inverse=True)
    rows = np.repeat(np.arange(n), counts.astype(int))
    inc = sp.csr_matrix((np.ones(len(rows)), (rows, cols)), shape=(n, int(cols.max()) + 1))
    shared = (inc @ inc.T).tocoo()
    ratio = shared.data / np.maximum(np.maximum(counts[shared.row], counts[shared.col]), 1.0)
    return sp.csr_matrix((ratio, (shared.row, shared.col)), shape=(n, n))


def graph_of_model(model_dir: Path, image_root: Path, min_overlap: float) -> CovisGraph:
    """The overlap graph of one reconstruction (registered images only)."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model_dir))
    refs, point_ids = [], []
    for image_id in sorted(rec.reg_image_ids()):
        image = rec.images[image_id]
        ids = {p.point3D_id for p in image.get_observation_points2D()}
        refs.append(ImageRef(image_root / image.name))
        point_ids.append(np.fromiter(ids, np.int64, len(ids)))
    ov = overlap_matrix(point_ids)
    return CovisGraph.from_adjacency(refs, ov >= min_overlap, key=str(model_dir))


class ColmapSource(GraphSource):
    """Quadruplets of mutually overlapping images from reconstructions."""

    name = "colmap"
    too_sparse = "images that pairwise share colmap.min_overlap of their 3D points"


CLASSES = ("component", "reconstruction")


def check_conf(conf: dict[str, Any], where: str) -> None:
    """Raise DatasetError naming ``where.key`` for an unusable option (before any scan)."""
    need_number(conf, "min_overlap", where, "a fraction above 0 and at most 1", _fraction)
    if conf["classes"] not in CLASSES:
        raise DatasetError(
            f"{where}.classes must be {' or '.join(CLASSES)}, got {conf['classes']!r}"
        )
    recs = conf["reconstructions"]
    items = recs if isinstance(recs, list) else [recs]
    if recs is not None and not (
        items and all(isinstance(r, str | Path) and str(r).strip() for r in items)
    ):
        raise DatasetError(
            f"{where}.reconstructions must be a COLMAP model folder, a list of them, or null "
            f"(sparse/ in or next to root), got {recs!r}"
        )


def _fraction(value: float) -> bool:
    return 0 < value <= 1


def build(conf: dict[str, Any]) -> list[TrainSource]:
    root = require_dir(conf["root"], "colmap image folder")
    recs = conf["reconstructions"]
    if recs is None:  # quick use: images/ next to sparse/, or sparse/ inside the image folder
        found = [p for p in (root / "sparse", root.parent / "sparse") if p.is_dir()]
        if not found:
            raise DatasetError(
                f"the colmap dataset needs 'reconstructions' (a COLMAP model folder); none given "
                f"and no sparse/ folder in or next to {root}"
            )
        recs = found[0]
    if conf["classes"] not in ("component", "reconstruction"):
        raise DatasetError(
            f"colmap.classes must be component or reconstruction, not {conf['classes']}"
        )
    graphs: list[CovisGraph] = []
    for model in find_models(recs):
        g = graph_of_model(model, root, conf["min_overlap"])
        graphs.extend(g.components() if conf["classes"] == "component" else [g])
    missing = [r.path for g in graphs for r in g.refs[:3] if not r.path.is_file()]
    if missing:
        raise DatasetError(f"image of the reconstruction not found: {missing[0]} (check 'root')")
    return [ColmapSource(graphs)]
