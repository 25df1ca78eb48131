"""Pose files (hloc / LaMAR ``name qw qx qy qz tx ty tz``, world to camera) and pose errors.

Pure numpy, no pycolmap: quaternions are ``(w, x, y, z)``, rotations ``[3, 3]``,
a pose ``(R, t)`` maps world points to the camera, ``x_cam = R @ x_world + t``,
so the camera centre is ``-R.T @ t``.
"""

from __future__ import annotations

import logging
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from ..errors import UserError

logger = logging.getLogger(__name__)

_NAMED = 5  # names shown in a warning

# (metres, degrees): the usual outdoor thresholds, then LaMAR's
THRESHOLDS: tuple[tuple[float, float], ...] = (
    (0.25, 2.0),
    (0.5, 5.0),
    (5.0, 10.0),
    (0.10, 1.0),
    (1.0, 5.0),
)

Pose = tuple[np.ndarray, np.ndarray]  # (quaternion wxyz [4], translation [3])


class PoseFileError(UserError, ValueError):
    """A pose file with a malformed line."""


def quat_to_rotmat(q: ArrayLike) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` (normalised here) to a rotation matrix ``[3, 3]``."""
    w, x, y, z = np.asarray(q, np.float64) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ]
    )


def rotmat_to_quat(R: np.ndarray) -> np.ndarray:  # noqa: N803
    """Rotation matrix ``[3, 3]`` to a unit quaternion ``(w, x, y, z)`` with ``w >= 0``."""
    R = np.asarray(R, np.float64)
    tr = float(np.trace(R))
    # Shepperd: divide by the largest of the four candidate magnitudes
    i = int(np.argmax([tr, R[0, 0], R[1, 1], R[2, 2]]))
    if i == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif i == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif i == 2:
        s = 2.0 * np.sqrt(1.0 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q = np.asarray(q) / np.linalg.norm(q)
    w = q[0]
    return q if w >= 0 else -q


def camera_center(q: ArrayLike, t: ArrayLike) -> np.ndarray:
    """World position ``[3]`` of a camera with world-to-camera pose ``(q, t)``."""
    return -quat_to_rotmat(q).T @ np.asarray(t, np.float64)


def rotation_error_deg(q_est: ArrayLike, q_gt: ArrayLike) -> float:
    """Angle (degrees) of the rotation between two orientations."""
    R = quat_to_rotmat(q_est) @ quat_to_rotmat(q_gt).T
    cos = np.clip((np.trace(R) - 1.0) / 2.0, -1.0, 1.0)
    return float(np.degrees(np.arccos(cos)))


def transform_pose(pose: Pose, scale: float, R: np.ndarray, t: np.ndarray) -> Pose:  # noqa: N803
    """The pose ``(q, t)`` after the world moves by ``x' = scale * R @ x + t`` (a similarity).

    The camera keeps its image: its centre moves like a point and its
    world-to-camera rotation becomes ``R_cam @ R.T``.
    """
    R = np.asarray(R, np.float64)
    R_cam = quat_to_rotmat(pose[0]) @ R.T
    centre = scale * R @ camera_center(*pose) + np.asarray(t, np.float64)
    return rotmat_to_quat(R_cam), -R_cam @ centre


def pose_error(est: Pose, gt: Pose) -> tuple[float, float]:
    """``(camera centre distance in world units, rotation error in degrees)``."""
    dt = float(np.linalg.norm(camera_center(*est) - camera_center(*gt)))
    return dt, rotation_error_deg(est[0], gt[0])


def split_queries(
    estimates: Mapping[str, Pose],
    ground_truth: Mapping[str, Pose],
    queries: Iterable[str] | None = None,
) -> tuple[list[str], list[str], list[str]]:
    """``(evaluated, ground truth of no query, queries without ground truth)``, each sorted.

    ``queries``: the names that were asked for (None: every ground-truth name);
    a name with an estimate always counts as asked.
    """
    asked = set(ground_truth if queries is None else queries) | set(estimates)
    evaluated = sorted(asked & set(ground_truth))
    return evaluated, sorted(set(ground_truth) - asked), sorted(asked - set(ground_truth))


def _few(names: Sequence[str]) -> str:
    """The first ``_NAMED`` of ``names``, then how many more."""
    more = f" ... ({len(names) - _NAMED} more)" if len(names) > _NAMED else ""
    return ", ".join(names[:_NAMED]) + more


def evaluate_poses(
    estimates: Mapping[str, Pose],
    ground_truth: Mapping[str, Pose],
    thresholds: Sequence[tuple[float, float]] = THRESHOLDS,
    queries: Iterable[str] | None = None,
    localized: Iterable[str] | None = None,
) -> dict[str, Any]:
    """Share of the queries with a ground-truth pose that lie within each ``(metres, degrees)``.

    ``queries``: the names that were asked for (None: every ground-truth name).
    Evaluated are the queries with a ground-truth pose; a ground-truth pose of
    no query, and a query without one, are left out (one warning each, counting
    them). An evaluated query without an estimate counts as a failure (infinite
    error); the medians are over the evaluated queries (infinite when half or
    more failed). ``evaluated`` in the result says how many counted.

    ``localized``: the queries the run localized (its log's successes; None:
    every estimate). An estimate of another query is a fallback pose (``--fallback
    top1``): counted under ``fallback``, not ``localized``. ``recall`` takes it
    as an estimate; ``recall_localized`` counts it as a failure.
    """
    if not ground_truth:
        raise PoseFileError("the ground-truth pose file holds no pose")
    names, not_queried, no_gt = split_queries(estimates, ground_truth, queries)
    if not_queried:
        logger.warning(
            "leaving out %d ground-truth pose(s) of images that were not among the queries: %s",
            len(not_queried),
            _few(not_queried),
        )
    if no_gt:
        logger.warning(
            "leaving out %d query(ies) without a ground-truth pose: %s", len(no_gt), _few(no_gt)
        )
    if not names:
        raise PoseFileError(
            f"none of the {len(no_gt)} queries has a pose in the ground-truth file "
            f"({len(ground_truth)} poses of other images): nothing to evaluate"
        )
    dt = np.full(len(names), np.inf)
    dr = np.full(len(names), np.inf)
    for i, n in enumerate(names):
        if n in estimates:
            dt[i], dr[i] = pose_error(estimates[n], ground_truth[n])
    ok = set(estimates if localized is None else localized) & set(estimates)
    fallback = [n for n in names if n in estimates and n not in ok]
    own = np.array([n in ok for n in names], bool)
    return {
        "evaluated": len(names),
        "queries": len(names) + len(no_gt),
        "localized": int(own.sum()),
        "fallback": len(fallback),
        "failed": int(sum(n not in estimates for n in names)),
        "fallback_queries": fallback,
        "not_queried": len(not_queried),
        "without_ground_truth": no_gt,
        "recall_note": "recall: share of the evaluated queries within each threshold, fallback "
        "poses counted as estimates; recall_localized: fallback poses counted as failures",
        "recall": _recall(dt, dr, thresholds),
        "recall_localized": _recall(np.where(own, dt, np.inf), dr, thresholds),
        "median_translation_error": float(np.median(dt)),
        "median_rotation_error_deg": float(np.median(dr)),
        "errors": {n: [float(dt[i]), float(dr[i])] for i, n in enumerate(names)},
    }


def _recall(
    dt: np.ndarray, dr: np.ndarray, thresholds: Sequence[tuple[float, float]]
) -> dict[str, float]:
    """Share of the errors ``(dt, dr)`` within each ``(metres, degrees)``, keyed ``0.25m_2deg``."""
    return {f"{m:g}m_{d:g}deg": float(np.mean((dt <= m) & (dr <= d))) for m, d in thresholds}


def format_recall(result: Mapping[str, Any]) -> str:
    """One line: ``(0.25m, 2deg): 50.0% ...  median 0.12 m, 0.8 deg`` (and, with fallback
    poses, that they count as estimates there)."""
    parts = [f"{k.replace('_', ', ')}: {100 * v:.1f}%" for k, v in result["recall"].items()]
    note = "  (fallback poses counted as estimates)" if result.get("fallback") else ""
    return (
        "  ".join(parts)
        + f"  median {result['median_translation_error']:.3g} m, "
        + f"{result['median_rotation_error_deg']:.3g} deg"
        + note
    )


def read_poses(path: str | Path) -> dict[str, Pose]:
    """Read ``name qw qx qy qz tx ty tz`` lines (``#`` comments, blank lines skipped)."""
    path = Path(path)
    if not path.is_file():
        raise PoseFileError(f"pose file not found: {path}")
    try:
        text = path.read_text(encoding="utf-8-sig")  # a BOM is no name
    except (OSError, UnicodeDecodeError) as err:
        raise PoseFileError(
            f"cannot read the pose file {path} ({err}); it must be UTF-8 text with "
            "'name qw qx qy qz tx ty tz' lines"
        ) from None
    out: dict[str, Pose] = {}
    for i, line in enumerate(text.splitlines(), 1):
        line = line.strip()
        if not line or line.startswith("#"):
            continue
        parts = line.split()
        try:
            values = [float(v) for v in parts[1:]]
        except ValueError:
            values = []
        if len(values) != 7:
            raise PoseFileError(f"{path}:{i}: expected 'name qw qx qy qz tx ty tz', got {line!r}")
        out[parts[0]] = (np.array(values[:4]), np.array(values[4:]))
    return out


def write_poses(path: str | Path, poses: Mapping[str, Pose]) -> Path:
    """Write one ``name qw qx qy qz tx ty tz`` line per pose (atomically)."""
    path = Path(path)
    lines = []
    for name, (q, t) in poses.items():
        vals = " ".join(f"{v:.10g}" for v in [*np.asarray(q), *np.asarray(t)])
        lines.append(f"{name} {vals}\n")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(lines), encoding="utf-8")  # names of any script, any locale
    tmp.replace(path)
    return path
