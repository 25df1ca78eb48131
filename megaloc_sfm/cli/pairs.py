"""megaloc-pairs: image pairs for hloc/COLMAP from MegaLoc descriptors.

megaloc-pairs --images DIR --num 20 [--output pairs.txt] [--descriptors FILE.h5]
megaloc-pairs --descriptors FILE.h5 --num 20 --output pairs.txt
"""

from __future__ import annotations

import argparse
import logging
from collections.abc import Sequence
from pathlib import Path

from ..config import ConfigError, parse_dotlist
from ..errors import UserError
from .common import add_common_args, add_set_arg, nonempty, run

logger = logging.getLogger("megaloc_sfm.cli.pairs")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-pairs",
        description="Write the image pairs a 3D pipeline should match ('name_a name_b' per "
        "line, each query's partners by decreasing MegaLoc similarity), extracting the "
        "descriptors that are missing.",
    )
    src = p.add_argument_group("inputs")
    src.add_argument(
        "--images",
        type=nonempty("--images", "a path", Path),
        help="image folder (searched recursively)",
    )
    src.add_argument(
        "--image-list",
        type=nonempty("--image-list", "a path", Path),
        help="restrict --images to the names in this file",
    )
    src.add_argument(
        "--descriptors",
        nargs="+",
        type=nonempty("--descriptors", "a descriptor file or folder"),
        help="query descriptors (hloc HDF5; several files, e.g. torchrun shards, are read as "
        "one). With --images: one file, completed there; default global-feats-<preset>.h5 "
        "next to --output. A folder means that default name in it",
    )
    src.add_argument(
        "--output",
        type=nonempty("--output", "a pairs file or folder"),
        help="pairs file, or a folder (existing or ending with /) to hold "
        "pairs-megaloc-top<K>.txt (default: that name next to --descriptors, else here)",
    )
    src.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing pairs file (and files in the --visualize folder)",
    )
    src.add_argument(
        "--conf",
        default=None,
        type=nonempty("--conf", "a preset name (e.g. megaloc), or leave the option out"),
        help="extraction preset (default megaloc; megaloc-fast for large photos, see "
        "megaloc-extract --help)",
    )
    src.add_argument("--resize-max", type=int, help="extraction: long side N (preset megaloc-maxN)")
    sel = p.add_argument_group("selection (hloc's pairs_from_retrieval)")
    sel.add_argument("--num", type=int, default=20, help="partners per query (default 20)")
    sel.add_argument("--query-prefix", nargs="+", help="queries: names starting with any of these")
    sel.add_argument(
        "--query-list",
        type=nonempty("--query-list", "a path", Path),
        help="queries: names listed in this file",
    )
    sel.add_argument("--db-prefix", nargs="+", help="database: names starting with any of these")
    sel.add_argument(
        "--db-list",
        type=nonempty("--db-list", "a path", Path),
        help="database: names listed in this file",
    )
    sel.add_argument(
        "--db-model",
        type=nonempty("--db-model", "a path", Path),
        help="database: images of this COLMAP model",
    )
    sel.add_argument(
        "--db-descriptors",
        type=nonempty("--db-descriptors", "a path", Path),
        nargs="+",
        help="database descriptor file(s)",
    )
    sel.add_argument("--min-score", type=float, help="drop partners scoring below this")
    sel.add_argument(
        "--unique",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="drop the reverse duplicate of a pair (default: on when queries = database)",
    )
    sel.add_argument(
        "--sequential",
        type=int,
        default=0,
        metavar="W",
        help="also pair each query with its W successors (sorted names, per sub-folder)",
    )
    eng = p.add_argument_group("search")
    eng.add_argument(
        "--index",
        choices=("torch", "faiss"),
        default="torch",
        help="torch: exact chunked search, CPU or GPU (default); faiss: a FAISS index "
        "(pip install faiss-cpu), see --faiss-factory",
    )
    eng.add_argument(
        "--faiss-factory",
        default="Flat",
        help="faiss index_factory string: Flat (exact, default), or approximate IVF<k>,Flat / "
        "IVF<k>,PQ64, which need at least k database descriptors (about 39*k to train well)",
    )
    eng.add_argument(
        "--nprobe", type=int, default=32, help="IVF lists searched (approximate; default 32)"
    )
    eng.add_argument(
        "--precision",
        choices=("fp32", "bf16"),
        default="fp32",
        help="torch index scores: fp32 (default) or bf16 (faster on GPUs; rows whose ranking "
        "bf16 cannot settle are recomputed in fp32)",
    )
    eng.add_argument(
        "--memory-budget", type=float, default=512, help="MB per score block (default 512)"
    )
    eng.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:1 ...")
    add_set_arg(p, "min_score=0.3, winning over the option of that key", "pairs conf")
    p.add_argument(
        "--visualize",
        type=nonempty("--visualize", "a path", Path),
        metavar="DIR",
        help="also draw retrieval rows for a sample of queries and the pair matrix in DIR "
        "(megaloc_sfm.viz; needs --images)",
    )
    add_common_args(p, weights=True)
    return p


def _pairs_conf(args: argparse.Namespace) -> dict:
    conf = {
        "num": args.num,
        "min_score": args.min_score,
        "unique": args.unique,
        "sequential": args.sequential,
        "index": args.index,
        "faiss_factory": args.faiss_factory,
        "nprobe": args.nprobe,
        "precision": args.precision,
        "memory_budget_mb": args.memory_budget,
        "device": args.device,
    }
    sets = parse_dotlist(args.set)
    conf.update(sets)
    try:
        from ..pairs_conf import get_conf

        return get_conf(conf)
    except ConfigError as err:  # name what the user typed, not the conf key
        msg = str(err).replace("unknown option 'conf.", "unknown option '")
        for key in sorted(conf, key=len, reverse=True):
            flag = f"{key} (from --set)" if key in sets else _FLAGS.get(key, key)
            msg = msg.replace(f"conf.{key}", flag)
        if "unknown option" in msg:
            msg += " (from --set)"
        raise ConfigError(msg) from None


#: the option behind each pairs conf key (--set KEY=VALUE overrides them)
_FLAGS = {
    "num": "--num",
    "min_score": "--min-score",
    "unique": "--unique",
    "sequential": "--sequential",
    "index": "--index",
    "faiss_factory": "--faiss-factory",
    "nprobe": "--nprobe",
    "precision": "--precision",
    "memory_budget_mb": "--memory-budget",
    "device": "--device",
}


def _preset(args: argparse.Namespace) -> str:
    """The extraction preset: ``megaloc-max<N>`` for --resize-max N, else --conf."""
    if args.conf is not None and args.resize_max is not None:
        raise UserError(
            f"give --conf or --resize-max, not both (--resize-max {args.resize_max} is "
            f"--conf megaloc-max{args.resize_max})"
        )
    return (
        f"megaloc-max{args.resize_max}" if args.resize_max is not None else args.conf or "megaloc"
    )


def _visualize(args: argparse.Namespace, pairs_path: Path, descriptors: Path | None) -> None:
    """Hook to megaloc_sfm.viz: retrieval rows for a sample of queries and the pair matrix."""
    from .. import viz
    from ..io.pictures import clear_pictures, record_pictures

    clear_pictures(args.visualize)  # only the pictures an earlier run recorded
    # a row ranks a query's partners among the database's descriptors
    written = viz.visualize_pairs(
        pairs_path, args.images, args.visualize, descriptors=descriptors, num=args.num,
        db_descriptors=args.db_descriptors,
    )  # fmt: skip
    record_pictures(args.visualize, written)  # viz logs how many it drew, and where


#: how the library's messages name its arguments: the options that give them
_LABELS = {
    "descriptors": "--descriptors",
    "db_descriptors": "--db-descriptors",
    "output": "--output",
    "overwrite": "--overwrite",
    "image_dir": "--images",
    "image_list": "--image-list",
    "min_score": "--min-score",
}


def _one_folder(images: Path, db_files: Sequence[Path]) -> None:
    """Refuse --visualize of a database described from another folder than --images: the
    pictures are drawn from --images alone (megaloc-viz rows --query-images draws those)."""
    import os

    from ..pairs_select import image_roots

    roots = image_roots([Path(f) for f in db_files if Path(f).is_file()])
    other = sorted({r for r in roots if r and r != os.path.realpath(images)})
    if other:
        raise UserError(
            f"--visualize draws from --images {images}, but --db-descriptors describe the "
            f"photos of {other[0]}: draw these pairs with megaloc-viz rows --images {other[0]} "
            f"--query-images {images} --pairs PAIRS --descriptors Q.h5 --db-descriptors DB.h5"
        )


def body(args: argparse.Namespace) -> int:
    if args.visualize is not None:
        if args.images is None:
            raise UserError("--visualize needs --images (the pictures to draw)")
        from ..io.pictures import check_picture_folder

        check_picture_folder(args.visualize, [args.images], "--visualize")
        if args.db_descriptors:
            _one_folder(args.images, args.db_descriptors)
    conf = _pairs_conf(args)
    preset = _preset(args)
    if args.visualize is not None and not args.overwrite:
        from ..io.pictures import check_no_foreign_pictures

        # the pictures are rows/*.png and pair_matrix.png: other files cannot be drawn over
        check_no_foreign_pictures(args.visualize, "--visualize", ["rows", "pair_matrix.png"])
    from .. import pairs as stage  # torch: not needed for --help

    report = stage.run(
        conf, args.descriptors, args.output, overwrite=args.overwrite, image_dir=args.images,
        image_list=args.image_list, extract_conf=preset, weights=args.weights, labels=_LABELS,
        query_prefix=args.query_prefix, query_list=args.query_list, db_prefix=args.db_prefix,
        db_list=args.db_list, db_model=args.db_model, db_descriptors=args.db_descriptors,
    )  # fmt: skip
    if args.visualize is not None:
        _visualize(args, report.output, report.descriptors)
    # stdout: what was written, as megaloc-extract says it; the log is on stderr
    if report.failed:
        print(
            f"megaloc-pairs: {len(report.failed)} image(s) could not be read and have no pairs "
            f"(listed in the log); {report.num_pairs} pairs of {report.num_queries} queries in "
            f"{report.output}"
        )
        return 1
    print(f"{report.output}: {report.num_pairs} pairs of {report.num_queries} queries")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser(), body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
