"""megaloc-merge: join descriptor files (e.g. torchrun shards) into one."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from .common import add_common_args, nonempty, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-merge",
        description="Join descriptor files made with the same weights and preprocessing, e.g. "
        "the shards FILE.rank{r}-of-{w}.h5 that megaloc-extract writes under torchrun. A name "
        "in several inputs must have the same descriptor. An existing --output is completed "
        "unless --overwrite.",
    )
    p.add_argument(
        "--output",
        required=True,
        type=nonempty("--output", "a descriptor file path (e.g. feats.h5)"),
        help="the joined descriptor file (.h5)",
    )
    p.add_argument(
        "inputs",
        nargs="*",
        type=nonempty("an input file name", "the path of a descriptor file (.h5)"),
        help="descriptor files to join; default: every shard OUTPUT_STEM.rank*-of-W.h5 next to "
        "--output (all ranks must be there)",
    )
    p.add_argument(
        "--atol",
        type=float,
        default=1e-5,
        help="tolerance for duplicate names, a finite number >= 0 (default 1e-5)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace --output instead of adding")
    add_common_args(p, weights=False)
    return p


def _body(args: argparse.Namespace) -> int:
    from ..extract_env import check_output
    from ..io.h5 import list_names
    from ..merge import check_atol, find_shards
    from ..merge import main as merge

    check_atol(args.atol)
    check_output(args.output)  # before looking for shards named after it
    inputs = args.inputs or find_shards(args.output)
    out = merge({"atol": args.atol}, inputs, args.output, overwrite=args.overwrite)
    print(f"{out}: {len(list_names(out))} descriptors from {len(inputs)} file(s)")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser(), _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
