"""Demo: megaloc-sfm on the 10 Sacre Coeur photos shipped in data/sacre_coeur.

    python pipelines/sacre_coeur.py [--outputs outputs/sacre_coeur] [--weights PATH] [--localize]
                                    [--overwrite]

Runs the whole pipeline (MegaLoc descriptors, pairs, SIFT, matching, incremental
mapping) and prints where the model, summary.json and the top-down plot are. With ``--localize`` it
then builds a reference from 8 photos, localizes the other 2 in it, and adds them to it
with megaloc-extend (outputs/sacre_coeur/extended; a rerun resumes the models and refuses
to replace poses.txt unless ``--overwrite``).
Without reachable MegaLoc weights it stops with exit status 2 and says how to
provide them (``--weights``, ``$MEGALOC_WEIGHTS`` or the Hugging Face cache).

Photos: the Sacre Coeur demo images of hloc (Image Matching Challenge 2021,
from YFCC100M, Flickr Creative Commons); see data/sacre_coeur/SOURCE.txt.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT / "data" / "sacre_coeur"
HELD_OUT = ("02928139_3448003521.jpg", "10265353_3838484249.jpg")


def main(argv: list[str] | None = None) -> int:
    from megaloc_sfm.cli import extend as extend_cli
    from megaloc_sfm.cli import localize as localize_cli
    from megaloc_sfm.cli import sfm as sfm_cli

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--outputs", type=Path, default=ROOT / "outputs" / "sacre_coeur")
    p.add_argument("--weights", default=None)
    p.add_argument("--num", type=int, default=5, help="MegaLoc pairs per image")
    p.add_argument("--max-image-size", type=int, default=800)
    p.add_argument(
        "--localize",
        action="store_true",
        help="also the 8 + 2 demo: localization, then megaloc-extend",
    )
    p.add_argument(
        "--overwrite", action="store_true", help="replace an earlier run's poses.txt (--localize)"
    )
    args = p.parse_args(argv)
    print((IMAGES / "SOURCE.txt").read_text().strip().splitlines()[0])
    common = ["--max-image-size", str(args.max_image_size)]
    if args.weights:
        common += ["--weights", args.weights]
    out = args.outputs / "sfm-all"
    rc = sfm_cli.main(
        ["--images", str(IMAGES), "--outputs", str(out), "--num", str(args.num), *common]
    )
    if rc or not args.localize:
        return rc
    names = sorted(p.name for p in IMAGES.glob("*.jpg"))
    ref_list = args.outputs / "reference-images.txt"
    ref_list.write_text("".join(f"{n}\n" for n in names if n not in HELD_OUT))
    ref = args.outputs / "reference"
    # 8 images: 7 retrieved pairs each is every pair
    rc = sfm_cli.main(
        [
            "--images",
            str(IMAGES),
            "--image-list",
            str(ref_list),
            "--outputs",
            str(ref),
            "--num",
            "7",
            *common,
        ]
    )
    if rc:
        return rc
    qdir = args.outputs / "queries"
    qdir.mkdir(parents=True, exist_ok=True)
    for n in HELD_OUT:
        if not (qdir / n).exists():
            (qdir / n).symlink_to(IMAGES / n)
    loc = [
        "--reference",
        str(ref / "sfm"),
        "--reference-images",
        str(IMAGES),
        "--queries",
        str(qdir),
        "--output",
        str(args.outputs / "poses.txt"),
        "--num",
        "5",
    ]
    if args.weights:
        loc += ["--weights", args.weights]
    if args.overwrite:
        loc.append("--overwrite")
    rc = localize_cli.main(loc)
    if rc:
        return rc
    # the same 2 photos added to the 8-photo model, its poses kept
    ext = ["--reference", str(ref), "--images", str(IMAGES), "--outputs"]
    ext += [str(args.outputs / "extended"), "--num", "5"]
    return extend_cli.main(ext + (["--weights", args.weights] if args.weights else []))


if __name__ == "__main__":
    sys.exit(main())
