"""A top-down picture of a reconstruction: 3D points and camera positions (PNG); and
the rows of megaloc-localize's log (:func:`save_localization_rows`).

The view plane is chosen from the cameras: "up" is the mean of the cameras'
up vectors (most photos are taken upright), or, when the cameras disagree,
the direction in which the camera centres (then the points) spread least. In
the plane, the horizontal axis follows the main spread of the cameras, so a
street walk reads left to right.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Collection
from pathlib import Path
from typing import Any

import numpy as np

from .errors import UserError
from .plotting import pyplot, save_figure

logger = logging.getLogger(__name__)

_AGREE = 0.5  # |mean of unit up vectors| above which the cameras agree on "up"


def _least_spread(x: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """Principal axes of ``x [N, 3]`` (rows of the returned ``[3, 3]``, most spread first)."""
    if len(x) < 3:
        return None
    c = x - x.mean(0)
    _, s, vt = np.linalg.svd(c, full_matrices=False)
    if s.size < 3 or s[1] <= 1e-9 * max(s[0], 1e-12):
        return None  # collinear or a single point: the normal is undetermined
    return vt, s


def topdown_frame(
    centers: np.ndarray, ups: np.ndarray | None = None, points: np.ndarray | None = None
) -> np.ndarray:
    """Axes of the top-down view.

    Args:
        centers: camera centres ``[N, 3]`` (world).
        ups: the cameras' up directions ``[N, 3]`` (world), or None.
        points: 3D points ``[M, 3]``, used when the cameras alone do not fix
            the plane.
    Returns:
        ``[3, 3]`` rows ``(e1, e2, up)``: orthonormal, right-handed, so that
        ``(x @ e1, x @ e2)`` is the view from above (not mirrored).
    """
    centers = np.asarray(centers, np.float64).reshape(-1, 3)
    up = None
    mean_up = None
    if ups is not None and len(ups):
        u = np.asarray(ups, np.float64).reshape(-1, 3)
        u = u / np.linalg.norm(u, axis=1, keepdims=True).clip(1e-12)
        mean_up = u.mean(0)
        if np.linalg.norm(mean_up) > _AGREE:
            up = mean_up / np.linalg.norm(mean_up)
    if up is None:
        for cloud in (centers, points):
            if cloud is None:
                continue
            pca = _least_spread(np.asarray(cloud, np.float64).reshape(-1, 3))
            if pca is not None:
                up = pca[0][2]
                break
    if up is None:
        up = np.array([0.0, -1.0, 0.0])  # COLMAP's camera y points down
    if mean_up is not None and float(up @ mean_up) < 0:
        up = -up
    flat = centers - np.outer(centers @ up, up)
    e1 = None
    if len(flat) >= 2:
        c = flat - flat.mean(0)
        _, s, vt = np.linalg.svd(c, full_matrices=False)
        if s[0] > 1e-9:
            e1 = vt[0]
    if e1 is None:
        e1 = np.cross(up, [1.0, 0.0, 0.0])
        if np.linalg.norm(e1) < 1e-6:
            e1 = np.cross(up, [0.0, 0.0, 1.0])
    e1 = e1 - (e1 @ up) * up
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(up, e1)
    return np.stack([e1, e2, up])


def _load(reconstruction: Any) -> Any:
    import pycolmap

    if isinstance(reconstruction, str | Path):
        return pycolmap.Reconstruction(str(reconstruction))
    return reconstruction


def camera_poses(reconstruction: Any) -> tuple[list[str], np.ndarray, np.ndarray, np.ndarray]:
    """Registered images of a pycolmap reconstruction.

    Returns:
        ``(names, centers [N, 3], ups [N, 3], viewing_dirs [N, 3])`` in world
        coordinates, sorted by name.
    """
    names, centers, ups, dirs = [], [], [], []
    for image in reconstruction.images.values():
        if not image.has_pose:
            continue
        rot = image.cam_from_world().rotation.matrix()  # world -> camera
        names.append(image.name)
        centers.append(np.asarray(image.projection_center()))
        ups.append(-rot[1])  # camera -y, in world coordinates
        dirs.append(rot[2])
    order = np.argsort(names, kind="stable")
    arr = [np.asarray(a, np.float64).reshape(-1, 3)[order] for a in (centers, ups, dirs)]
    return [names[i] for i in order], arr[0], arr[1], arr[2]


def plot_reconstruction_topdown(
    reconstruction: Any,
    path: str | Path,
    *,
    title: str | None = None,
    max_points: int = 200_000,
    size_inches: float = 8.0,
    dpi: int = 120,
    highlight: Collection[str] = (),
    highlight_label: str = "added photos",
) -> Path:
    """Write a top-down plot of ``reconstruction`` (a pycolmap.Reconstruction or its folder).

    Points are coloured by height (along the up axis, so walls and ground read
    apart even for white stone), camera centres as red dots with a
    short stroke in the viewing direction (those of the images named in ``highlight``
    in orange, with ``highlight_label`` in the legend); the axis limits keep 98 % of the
    points so that a few far outliers do not shrink the scene. The picture is
    ``size_inches * dpi`` pixels square.
    """
    plt = pyplot()

    rec = _load(reconstruction)
    names, centers, ups, dirs = camera_poses(rec)
    pts = [p for p in rec.points3D.values()]
    xyz = np.array([p.xyz for p in pts], np.float64).reshape(-1, 3)
    if len(xyz) > max_points:
        keep = np.random.default_rng(0).choice(len(xyz), max_points, replace=False)
        xyz = xyz[keep]
    axes = topdown_frame(centers, ups, xyz)
    p2 = xyz @ axes[:2].T
    c2 = centers @ axes[:2].T
    d2 = dirs @ axes[:2].T
    both = np.concatenate([p2, c2]) if len(p2) else c2
    fig, ax = plt.subplots(figsize=(size_inches, size_inches), dpi=dpi)
    try:
        if len(both):
            lo = np.percentile(p2, 1, axis=0) if len(p2) > 50 else both.min(0)
            hi = np.percentile(p2, 99, axis=0) if len(p2) > 50 else both.max(0)
            lo = np.minimum(lo, c2.min(0, initial=np.inf))
            hi = np.maximum(hi, c2.max(0, initial=-np.inf))
            span = float(max(hi[0] - lo[0], hi[1] - lo[1], 1e-6))
            mid = (lo + hi) / 2
            ax.set_xlim(mid[0] - 0.55 * span, mid[0] + 0.55 * span)
            ax.set_ylim(mid[1] - 0.55 * span, mid[1] + 0.55 * span)
            if len(p2):
                height = xyz @ axes[2]
                h_lo, h_hi = np.percentile(height, [2, 98]) if len(height) > 50 else (None, None)
                size = float(np.clip(6000.0 / len(p2), 0.5, 6.0))
                order = np.argsort(height)  # higher points drawn on top
                sc = ax.scatter(
                    p2[order, 0],
                    p2[order, 1],
                    s=size,
                    c=height[order],
                    cmap="viridis",
                    vmin=h_lo,
                    vmax=h_hi,
                    marker=".",
                    linewidths=0,
                )
                fig.colorbar(sc, ax=ax, shrink=0.6, pad=0.02, label="height (along up)")
            if len(c2):
                norm = np.linalg.norm(d2, axis=1, keepdims=True).clip(1e-9)
                seg = 0.04 * span * d2 / norm
                for c, s in zip(c2, seg, strict=True):
                    ax.plot([c[0], c[0] + s[0]], [c[1], c[1] + s[1]], color="#b00000", lw=1.2)
                marked = np.array([n in set(highlight) for n in names], bool)
                for mask, colour, label in (
                    (~marked, "#e00000", "camera centres"),
                    (marked, "#ff9f1c", highlight_label),
                ):
                    if mask.any():
                        ax.scatter(
                            c2[mask, 0],
                            c2[mask, 1],
                            s=22,
                            c=colour,
                            edgecolors="black",
                            linewidths=0.4,
                            zorder=3,
                            label=label,
                        )
                ax.legend(loc="upper right", fontsize=8)
        ax.set_aspect("equal", adjustable="box")
        ax.set_xlabel("reconstruction units (main direction of the cameras)")
        ax.set_ylabel("reconstruction units")
        ax.set_title(title or f"top-down view: {len(names)} cameras, {len(rec.points3D)} points")
        ax.grid(True, lw=0.3, alpha=0.5)
        return save_figure(fig, path, dpi)
    finally:
        plt.close(fig)


class LocalizationPicturesError(UserError, ValueError):
    """A localization log that cannot be read, or images it names that are not found."""


LOCALIZED_COLOR: tuple[int, int, int] = (0, 140, 0)
NOT_LOCALIZED_COLOR: tuple[int, int, int] = (200, 0, 0)


def read_localization_log(path: str | Path) -> dict[str, dict[str, Any]]:
    """The per-query entries of megaloc-localize's ``<output stem>_log.json``."""
    path = Path(path)
    hint = "give the <output stem>_log.json it wrote beside its poses"
    try:
        data = json.loads(path.read_text())
    except OSError as err:
        raise LocalizationPicturesError(f"cannot read the log {path}: {err}; {hint}") from err
    except (UnicodeDecodeError, ValueError) as err:
        raise LocalizationPicturesError(
            f"{path} is not a megaloc-localize log (not JSON: {err}); {hint}"
        ) from err
    queries = data.get("queries") if isinstance(data, dict) else None
    if not isinstance(queries, dict) or not all(
        isinstance(e, dict) and isinstance(e.get("retrieved"), list) for e in queries.values()
    ):
        raise LocalizationPicturesError(
            f"{path} is not a megaloc-localize log (no 'queries' with each query's "
            f"'retrieved' names); {hint}"
        )
    return queries


def _localization_title(name: str, entry: dict[str, Any]) -> str:
    matches = entry.get("matches_2d3d")
    how = f"{entry.get('inliers', 0)} inliers" + (
        "" if matches is None else f" of {matches} 2D-3D matches"
    )
    if entry.get("success"):
        head = f"{name}: localized, {how}"
    else:
        head = f"{name}: NOT localized ({entry.get('reason', how)})"
        if entry.get("fallback"):
            head += ", given its top-1 image's pose (fallback top1)"
    source = entry.get("intrinsics")
    return head + ("" if source is None else f"; intrinsics from {source}")


def save_localization_rows(
    log: str | Path | dict[str, dict[str, Any]],
    query_dir: str | Path,
    reference_dir: str | Path,
    out_dir: str | Path,
    *,
    num_queries: int = 8,
    k: int = 5,
    tile_height: int = 200,
    failed_only: bool = False,
) -> list[Path]:
    """One row per query of a megaloc-localize log: ``out_dir/NNNN_<query>.png``.

    Each row shows the query (read from ``query_dir``) and its first ``k`` retrieved
    reference images (from ``reference_dir``) with rank, score and the 2D-3D matches
    that image gave; the title says whether the query was localized (green) or not
    (red, with the reason and a fallback pose), with its inliers. Queries are sampled
    evenly in name order, ``num_queries`` of them (``<= 0``: all), among the failed
    ones only with ``failed_only``. ``NNNN`` is the query's index in the log, sorted.

    Returns:
        the written paths, in query name order.
    """
    from .viz import picture_name, save_retrieval_row

    if k < 1:
        raise ValueError(f"k must be at least 1 (retrieved images per row), got {k}")
    entries = read_localization_log(log) if isinstance(log, str | Path) else log
    names = sorted(entries)
    chosen = [i for i, n in enumerate(names) if not (failed_only and entries[n].get("success"))]
    if num_queries > 0 and len(chosen) > num_queries:
        pick = np.linspace(0, len(chosen) - 1, num_queries).round().astype(int)
        chosen = [chosen[i] for i in sorted(set(pick.tolist()))]
    query_dir, reference_dir = Path(query_dir), Path(reference_dir)
    for i in chosen:  # every image first: nothing is drawn for a wrong folder
        entry = entries[names[i]]
        for folder, name in [(query_dir, names[i])] + [
            (reference_dir, r) for r in entry["retrieved"][:k]
        ]:
            if not (folder / name).is_file():
                what = "query" if folder is query_dir else "reference image"
                raise LocalizationPicturesError(
                    f"{what} not found: {folder / name}; give the folder the log's "
                    f"{'queries' if what == 'query' else 'retrieved names'} are relative to"
                )
    written: list[Path] = []
    for i in chosen:
        q, entry = names[i], entries[names[i]]
        retrieved = entry["retrieved"][:k]
        per_image = entry.get("matches_per_image") or {}
        scores = entry.get("scores")
        written.append(
            save_retrieval_row(
                query_dir / q,
                [reference_dir / r for r in retrieved],
                Path(out_dir) / picture_name(i, q),
                None if scores is None else [float(s) for s in scores[: len(retrieved)]],
                query_label=q,
                labels=retrieved,
                tile_height=tile_height,
                notes=[
                    f"{per_image[r]} 2D-3D matches" if r in per_image else "" for r in retrieved
                ],
                title=_localization_title(q, entry),
                title_color=LOCALIZED_COLOR if entry.get("success") else NOT_LOCALIZED_COLOR,
            )
        )
    return written
