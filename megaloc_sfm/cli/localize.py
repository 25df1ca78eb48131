"""megaloc-localize: poses of query images in a pycolmap reference model."""

from __future__ import annotations

import argparse
import json
import logging
import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .common import add_common_args, add_set_arg, run

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-localize",
        description="Localize query images in a COLMAP model: MegaLoc retrieval, SIFT matching "
        "against the retrieved reference images, 2D-3D through their tracks, pycolmap LO-RANSAC "
        "absolute pose and refinement. Writes 'name qw qx qy qz tx ty tz' (world to camera).",
    )
    p.add_argument("--reference", type=Path, help="reference COLMAP model (e.g. OUTPUTS/sfm)")
    p.add_argument("--reference-images", type=Path, help="the reference model's image folder")
    p.add_argument(
        "--reference-db",
        type=Path,
        default=None,
        help="the model's COLMAP database (default: database.db in or beside --reference)",
    )
    p.add_argument(
        "--queries",
        type=Path,
        help="query image folder, one query image, or an hloc query list "
        "'name MODEL W H params...'",
    )
    p.add_argument(
        "--query-images",
        type=Path,
        default=None,
        help="folder the query list's names are relative to (default: the list's folder)",
    )
    p.add_argument("--output", type=Path, help="pose file to write, e.g. poses.txt")
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        help="YAML config: a file, or the bundled name localize",
    )
    p.add_argument("--num", type=int, default=None, help="retrieved images per query (default 10)")
    p.add_argument("--ransac-threshold", type=float, default=None, help="px (default 12)")
    p.add_argument("--min-inliers", type=int, default=None, help="default 12")
    p.add_argument("--max-image-size", type=int, default=None, help="query SIFT long side, px")
    p.add_argument(
        "--fallback",
        choices=["none", "top1"],
        default=None,
        help="top1: give failed queries the pose of their top-1 reference image",
    )
    p.add_argument(
        "--evaluate",
        type=Path,
        default=None,
        metavar="GT_POSES",
        help="ground-truth poses (same format): print the share of the queries within each "
        "threshold (ground-truth poses of images not queried are left out)",
    )
    add_set_arg(p, "features.extraction.sift.max_num_features=4096")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --output, its _log.json and _eval.json",
    )
    add_common_args(p, weights=True)
    return p


def conf_from_args(args: argparse.Namespace) -> dict[str, Any]:
    from ..colmap.localize import default_conf, refuse_sfm_only
    from ..config import load_config, parse_dotlist
    from .sfm import user_conf

    # megaloc-sfm's camera keys get their own line, not the generic "unknown option"
    refuse_sfm_only(load_config(args.config) if args.config else {}, f" in {args.config}")
    refuse_sfm_only(parse_dotlist(list(args.set)), " (from --set)")
    conf = user_conf(default_conf, args.config, args.set)
    for key, value in {
        "num": args.num,
        "ransac_threshold": args.ransac_threshold,
        "min_inliers": args.min_inliers,
        "fallback": args.fallback,
    }.items():
        if value is not None:
            conf[key] = value
    if args.max_image_size is not None:
        conf["features"]["max_image_size"] = args.max_image_size
    return conf


def _body(args: argparse.Namespace) -> int:
    from ..colmap import localize, pose_eval
    from ..errors import UserError

    unposed: str | None = None  # the error of a run that posed no query
    if args.output is None:
        raise UserError("--output is required (the pose file to write)")
    if not args.output.name or args.output.is_dir():  # "" reads as "."
        raise UserError(f"--output must be a pose file (e.g. poses.txt), not {str(args.output)!r}")
    if args.evaluate is not None and not Path(args.evaluate).is_file():
        raise UserError(f"--evaluate: ground-truth pose file not found: {args.evaluate}")
    localize_args = (args.reference, args.reference_images, args.queries)
    eval_path = localize.eval_path(args.output)
    localizing = any(a is not None for a in localize_args)
    if args.evaluate is not None and not args.overwrite and not localizing:
        localize.check_free([eval_path])  # a run checks it with its poses and log
    if localizing:
        if any(a is None for a in localize_args):
            raise UserError("--reference, --reference-images and --queries go together")
        localize.main(
            conf_from_args(args),
            args.reference,
            args.reference_images,
            args.queries,
            args.output,
            query_images=args.query_images,
            reference_db=args.reference_db,
            weights=args.weights,
            overwrite=args.overwrite,
            verbose=bool(args.verbose),
        )
        log = json.loads(localize.log_path(args.output).read_text())
        summary = log["summary"]
        posed = summary.get("fallback_poses") or []
        more = f" ({len(posed)} more with a fallback pose)" if posed else ""
        print(
            f"localized {summary['localized']} of {summary['queries']} queries{more}: {args.output}"
        )
        if summary["failed"]:
            print("not localized: " + " ".join(summary["failed"]))
        if summary["queries"] and not summary["localized"] and not posed:
            unposed = _unposed_line(args.output, log)
    elif args.evaluate is None:
        raise UserError("give --reference/--reference-images/--queries, or --evaluate GT_POSES")
    if args.evaluate is not None:
        queried, localized = _run_log(args.output)
        result = pose_eval.evaluate_poses(
            pose_eval.read_poses(args.output),
            pose_eval.read_poses(args.evaluate),
            queries=queried,
            localized=localized,
        )
        eval_path.write_text(json.dumps(_finite(result), indent=2))
        print(f"{_evaluated_line(result)}; {pose_eval.format_recall(result)}")
        print(f"per-query errors: {eval_path}")
    if unposed:  # after every output is written: the log keeps each query's reason
        raise localize.LocalizationError(unposed)
    return 0


def _unposed_line(output: Path, log: dict[str, Any]) -> str:
    """The error of a run that localized none of its queries (nor gave one a fallback pose)."""
    from ..colmap.localize import log_path

    queries = log["queries"]
    reasons = [str(e.get("reason")) for e in queries.values()]
    why = "; ".join(f"{n}: {r}" for n, r in list(zip(queries, reasons, strict=True))[:3])
    unread = ("MegaLoc could not describe it", "SIFT could not run")
    if all(r.startswith(unread) for r in reasons):  # neither a setting nor a fallback helps
        advice = "replace those files with readable JPEG or PNG images"
    else:
        advice = "check that the queries show the reference scene, or lower --min-inliers, "
        advice += (
            "raise --num"
            if log["summary"].get("fallback") == "top1"
            else ("raise --num, or pass --fallback top1")
        )
    return (
        f"no query of {len(queries)} was localized ({why}{' ...' if len(queries) > 3 else ''}); "
        f"{output} holds no pose and {log_path(output)} every query's reason: {advice}"
    )


def _run_log(output: Path) -> tuple[list[str] | None, list[str] | None]:
    """``(queries, localized)`` of the run that wrote ``output`` (its ``_log.json``): every
    query, and those it localized (a fallback pose is no success); ``(None, None)`` without
    a log (every ground-truth pose a query, every estimate localized)."""
    from ..colmap.localize import log_path
    from ..errors import UserError

    path = log_path(output)
    if not path.is_file():
        logger.info("no %s: every ground-truth pose counts as a query", path)
        return None, None
    try:
        log = json.loads(path.read_text())["queries"]
        ok = [str(n) for n, e in log.items() if isinstance(e, dict) and e.get("success") is True]
        return [str(n) for n in log], ok
    except (ValueError, KeyError, TypeError, AttributeError) as err:
        raise UserError(
            f"cannot read the query names from {path} ({type(err).__name__}: {err}); "
            "it is the log megaloc-localize wrote beside --output"
        ) from err


def _evaluated_line(result: dict[str, Any]) -> str:
    """``evaluated 2 query(ies) with a ground-truth pose (...left out): 1 localized, 1
    fallback pose(s), 0 without a pose``."""
    left = []
    if result["not_queried"]:
        left.append(f"{result['not_queried']} ground-truth pose(s) of no query")
    if result["without_ground_truth"]:
        left.append(f"{len(result['without_ground_truth'])} query(ies) without ground truth")
    note = f" ({' and '.join(left)} left out)" if left else ""
    return (
        f"evaluated {result['evaluated']} query(ies) with a ground-truth pose{note}: "
        f"{result['localized']} localized, {result['fallback']} fallback pose(s), "
        f"{result['failed']} without a pose"
    )


def _finite(value: Any) -> Any:
    """``value`` with infinite or NaN floats (a query without a pose) as None: valid JSON."""
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser(), _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
