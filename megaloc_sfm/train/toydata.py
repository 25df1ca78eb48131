"""Tiny training datasets in every supported layout, built from a few photos (tests, demos).

Each place is one photo; its images are shifted, zoomed crops of it, so the
images of a place look alike and different places look different. Sizes are
small (default 64 px) so a CPU run stays cheap.
"""

from __future__ import annotations

import csv
from pathlib import Path

import cv2
import numpy as np


def load_photos(paths: list[Path], size: int = 96) -> list[np.ndarray]:
    """Photos as uint8 BGR arrays, downscaled so the short side is ``size``."""
    out = []
    for p in paths:
        img = cv2.imread(str(p), cv2.IMREAD_COLOR)
        if img is None:
            raise OSError(f"cannot read {p}")
        s = size / min(img.shape[:2])
        out.append(cv2.resize(img, None, fx=s, fy=s, interpolation=cv2.INTER_AREA))
    return out


def view(photo: np.ndarray, rng: np.random.Generator, size: int = 64) -> np.ndarray:
    """A random crop (70-90% of the short side) of ``photo``, resized to ``size x size``."""
    h, w = photo.shape[:2]
    side = int(min(h, w) * rng.uniform(0.7, 0.9))
    y, x = rng.integers(0, h - side + 1), rng.integers(0, w - side + 1)
    return cv2.resize(photo[y : y + side, x : x + side], (size, size), interpolation=cv2.INTER_AREA)


def write(path: Path, image: np.ndarray) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(path), image):
        raise OSError(f"cannot write {path}")
    return path


def make_folders(root: Path, photos: list[np.ndarray], per_place: int = 5, seed: int = 0) -> Path:
    """``root/place_XX/view_Y.jpg``."""
    rng = np.random.default_rng(seed)
    for i, ph in enumerate(photos):
        for j in range(per_place):
            write(root / f"place_{i:02d}" / f"view_{j}.jpg", view(ph, rng))
    return root


def make_gsv_cities(
    root: Path, photos: list[np.ndarray], per_place: int = 4, seed: int = 0
) -> Path:
    """GSV-Cities layout for two cities (half the photos each); one place has only 3 images."""
    rng = np.random.default_rng(seed)
    cities = {"Lund": photos[: len(photos) // 2], "Paris": photos[len(photos) // 2 :]}
    from .datasets.gsv_cities import COLUMNS, image_name

    for c, (city, phs) in enumerate(cities.items()):
        rows = []
        for pid, ph in enumerate(phs):
            n = per_place - 1 if pid == 0 else per_place  # place 0: too few images
            for j in range(n):
                row = {
                    "place_id": pid,
                    "year": 2015 + j,
                    "month": 1 + j,
                    "northdeg": 90 * j,
                    "city_id": city,
                    "lat": f"{55.7 + 0.01 * pid + c:.7f}",
                    "lon": f"{13.19 + 0.001 * j:.7f}",
                    "panoid": f"pano{pid}x{j}",
                }
                rows.append(row)
                write(
                    root / "Images" / city / image_name({k: str(v) for k, v in row.items()}),
                    view(ph, rng),
                )
        (root / "Dataframes").mkdir(parents=True, exist_ok=True)
        with (root / "Dataframes" / f"{city}.csv").open("w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(COLUMNS))
            w.writeheader()
            w.writerows(rows)
    return root


def sf_xl_name(east: float, north: float, heading: float, pano: str) -> str:
    return f"@{east:.2f}@{north:.2f}@10@S@37.7@-122.4@{pano}@0@{heading:.0f}@0@0@0@201901@@.jpg"


def make_sf_xl(
    root: Path,
    photos: list[np.ndarray],
    cells: int = 6,
    per_cell: int = 5,
    seed: int = 0,
    cell_size: float = 15.0,
) -> Path:
    """SF-XL panoramas (photos tiled to 4:1) spread along an east-west street of ``cells`` cells."""
    rng = np.random.default_rng(seed)
    for c in range(cells):
        pano = np.concatenate([photos[(c + k) % len(photos)][:64, :64] for k in range(4)], axis=1)
        for j in range(per_cell):
            east = 549990 + c * cell_size * 3 + rng.uniform(1, cell_size - 1)
            north = 4179990 + rng.uniform(6, 9)
            heading = rng.uniform(0, 360)
            write(root / "panoramas" / sf_xl_name(east, north, heading, f"p{c}_{j}"), pano)
    return root


def make_posed(root: Path, photos: list[np.ndarray], per_place: int = 5, seed: int = 0) -> Path:
    """Two scenes with ``poses.txt`` (world-to-camera): per photo, a cluster of nearby cameras
    looking the same way; clusters 50 m apart."""
    rng = np.random.default_rng(seed)
    half = len(photos) // 2
    for s, phs in enumerate((photos[:half], photos[half:])):
        lines = []
        for i, ph in enumerate(phs):
            for j in range(per_place):
                name = f"images/p{i}_{j}.jpg"
                write(root / f"scene{s}" / name, view(ph, rng))
                yaw = np.radians(rng.uniform(-10, 10) + 37 * i)
                R = np.array(
                    [[np.cos(yaw), 0, -np.sin(yaw)], [0, 1, 0], [np.sin(yaw), 0, np.cos(yaw)]]
                )
                centre = np.array([50.0 * i, 0, 0]) + rng.uniform(-2, 2, 3)
                t = -R @ centre
                q = rot_to_quat(R)
                lines.append(f"{name} " + " ".join(f"{v:.9f}" for v in (*q, *t)))
        (root / f"scene{s}" / "poses.txt").write_text("\n".join(lines) + "\n")
    return root


def rot_to_quat(R: np.ndarray) -> np.ndarray:  # noqa: N803
    """Quaternion ``(w, x, y, z)`` of a rotation matrix (for proper rotations, w >= 0)."""
    w = np.sqrt(max(0.0, 1 + np.trace(R))) / 2
    x = np.copysign(np.sqrt(max(0.0, 1 + R[0, 0] - R[1, 1] - R[2, 2])) / 2, R[2, 1] - R[1, 2])
    y = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] + R[1, 1] - R[2, 2])) / 2, R[0, 2] - R[2, 0])
    z = np.copysign(np.sqrt(max(0.0, 1 - R[0, 0] - R[1, 1] + R[2, 2])) / 2, R[1, 0] - R[0, 1])
    return np.array([w, x, y, z])


def make_colmap(
    root: Path,
    photos: list[np.ndarray],
    models: int = 2,
    images: int = 16,
    window: int = 4,
    seed: int = 0,
) -> tuple[Path, Path]:
    """``root/images`` and ``root/sparse/{0,1,...}``: synthetic pycolmap reconstructions whose
    images form a band: each 3D point is seen by ``window`` consecutive images, so images ``i``
    and ``j`` share points only when ``|i - j| < window``. Image ``i`` of model ``m`` is a view of
    photo ``(m * images + i) // window``."""
    import pycolmap

    rng = np.random.default_rng(seed)
    for m in range(models):
        o = pycolmap.SyntheticDatasetOptions()
        o.num_rigs, o.num_cameras_per_rig, o.num_frames_per_rig = 1, 1, images
        o.num_points3D, o.num_points2D_without_point3D = 60 * images, 0
        rec = pycolmap.synthesize_dataset(o)
        ids = sorted(rec.reg_image_ids())
        pos = {iid: k for k, iid in enumerate(ids)}
        for pid in list(rec.point3D_ids()):
            start = int(rng.integers(0, images - window + 1))
            for e in [(e.image_id, e.point2D_idx) for e in rec.points3D[pid].track.elements]:
                if not start <= pos[e[0]] < start + window and rec.exists_point3D(pid):
                    rec.delete_observation(*e)
        for iid in ids:
            name = f"m{m}/img{pos[iid]:02d}.jpg"
            rec.images[iid].name = name
            photo = photos[((m * images + pos[iid]) // window) % len(photos)]
            write(root / "images" / name, view(photo, rng))
        out = root / "sparse" / str(m)
        out.mkdir(parents=True, exist_ok=True)
        rec.write(str(out))
    return root / "images", root / "sparse"


def make_msls(root: Path, photos: list[np.ndarray], per_place: int = 4, seed: int = 0) -> Path:
    """MSLS layout, one city: per photo, ``per_place`` images from two sequences near one point
    (places 200 m apart), half in database/, half in query/."""
    rng = np.random.default_rng(seed)
    city = root / "train_val" / "toytown"
    # per image: key, easting, northing, sequence key, view direction
    rows: dict[str, list[tuple[str, float, float, str, float]]] = {"database": [], "query": []}
    for i, ph in enumerate(photos):
        for j in range(per_place):
            sub = "database" if j % 2 == 0 else "query"
            key = f"k{i:02d}_{j}"
            write(city / sub / "images" / f"{key}.jpg", view(ph, rng))
            rows[sub].append(
                (
                    key,
                    400000 + 200.0 * i + rng.uniform(-5, 5),
                    6000000 + rng.uniform(-5, 5),
                    f"seq{i}_{j % 2}",
                    rng.uniform(0, 20),
                )
            )
    for sub, items in rows.items():
        d = city / sub
        with (d / "postprocessed.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["", "key", "easting", "northing", "night", "view_direction"])
            w.writerows([n, k, e, no, False, "Forward"] for n, (k, e, no, _, _) in enumerate(items))
        with (d / "seq_info.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["", "key", "sequence_key", "frame_number"])
            w.writerows([n, k, s, n] for n, (k, _, _, s, _) in enumerate(items))
        with (d / "raw.csv").open("w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["", "key", "lon", "lat", "ca", "captured_at", "pano"])
            w.writerows([n, k, 0, 0, ca, 0, False] for n, (k, _, _, _, ca) in enumerate(items))
    return root
