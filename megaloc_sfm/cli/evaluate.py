"""megaloc-eval: recall@1/5/10/20 of MegaLoc on a place-recognition set."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from .common import add_common_args, nonempty, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-eval",
        description="Evaluate MegaLoc retrieval: recall@N of queries against a database. "
        "Ground truth, in order: --ground-truth FILE, UTM coordinates in the file names "
        "(@east@north@zone@letter@lat@lon@...@.jpg), GPS in EXIF. Recall@N for N not "
        "smaller than the database is left out (it would be 100% whatever the ranking).",
    )
    p.add_argument(
        "--database",
        required=True,
        type=nonempty("--database", "a path", Path),
        help="folder of database images",
    )
    p.add_argument(
        "--queries",
        required=True,
        type=nonempty("--queries", "a path", Path),
        help="folder of query images",
    )
    p.add_argument(
        "--ground-truth",
        type=nonempty("--ground-truth", "a path", Path),
        default=None,
        help="text file, one line per query: 'query_name positive_db_name ...' (# comments)",
    )
    p.add_argument(
        "--positive-dist",
        type=float,
        default=25.0,
        help="metres within which a database image is a positive (UTM names, EXIF GPS); default 25",
    )
    p.add_argument(
        "--without-positive",
        choices=("miss", "skip"),
        default="miss",
        help="queries with no positive in the database: count them as misses (default, as the "
        "evaluation behind the paper's tables does) or skip them",
    )
    p.add_argument(
        "--output",
        type=nonempty("--output", "a path", Path),
        default=None,
        help="write the results as JSON here",
    )
    p.add_argument(
        "--conf",
        default="megaloc",
        type=nonempty("--conf", "a preset name (e.g. megaloc)"),
        help="extraction preset of megaloc-extract (default megaloc)",
    )
    p.add_argument(
        "--cache-dir",
        type=nonempty("--cache-dir", "a path", Path),
        default=None,
        help="where descriptors are cached and reused (default: megaloc_eval_cache/ beside "
        "--output, else in the current folder)",
    )
    p.add_argument("--device", default=None, help="torch device for the model (default: auto)")
    p.add_argument("--num-workers", type=int, default=None, help="image-loading workers")
    p.add_argument(
        "--save-predictions",
        type=int,
        default=0,
        metavar="N",
        help="write a picture of the top-k retrieved images for the first N queries, and "
        "predictions.tsv for every query",
    )
    p.add_argument(
        "--failures", action="store_true", help="with --save-predictions: only queries wrong at R@1"
    )
    p.add_argument("--predictions-k", type=int, default=5, help="retrieved images per picture")
    p.add_argument(
        "--predictions-dir",
        type=nonempty("--predictions-dir", "a path", Path),
        default=None,
        help="folder of the pictures (default: predictions/ beside --output, else ./predictions)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    add_common_args(p, weights=True)
    return p


#: how the library's messages name its arguments: the options that give them
_LABELS = {
    "output": "--output",
    "predictions_dir": "--predictions-dir",
    "database_dir": "--database",
    "query_dir": "--queries",
}


def _body(args: argparse.Namespace) -> int:
    from ..evaluate import evaluate
    from ..evaluate import main as eval_main
    from ..recall import EvaluationError, format_recall_table

    overrides = {}
    if args.device is not None:
        overrides["device"] = args.device
    if args.num_workers is not None:
        overrides["num_workers"] = args.num_workers
    if args.save_predictions < 0 or args.predictions_k < 1:
        raise EvaluationError("--save-predictions must be >= 0 and --predictions-k >= 1")
    conf = {
        "extract": args.conf,
        "extract_overrides": overrides,
        "positive_dist": args.positive_dist,
        "without_positive": args.without_positive,
        "predictions": {
            "num": args.save_predictions,
            "failures_only": args.failures,
            "k": args.predictions_k,
        },
    }
    # the cache and the pictures default to megaloc_eval_cache/ and predictions/ beside
    # --output (evaluate.main), else in the current folder (evaluate.evaluate)
    kwargs = {
        "ground_truth": args.ground_truth,
        "cache_dir": args.cache_dir,
        "weights": args.weights,
        "predictions_dir": args.predictions_dir,
        "labels": _LABELS,
    }
    if args.output is not None:
        path = eval_main(
            conf, args.database, args.queries, args.output, overwrite=args.overwrite, **kwargs
        )
        result = json.loads(path.read_text())
    else:
        result = evaluate(conf, args.database, args.queries, overwrite=args.overwrite, **kwargs)
    print(format_recall_table(result))
    if result.get("predictions"):
        pred = result["predictions"]
        print(f"{pred['pictures']} picture(s) and predictions.tsv in {pred['dir']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``megaloc-eval``."""
    return run(build_parser(), _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
