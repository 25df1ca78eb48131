"""Place-recognition evaluation: recall@N of MegaLoc on a database / queries set.

A query counts at N when any of its first N retrieved database images is a
positive (see :mod:`megaloc_sfm.ground_truth` for where positives come from).
Queries without any positive are reported and counted as misses, as the
evaluation code behind the paper's tables does (``without_positive: skip``
leaves them out instead). A query that is itself a database image (the same
file, e.g. one folder given as both) is left out of its own ranking and
positives. Descriptors are extracted into HDF5 files of a cache folder and reused
by later runs with the same weights and descriptor settings (see
:mod:`megaloc_sfm.eval_cache`).

The recall maths is pure and lives in :mod:`megaloc_sfm.recall`; :func:`evaluate`
does the I/O and :func:`main` also writes the JSON report.
"""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .config import merge_conf
from .eval_cache import (
    SPEED_ONLY,
    cache_path,
    describe,
    descriptor_settings,
    extract_conf,
    weights_record,
)
from .recall import (
    EvaluationError,
    drop_self,
    first_positive_rank,
    recall_from_ranks,
    split_recall_ns,
)

__all__ = [
    "SPEED_ONLY",
    "EvaluationError",
    "cache_path",
    "default_conf",
    "describe",
    "descriptor_settings",
    "evaluate",
    "extract_conf",
    "main",
    "same_files",
    "weights_record",
    "write_predictions",
]

logger = logging.getLogger(__name__)

#: how messages name the arguments of :func:`evaluate` and :func:`main` (the CLI: its options)
LABELS: dict[str, str] = {
    "output": "output",
    "predictions_dir": "predictions_dir",
    "database_dir": "database_dir",
    "query_dir": "query_dir",
}

default_conf: dict[str, Any] = {
    "extract": "megaloc",  # a preset name of megaloc_sfm.extract.confs
    "extract_overrides": {},  # merged into the preset (e.g. device, num_workers)
    "positive_dist": 25.0,  # metres, for UTM names and EXIF GPS
    "recall_at": [1, 5, 10, 20],
    "without_positive": "miss",  # queries without a positive: "miss" (count them) or "skip"
    "predictions": {"num": 0, "failures_only": False, "k": 5, "tile_height": 240},
}


# ----------------------------------------------------------------------------- evaluation


def _output_free(path: Path, overwrite: bool, what: str) -> None:
    if path.exists() and not overwrite and (path.is_file() or any(path.iterdir())):
        raise EvaluationError(f"{what} {path} already exists; pass --overwrite to replace it")


def write_predictions(
    path: Path,
    query_names: Sequence[str],
    db_names: Sequence[str],
    indices: np.ndarray,
    scores: np.ndarray,
    positives: Sequence[np.ndarray | None],
) -> Path:
    """Tab-separated ``query rank database score positive`` rows, one per query and rank,
    ranks from 1. positive: 1 or 0 for a query with ground truth (0 on every row of a query
    that has no positive: a miss, framed red in the pictures), ``-`` where ``positives[i]``
    is None (no ground truth for that query)."""
    lines = ["# query\trank\tdatabase\tscore\tpositive"]
    for qi, q in enumerate(query_names):
        truth = positives[qi]
        pos = None if truth is None else {int(p) for p in truth}
        for r, (j, s) in enumerate(zip(indices[qi], scores[qi], strict=True), start=1):
            if j < 0:
                break
            flag = "-" if pos is None else str(int(int(j) in pos))
            lines.append(f"{q}\t{r}\t{db_names[int(j)]}\t{float(s):.6f}\t{flag}")
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("\n".join(lines) + "\n", encoding="utf-8")
    tmp.replace(path)
    return path


def evaluate(
    conf: Mapping[str, Any] | None,
    database_dir: str | Path,
    query_dir: str | Path,
    *,
    ground_truth: str | Path | None = None,
    cache_dir: str | Path | None = None,
    weights: str | Path | None = None,
    model: Any = None,
    predictions_dir: str | Path | None = None,
    overwrite: bool = False,
    labels: Mapping[str, str] | None = None,
) -> dict[str, Any]:
    """Extract (or reuse) descriptors, retrieve, and compute recall@N.

    Descriptors are cached in ``cache_dir`` (default ``megaloc_eval_cache`` in the
    current folder; :func:`main` puts it beside its output, as megaloc-eval does).
    With ``conf["predictions"]["num"] > 0`` pictures of that many queries (the
    first ones, or the first failures at recall@1 with ``failures_only``) and
    ``predictions.tsv`` (every query) go to ``predictions_dir`` (default
    ``predictions``, beside the output with :func:`main`). ``labels``: how messages
    name the arguments (:data:`LABELS`; the CLI gives its option names).

    Returns:
        the result dict written by :func:`main` (``recall`` keyed by N as strings).
    """
    from .ground_truth import load_ground_truth
    from .io.images import list_images
    from .retrieval import topk

    lab = {**LABELS, **(labels or {})}
    conf = merge_conf(default_conf, conf)
    cache_dir = Path("megaloc_eval_cache" if cache_dir is None else cache_dir)
    ext_conf = extract_conf(conf)  # a bad override fails before any work
    database_dir, query_dir = Path(database_dir), Path(query_dir)
    ns = sorted({int(n) for n in conf["recall_at"]})
    if not ns or ns[0] < 1:
        raise EvaluationError(f"recall_at must list positive integers, got {conf['recall_at']}")
    if conf["without_positive"] not in ("miss", "skip"):
        raise EvaluationError(
            f"without_positive must be 'miss' or 'skip', not {conf['without_positive']!r}"
        )
    pconf = conf["predictions"]
    if pconf["num"] > 0:
        from .io.pictures import check_picture_folder

        predictions_dir = Path("predictions" if predictions_dir is None else predictions_dir)
        check_picture_folder(predictions_dir, [database_dir, query_dir], lab["predictions_dir"])
        from .io.pictures import interrupted_leftovers

        # what an interrupted run drew is replaced without --overwrite; anything else is not
        _output_free(predictions_dir, overwrite or interrupted_leftovers(predictions_dir),
                     "predictions folder")  # fmt: skip
    db_names = list_images(database_dir)
    q_names = list_images(query_dir)
    dist = float(conf["positive_dist"])
    # ground truth first: a bad file fails before any extraction
    gt = load_ground_truth(query_dir, q_names, database_dir, db_names, ground_truth, dist)
    record = weights_record(weights, model)
    (db_kept, db), (q_kept, q) = describe(
        conf,
        [(database_dir, db_names), (query_dir, q_names)],
        cache_dir,
        weights=weights,
        model=model,
        record=record,
    )
    if (db_kept, q_kept) != (db_names, q_names):  # unreadable images were left out
        db_names, q_names = db_kept, q_kept
        gt = load_ground_truth(query_dir, q_names, database_dir, db_names, ground_truth, dist)
    for note in gt.notes:
        logger.warning("ground truth: %s", note)
    own = same_files(query_dir, q_names, database_dir, db_names)
    positives = [p[p != o] for p, o in zip(gt.positives, own, strict=True)]
    num_own = int((own >= 0).sum())
    if num_own:
        logger.warning(
            "%d query image(s) are also database images (the same files): each is left out of "
            "its own ranking and positives",
            num_own,
        )
    has_pos = np.array([len(p) > 0 for p in positives], bool)
    without = [n for n, ok in zip(q_names, has_pos, strict=True) if not ok]
    if not has_pos.any():
        raise EvaluationError(
            f"no query has a positive among the {len(db_names)} database images "
            f"(ground truth: {gt.source}, positive distance {conf['positive_dist']} m); "
            f"check {lab['database_dir']}, {lab['query_dir']} and the ground truth"
        )
    skip = conf["without_positive"] == "skip"
    if without:
        how = "left out" if skip else "counted as misses"
        logger.warning("%d query image(s) have no positive: %s", len(without), how)
    asked = ns
    num_db = len(db_names) - (1 if num_own else 0)  # what a query that is in it can retrieve
    ns, left_out = split_recall_ns(asked, num_db)
    if left_out:
        logger.warning("%s", left_out["reason"])
    k = min(max(asked[-1], int(pconf["k"])), num_db)  # predictions.tsv: all asked
    import torch

    got = min(k + 1, len(db_names)) if num_own else k
    top_scores, top_indices = topk(torch.from_numpy(q), torch.from_numpy(db), got)
    indices, scores = drop_self(top_indices.numpy(), top_scores.numpy(), own, k)
    sel = np.arange(len(q_names)) if not skip else np.flatnonzero(has_pos)
    first = first_positive_rank(indices, positives)
    recall = recall_from_ranks(first[sel], ns)
    result: dict[str, Any] = {
        "recall": {str(n): round(v, 4) for n, v in recall.items()},
        "num_queries": len(q_names),
        "num_evaluated": len(sel),
        "num_without_positive": len(without),
        "queries_without_positive": without,
        "num_self_matches": num_own,
        "num_database": len(db_names),
        "recall_left_out": left_out,
        "ground_truth": gt.source,
        "settings": {
            "database": str(database_dir),
            "queries": str(query_dir),
            "extract": conf["extract"],
            "extract_overrides": dict(conf["extract_overrides"]),
            "descriptors": descriptor_settings(ext_conf),
            "positive_dist": float(conf["positive_dist"]),
            "recall_at": asked,
            "without_positive": conf["without_positive"],
            **record,
            "cache_dir": str(cache_dir),
        },
    }
    if pconf["num"] > 0:
        from .io.pictures import clear_pictures, finish_pictures, start_pictures
        from .viz import picture_name, save_retrieval_rows

        assert isinstance(predictions_dir, Path)  # made one above when pictures are asked for
        order = sel[first[sel] != 0] if pconf["failures_only"] else sel
        chosen = order[: int(pconf["num"])].tolist()
        clear_pictures(predictions_dir)  # the pictures an earlier run recorded, nothing else
        planned = [predictions_dir / picture_name(i, q_names[i]) for i in chosen]
        start_pictures(predictions_dir, [*planned, predictions_dir / "predictions.tsv"])
        write_predictions(
            predictions_dir / "predictions.tsv", q_names, db_names, indices, scores, positives
        )
        drawn = save_retrieval_rows(
            query_dir,
            q_names,
            database_dir,
            db_names,
            indices,
            scores,
            predictions_dir,
            select=chosen,
            positives=positives,
            k=int(pconf["k"]),
            tile_height=int(pconf["tile_height"]),
        )
        finish_pictures(predictions_dir)
        result["predictions"] = {"dir": str(predictions_dir), "pictures": len(drawn)}
    return result


def same_files(
    query_dir: Path, q_names: Sequence[str], db_dir: Path, db_names: Sequence[str]
) -> np.ndarray:
    """int ``[Nq]``: the database index of the same file as each query (``-1``: none).

    The same file is the same resolved path (one folder given as both, or a link).
    """
    where = {os.path.realpath(db_dir / n): j for j, n in enumerate(db_names)}
    return np.array([where.get(os.path.realpath(query_dir / n), -1) for n in q_names], np.int64)


def main(
    conf: Mapping[str, Any] | None,
    database_dir: str | Path,
    query_dir: str | Path,
    output: str | Path,
    *,
    overwrite: bool = False,
    cache_dir: str | Path | None = None,
    predictions_dir: str | Path | None = None,
    labels: Mapping[str, str] | None = None,
    **kwargs: Any,
) -> Path:
    """Run :func:`evaluate` and write its result as JSON to ``output``; returns ``output``.

    Keyword arguments are those of :func:`evaluate`; the cache and the pictures
    default to ``megaloc_eval_cache/`` and ``predictions/`` beside ``output`` (as
    megaloc-eval's); an existing ``output`` is refused unless ``overwrite``.
    """
    lab = {**LABELS, **(labels or {})}
    output = Path(output)
    if output.is_dir():
        raise EvaluationError(
            f"{lab['output']} must be a file path (e.g. {output / 'results.json'}), not a "
            f"folder: {output}"
        )
    _output_free(output, overwrite, "results file")
    result = evaluate(
        conf,
        database_dir,
        query_dir,
        overwrite=overwrite,
        cache_dir=output.parent / "megaloc_eval_cache" if cache_dir is None else cache_dir,
        predictions_dir=output.parent / "predictions"
        if predictions_dir is None
        else predictions_dir,
        labels=labels,
        **kwargs,
    )
    output.parent.mkdir(parents=True, exist_ok=True)
    tmp = output.with_name(output.name + ".tmp")
    tmp.write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    tmp.replace(output)
    logger.info("wrote %s", output)
    return output
