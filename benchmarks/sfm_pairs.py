"""megaloc-sfm on data/sacre_coeur: MegaLoc pairs versus exhaustive pairs, in one run.

    python benchmarks/sfm_pairs.py [--weights PATH | --fill-rule] [--num 5] [--max-image-size 800]

Prints, for each retrieval, the pairs matched, the seconds of each stage and
the images registered, then the ratios MegaLoc / exhaustive. ``--fill-rule``
uses the deterministic test weights (their ranking is not MegaLoc's: only the
timings and the pipeline are meaningful then).
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def run_one(retrieval: str, out: Path, args: argparse.Namespace, weights: str | None) -> dict:
    from megaloc_sfm.cli import sfm as sfm_cli

    argv = [
        "--images",
        str(ROOT / "data" / "sacre_coeur"),
        "--outputs",
        str(out),
        "--retrieval",
        retrieval,
        "--num",
        str(args.num),
        "--max-image-size",
        str(args.max_image_size),
        "--threads",
        str(args.threads),
    ]
    if weights:
        argv += ["--weights", weights]
    tic = time.perf_counter()
    rc = sfm_cli.main(argv)
    wall = time.perf_counter() - tic
    s = json.loads((out / "summary.json").read_text())
    return {"rc": rc, "wall": wall, **s}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--fill-rule", action="store_true", help="use the fill-rule test weights")
    p.add_argument("--num", type=int, default=5)
    p.add_argument("--max-image-size", type=int, default=800)
    p.add_argument("--threads", type=int, default=2)
    args = p.parse_args()
    import pycolmap

    pycolmap.logging.alsologtostderr = False
    with tempfile.TemporaryDirectory() as tmp:
        weights = args.weights
        if args.fill_rule:
            from megaloc_sfm.testing import write_fill_rule_checkpoint

            weights = str(write_fill_rule_checkpoint(Path(tmp) / "fill.safetensors"))
        res = {r: run_one(r, Path(tmp) / r, args, weights) for r in ("megaloc", "exhaustive")}
    print(
        f"\nmachine: {platform.processor() or platform.machine()}, {args.threads} threads, "
        f"SIFT at {args.max_image_size} px, pycolmap {pycolmap.__version__}, "
        f"weights: {'fill-rule' if args.fill_rule else weights or 'env/hub'}"
    )
    stages = ["descriptors", "pairs", "features", "matching", "mapping"]
    print(
        f"{'retrieval':<11}{'pairs':>7}{'registered':>12}{'reproj px':>10}"
        + "".join(f"{s:>13}" for s in stages)
        + f"{'total s':>9}"
    )
    for name, r in res.items():
        secs = r["seconds"]
        print(
            f"{name:<11}{r['pairs']['listed']:>7}{r['registered']:>9}/{r['images']:<2}"
            f"{r.get('mean_reprojection_error', float('nan')):>10.2f}"
            + "".join(f"{secs.get(s, 0.0):>13.2f}" for s in stages)
            + f"{r['wall']:>9.1f}"
        )
    m, e = res["megaloc"], res["exhaustive"]
    print(
        f"ratios megaloc/exhaustive: pairs {m['pairs']['listed'] / e['pairs']['listed']:.2f}, "
        f"matching time {m['seconds']['matching'] / max(e['seconds']['matching'], 1e-9):.2f}, "
        f"total time {m['wall'] / e['wall']:.2f}, registered {m['registered']}/{e['registered']}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
