"""Match exactly the given image pairs (pycolmap imported-pairs matching + verification).

Also: the baseline pair lists (exhaustive, sequential) and a small SIFT matcher
for query-to-reference matching in localization.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pycolmap
import torch

from ..errors import UserError
from .features import device
from .options import matching_options, verification_options

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "num_threads": -1,
    "device": "auto",
    "matching": {},  # any pycolmap.FeatureMatchingOptions key, e.g. {sift: {max_ratio: 0.8}}
    "verification": {},  # any pycolmap.TwoViewGeometryOptions key, e.g. {min_num_inliers: 15}
}


class PairsFileError(UserError):
    """A pairs file with names that are not in the database, or a malformed line."""


class MatchingIncompleteError(UserError):
    """pycolmap returned before every listed pair was matched and verified."""


def write_pairs(path: Path, pairs: Sequence[tuple[str, str]]) -> Path:
    """Write ``name_a name_b`` lines atomically, replacing ``path`` (the caller owns it)."""
    from ..io.pairs import write_pairs as shared_write

    return shared_write(Path(path), list(pairs), overwrite=True)


def read_pairs(path: Path) -> list[tuple[str, str]]:
    """Read ``name_a name_b`` lines (``#`` comments and blank lines skipped)."""
    from ..io.pairs import read_pairs as shared_read

    return [(str(a), str(b)) for a, b in shared_read(Path(path))]


def unique_pairs(pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """Drop self pairs and repeats of an unordered pair, keeping the first order seen."""
    seen: set[tuple[str, str]] = set()
    out = []
    for a, b in pairs:
        key = (a, b) if a < b else (b, a)
        if a == b or key in seen:
            continue
        seen.add(key)
        out.append((a, b))
    return out


def exhaustive_pairs(names: Sequence[str]) -> list[tuple[str, str]]:
    """Every unordered pair: ``n (n - 1) / 2`` of them."""
    names = sorted(names)
    return [(a, b) for i, a in enumerate(names) for b in names[i + 1 :]]


def sequential_pairs(names: Sequence[str], overlap: int) -> list[tuple[str, str]]:
    """Each image with the next ``overlap`` images in sorted name order, within its folder."""
    from ..pairs import sequential_pairs as shared

    return list(shared(names, overlap))


def num_exhaustive(n: int) -> int:
    return n * (n - 1) // 2


def match_database(conf: Mapping[str, Any], database: Path, pairs_path: Path) -> dict[str, int]:
    """Match and geometrically verify exactly the pairs in ``pairs_path``.

    Returns ``{"pairs": listed, "matched": pairs with at least one raw match,
    "verified": pairs with a two-view geometry that has inliers}`` (see :func:`pair_counts`).

    Raises:
        MatchingIncompleteError: a listed pair has no matches or no two-view
            geometry in the database afterwards (pycolmap stopped early, e.g.
            interrupted), so that the stage is not recorded as done.
    """
    pairs = unique_pairs(read_pairs(pairs_path))
    with pycolmap.Database.open(database) as db:
        known = {im.name for im in db.read_all_images()}
    unknown = sorted({n for p in pairs for n in p} - known)
    if unknown:
        shown = ", ".join(unknown[:5]) + (" ..." if len(unknown) > 5 else "")
        raise PairsFileError(
            f"{pairs_path} names {len(unknown)} image(s) that are not in {database}: {shown}"
        )
    mopts = matching_options(conf["num_threads"], conf["matching"])
    vopts = verification_options(conf["verification"])
    popts = pycolmap.ImportedPairingOptions()
    popts.match_list_path = Path(pairs_path)
    logger.info("matching %d pairs from %s", len(pairs), pairs_path.name)
    pycolmap.match_image_pairs(
        database,
        matching_options=mopts,
        pairing_options=popts,
        verification_options=vopts,
        device=device(conf["device"], "matching.device"),
    )
    with pycolmap.Database.open(database) as db:
        missing = missing_pairs(db, pairs)
        if missing:
            a, b = missing[0]
            raise MatchingIncompleteError(
                f"matching stopped before every pair was matched: {len(missing)} of "
                f"{len(pairs)} pairs of {pairs_path.name} (e.g. {a} {b}) are not in {database}; "
                "rerun to redo the matching"
            )
        return {"pairs": len(pairs), **pair_counts(db, pairs)}


def pair_counts(db: pycolmap.Database, pairs: Sequence[tuple[str, str]]) -> dict[str, int]:
    """``{"matched": pairs with at least one match, "verified": pairs with inliers}``.

    Only ``pairs`` count. pycolmap keeps a row for every pair it processed, empty
    ones included, so its ``num_matched_image_pairs`` is the number listed.
    """
    ids = {im.name: im.image_id for im in db.read_all_images()}
    wanted = {pycolmap.image_pair_to_pair_id(ids[a], ids[b]) for a, b in pairs}
    counts = {}
    for name, (pair_ids, nums) in (
        ("matched", db.read_num_matches()),
        ("verified", db.read_two_view_geometry_num_inliers()),
    ):
        counts[name] = sum(1 for p, n in zip(pair_ids, nums, strict=True) if n > 0 and p in wanted)
    return counts


def missing_pairs(db: pycolmap.Database, pairs: Sequence[tuple[str, str]]) -> list[tuple[str, str]]:
    """The pairs without a matches entry or a two-view geometry entry in ``db``.

    pycolmap writes both for every pair it processed, even with no match.
    """
    ids = {im.name: im.image_id for im in db.read_all_images()}
    return [
        (a, b)
        for a, b in pairs
        if not (db.exists_matches(ids[a], ids[b]) and db.exists_two_view_geometry(ids[a], ids[b]))
    ]


def match_sift(
    desc1: np.ndarray, desc2: np.ndarray, max_ratio: float = 0.8, max_distance: float = 0.7
) -> np.ndarray:
    """Mutual nearest neighbours with the ratio test, as COLMAP's SIFT matcher does.

    Args:
        desc1: uint8 or float ``[N1, 128]`` SIFT descriptors (COLMAP layout).
        desc2: ``[N2, 128]``.
        max_ratio: largest ratio of the angular distances to the best and the
            second-best neighbour.
        max_distance: largest angular distance (radians) of a match.
    Returns:
        int64 ``[M, 2]`` indices ``(i1, i2)``.
    """
    if len(desc1) == 0 or len(desc2) == 0:
        return np.zeros((0, 2), np.int64)
    a = torch.nn.functional.normalize(torch.from_numpy(np.asarray(desc1, np.float32)), dim=1)
    b = torch.nn.functional.normalize(torch.from_numpy(np.asarray(desc2, np.float32)), dim=1)
    sim = a @ b.T  # [N1, N2]
    k = min(2, sim.shape[1])
    top, idx = sim.topk(k, dim=1)
    dist = torch.arccos(top.clamp(-1.0, 1.0))
    ok = dist[:, 0] <= max_distance
    if k == 2:
        ok &= dist[:, 0] < max_ratio * dist[:, 1]
    back = sim.argmax(dim=0)  # best in desc1 for each desc2
    i1 = torch.arange(len(a))
    ok &= back[idx[:, 0]] == i1
    return torch.stack([i1[ok], idx[ok, 0]], dim=1).numpy().astype(np.int64)
