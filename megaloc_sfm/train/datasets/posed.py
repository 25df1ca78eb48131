"""``posed``: images with camera poses (ScanNet-style indoor scans, or any posed capture).

Two images *overlap* when their camera centres are within ``max_distance``
(10 m) and their viewing directions within ``max_angle`` (30 deg). A
quadruplet is four pairwise-overlapping images of one scene, and no two
quadruplets of a sub-batch overlap (no image of one overlaps an image of the
other), so each is its own class.

Layouts (each scene is a sub-folder of ``root``):

- ScanNet: ``scene/color/N.jpg`` with ``scene/pose/N.txt`` (4x4 camera-to-world,
  rows of 4 numbers); non-finite poses are skipped. Scans of one place
  (``scene0000_00``, ``scene0000_01``) are never drawn together.
- generic: ``scene/poses.txt`` with lines ``name qw qx qy qz tx ty tz``
  (COLMAP's world-to-camera convention, as in ``images.txt``), names relative
  to the scene folder. ``#`` starts a comment.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Any

import numpy as np

from ..sampler import CovisGraph, GraphSource
from .base import DatasetError, ImageRef, TrainSource, need_number, require_dir

default_conf: dict[str, Any] = {"root": None, "max_distance": 10.0, "max_angle": 30.0}


def quat_to_rot(q: np.ndarray) -> np.ndarray:
    """Rotation matrix ``[3, 3]`` of a quaternion ``(w, x, y, z)``."""
    w, x, y, z = q / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def read_scannet(scene: Path) -> tuple[list[Path], np.ndarray, np.ndarray]:
    """Images, centres ``[N, 3]`` and viewing directions ``[N, 3]`` of a ScanNet scene."""
    paths, centres, dirs = [], [], []
    for pose_file in sorted((scene / "pose").glob("[!.]*.txt")):  # not ._x.txt sidecars
        image = next(
            (
                scene / "color" / f"{pose_file.stem}{e}"
                for e in (".jpg", ".png")
                if (scene / "color" / f"{pose_file.stem}{e}").is_file()
            ),
            None,
        )
        if image is None:
            continue
        try:
            m = np.loadtxt(pose_file, encoding="utf-8-sig").reshape(4, 4)
        except ValueError as err:
            raise DatasetError(f"bad pose file {pose_file}: {err}") from err
        if not np.isfinite(m).all():
            continue
        paths.append(image)
        centres.append(m[:3, 3])
        dirs.append(m[:3, 2])
    return paths, np.array(centres).reshape(-1, 3), np.array(dirs).reshape(-1, 3)


def read_poses_txt(scene: Path) -> tuple[list[Path], np.ndarray, np.ndarray]:
    """Images, centres and viewing directions from ``scene/poses.txt`` (world-to-camera)."""
    path = scene / "poses.txt"
    paths, centres, dirs = [], [], []
    for num, line in enumerate(path.read_text(encoding="utf-8-sig").splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.split()
        if len(parts) != 8:
            raise DatasetError(f"{path}:{num}: expected 'name qw qx qy qz tx ty tz'")
        try:
            q, t = np.array(parts[1:5], float), np.array(parts[5:8], float)
        except ValueError:
            raise DatasetError(
                f"{path}:{num}: qw qx qy qz tx ty tz must be numbers, got {' '.join(parts[1:])}"
            ) from None
        if not (np.isfinite(q).all() and np.isfinite(t).all() and np.linalg.norm(q) > 0):
            raise DatasetError(f"{path}:{num}: the pose must be finite with a non-zero quaternion")
        R = quat_to_rot(q)
        paths.append(scene / parts[0])
        centres.append(-R.T @ t)
        dirs.append(R[2])  # the camera z axis in world coordinates
    return paths, np.array(centres).reshape(-1, 3), np.array(dirs).reshape(-1, 3)


def pose_graph(
    paths: list[Path],
    centres: np.ndarray,
    dirs: np.ndarray,
    max_distance: float,
    max_angle: float,
    key: str = "",
) -> CovisGraph:
    """Images overlap when within ``max_distance`` and ``max_angle`` degrees of each other."""
    from scipy.spatial import cKDTree

    dirs = dirs / np.linalg.norm(dirs, axis=1, keepdims=True)
    close = cKDTree(centres).query_pairs(max_distance, output_type="ndarray")
    cos = np.einsum("ij,ij->i", dirs[close[:, 0]], dirs[close[:, 1]]) if len(close) else []
    keep = close[np.asarray(cos) >= np.cos(np.radians(max_angle))] if len(close) else close
    nbrs: list[set[int]] = [set() for _ in paths]
    for i, j in keep.tolist():
        nbrs[i].add(j)
        nbrs[j].add(i)
    return CovisGraph([ImageRef(p) for p in paths], nbrs, key)


class PosedSource(GraphSource):
    """Non-overlapping quadruplets of nearby, similarly oriented cameras."""

    name = "posed"
    too_sparse = "images within the overlap limits"


def check_conf(conf: dict[str, Any], where: str) -> None:
    """Raise DatasetError naming ``where.key`` for an unusable option (before any scan)."""
    need_number(conf, "max_distance", where, "a number above 0", lambda v: v > 0)
    need_number(
        conf, "max_angle", where, "a number of degrees from 0 to 180", lambda v: 0 <= v <= 180
    )


def build(conf: dict[str, Any]) -> list[TrainSource]:
    root = require_dir(conf["root"], "posed dataset")
    scenes = sorted(d for d in root.iterdir() if d.is_dir() and not d.name.startswith("."))
    if (root / "poses.txt").is_file():
        scenes = [root, *scenes]
    graphs = []
    for scene in scenes:
        if (scene / "poses.txt").is_file():
            data = read_poses_txt(scene)
        elif (scene / "pose").is_dir() and (scene / "color").is_dir():
            data = read_scannet(scene)
        else:
            continue
        if len(data[0]) == 0:
            continue
        key = re.sub(r"_\d+$", "", scene.name)
        graphs.append(pose_graph(*data, conf["max_distance"], conf["max_angle"], key))
    if not graphs:
        raise DatasetError(
            f"no posed scene under {root}: expected scene/poses.txt or scene/color + scene/pose"
        )
    missing = [r.path for g in graphs for r in g.refs[:3] if not r.path.is_file()]
    if missing:
        raise DatasetError(f"posed image not found: {missing[0]}")
    return [PosedSource(graphs)]
