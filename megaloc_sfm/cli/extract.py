"""megaloc-extract: a folder of images -> MegaLoc descriptors in hloc's HDF5 layout."""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence

from ..errors import UserError
from .common import add_common_args, nonempty, run

logger = logging.getLogger(__name__)


def build_parser() -> argparse.ArgumentParser:
    from ..extract_presets import PRECISIONS, confs  # torch-free: --help is quick

    p = argparse.ArgumentParser(
        prog="megaloc-extract",
        description="Compute MegaLoc global descriptors (8448-d) for every image of a folder and "
        "store them in hloc's layout (one group per image, dataset 'global_descriptor'). "
        "Resumable: rerun the same command after an interruption; an image whose file changed "
        "(size or modification time) since its descriptor was written is extracted again. "
        "Under torchrun each process "
        "writes its shard FILE.rank{r}-of-{w}.h5 (join them with megaloc-merge).",
    )
    p.add_argument(
        "--images",
        required=True,
        type=nonempty("--images", "a folder"),
        help="image folder (searched recursively)",
    )
    p.add_argument(
        "--output",
        required=True,
        type=nonempty("--output", "a descriptor file path (e.g. feats.h5)"),
        help="descriptor file (.h5) to create or complete",
    )
    p.add_argument(
        "--image-list",
        type=nonempty("--image-list", "a text file of image names, or leave the option out"),
        help="text file of image names (relative to --images) to use",
    )
    p.add_argument(
        "--conf",
        default=None,
        type=nonempty("--conf", "a preset name (e.g. megaloc), or leave the option out"),
        help=f"preprocessing preset: {', '.join(confs)}, or any megaloc-<N> (square N) / "
        "megaloc-max<N> (long side N), each also as ...-fast (8-bit resize, JPEGs decoded "
        "at 1/2-1/8 scale: faster for large photos, not bit-identical). Default: megaloc "
        "(322x322)",
    )
    p.add_argument(
        "--resize-max",
        type=int,
        help="keep the aspect ratio with the long side at N (rounded to multiples of 14); "
        "same as --conf megaloc-maxN (at least 126)",
    )
    p.add_argument("--batch-size", type=int, help="images per forward pass (default from preset)")
    p.add_argument("--num-workers", type=int, help="image reading processes (default 2)")
    p.add_argument("--device", default=None, help="auto (default), cpu, cuda or cuda:N")
    p.add_argument(
        "--precision", choices=PRECISIONS, help="fp32 (default); bf16 (CPU/GPU), fp16 (GPU)"
    )
    p.add_argument("--as-half", action="store_true", help="store descriptors as float16")
    p.add_argument(
        "--fold-every",
        type=int,
        help="descriptors journalled before they are folded into the file (default 2048)",
    )
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="delete an existing --output and start anew (default: complete it)",
    )
    add_common_args(p, weights=True)
    return p


def _body(args: argparse.Namespace) -> int:
    from ..config import ConfigError, merge_conf
    from ..extract import get_conf
    from ..extract import run as extract

    if args.conf is not None and args.resize_max is not None:
        raise UserError(
            f"give --conf or --resize-max, not both (--resize-max {args.resize_max} is "
            f"--conf megaloc-max{args.resize_max})"
        )
    conf = get_conf(args.conf if args.conf is not None else "megaloc")
    if args.resize_max is not None:
        conf["preprocessing"].update(resize=None, resize_max=args.resize_max)
        conf["output"] = f"global-feats-megaloc-max{args.resize_max}"
    override = {
        "batch_size": args.batch_size,
        "num_workers": args.num_workers,
        "device": args.device,
        "precision": args.precision,
        "fold_every": args.fold_every,
    }
    override = {k: v for k, v in override.items() if v is not None}
    if args.as_half:
        override["as_half"] = True
    try:
        conf = get_conf(merge_conf(conf, override))
    except ConfigError as err:  # name the option the user typed
        key = str(err).split(" ", 1)[0]
        if key in override and key != "as_half":
            raise ConfigError(f"--{key.replace('_', '-')} {str(err).split(' ', 1)[1]}") from None
        raise
    report = extract(
        conf,
        args.images,
        args.output,
        image_list=args.image_list,
        weights=args.weights,
        overwrite=args.overwrite,
    )
    if report.failed:
        # the names and reasons are in the log (a warning each, and the summary)
        print(
            f"megaloc-extract: {len(report.failed)} image(s) failed and have no descriptor in "
            f"{report.output} (listed in the log); {len(report.extracted)} extracted, "
            f"{len(report.skipped)} already there"
        )
        return 1
    changed = f" ({len(report.changed)} changed since extracted)" if report.changed else ""
    print(
        f"{report.output}: {len(report.extracted)} extracted{changed}, "
        f"{len(report.skipped)} already there"
    )
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser(), _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
