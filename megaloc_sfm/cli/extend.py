"""megaloc-extend: new photos added to a megaloc-sfm model, without building it again."""

from __future__ import annotations

import argparse
import json
from collections.abc import Sequence
from pathlib import Path

from .common import add_common_args, add_set_arg, nonempty, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-extend",
        description="Add new photos to a model that megaloc-sfm built: MegaLoc pairs of each "
        "new photo among all the images, SIFT of the new photos only, matching of those pairs "
        "only, and pycolmap's incremental mapper continuing the model. The reference folder is "
        "only read; the extended model, database and descriptors go to --outputs. Stages are "
        "skipped when their outputs exist and their inputs are unchanged.",
    )
    p.add_argument(
        "--reference",
        type=nonempty("--reference", "a megaloc-sfm outputs folder", Path),
        required=True,
        help="the --outputs folder of the megaloc-sfm run that built the model (or its sfm/)",
    )
    p.add_argument(
        "--images",
        type=nonempty("--images", "a folder", Path),
        required=True,
        help="the folder of the reference's photos, with the new ones in it (searched "
        "recursively); the photos its model has not registered are added",
    )
    p.add_argument(
        "--outputs",
        type=nonempty("--outputs", "a folder", Path),
        required=True,
        help="output folder (not the reference's)",
    )
    p.add_argument(
        "--image-list",
        type=nonempty("--image-list", "a text file of image names, or leave the option out", Path),
        default=None,
        help="only these images (one per line); those its model has not registered are added",
    )
    p.add_argument(
        "--num",
        type=int,
        default=None,
        help="retrieved partners per new photo (default: the reference run's num_pairs)",
    )
    p.add_argument(
        "--sequential",
        type=int,
        default=None,
        metavar="W",
        help="also pair each new photo with its W neighbours before and after it in name order "
        "(within its sub-folder), old or new: for walks and video (pairs.sequential)",
    )
    p.add_argument(
        "--refine-existing",
        action="store_true",
        help="let bundle adjustment refine the reference's camera poses too (the model is then "
        "moved back to the reference's frame); by default they are kept as they are",
    )
    p.add_argument(
        "--no-bridge",
        action="store_true",
        help="leave out the new photos the continued mapping cannot register (by default they "
        "are posed through a small model of their own with their registered neighbours, then "
        "refined against the model: photos past the edge of the reference's map)",
    )
    p.add_argument("--threads", type=int, default=None, help="pycolmap threads (-1: all cores)")
    add_set_arg(p, "mapping.incremental.mapper.abs_pose_min_num_inliers=20 pairs.min_score=0.2")
    p.add_argument("--overwrite", action="store_true", help="replace files no run recorded")
    add_common_args(p, weights=True)
    return p


def _body(args: argparse.Namespace) -> int:
    from ..colmap import extend
    from ..colmap.reconstruction import MappingError
    from ..config import parse_dotlist

    conf = parse_dotlist(list(args.set))
    if args.num is not None:
        conf["num_pairs"] = args.num
    if args.sequential is not None:
        conf.setdefault("pairs", {})["sequential"] = args.sequential
    if args.threads is not None:
        for key in ("features", "matching", "mapping"):
            conf.setdefault(key, {})["num_threads"] = args.threads
    summary_path = args.outputs / "summary.json"
    try:
        model = extend.main(
            conf,
            args.reference,
            args.images,
            args.outputs,
            image_list=args.image_list,
            refine_existing=args.refine_existing,
            bridge=not args.no_bridge,
            weights=args.weights,
            overwrite=args.overwrite,
            verbose=bool(args.verbose),
        )
    except MappingError:
        print(f"summary: {summary_path}")
        raise
    print(f"summary: {summary_path}")
    s = json.loads(summary_path.read_text())
    print(
        f"model: {model} ({s['registered']}/{s['images']} images, "
        f"{len(s['new_registered'])} of {s['new_images']} added; {s['points']} points, "
        f"mean reprojection error {s['mean_reprojection_error']:.2f} px, "
        f"{s['pairs']['listed']} new pairs)"
    )
    if s.get("plot"):
        print(f"plot: {args.outputs / s['plot']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser(), _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
