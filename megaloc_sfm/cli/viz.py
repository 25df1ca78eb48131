"""megaloc-viz: pictures of retrieval results, pair graphs, reconstructions and
megaloc-localize's retrievals (PNG)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from ..errors import UserError
from ..io.pairs import read_pairs
from .common import add_common_args, nonempty, run


class VizError(UserError, ValueError):
    """Inputs of megaloc-viz that do not fit together."""


MAX_TILE_HEIGHT = 2000  # px: a row of 1 + k tiles this tall is already ~100 MB of RGB


def _path(option: str, what: str):
    return nonempty(option, what, Path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-viz",
        description="Draw retrieval rows (query + top-k), the pair matrix of a pairs file, a "
        "top-down view of a reconstruction, or megaloc-localize's retrievals.",
    )
    sub = p.add_subparsers(dest="what", required=True, metavar="WHAT", help="what to draw")

    rows = sub.add_parser("rows", help="query + top-k retrieved images, one PNG per query")
    rows.add_argument(
        "--images", required=True, type=_path("--images", "a folder"), help="image folder"
    )
    rows.add_argument(
        "--descriptors",
        type=_path("--descriptors", "descriptor files (.h5)"),
        nargs="+",
        default=None,
        help="descriptor h5 file(s): retrieve among them and print scores",
    )
    rows.add_argument(
        "--db-descriptors",
        type=_path("--db-descriptors", "descriptor files (.h5)"),
        nargs="+",
        default=None,
        help="with --pairs: the database's descriptor file(s), when --descriptors holds the "
        "queries' only (query -> database pairs, as megaloc-pairs --db-descriptors)",
    )
    rows.add_argument(
        "--pairs",
        type=_path("--pairs", "a pairs file"),
        default=None,
        help="pairs file: show each query's partners, from both columns of mapping pairs "
        "(ranked by --descriptors when given: their true ranks among all images)",
    )
    rows.add_argument(
        "--query-images",
        type=_path("--query-images", "a folder"),
        default=None,
        help="with --pairs: the folder of the queries (the first names) when they are not in "
        "--images, as for megaloc-localize; partners are read from --images",
    )
    rows.add_argument(
        "--num",
        type=int,
        default=None,
        help="with --pairs and --descriptors: partners per query the pairs were made with "
        "(megaloc-pairs --num); partners outside a query's top NUM are framed orange as not "
        "retrieved (default --k)",
    )
    rows.add_argument(
        "--output",
        required=True,
        type=_path("--output", "a folder"),
        help="output folder (one PNG per query)",
    )
    rows.add_argument(
        "--num-queries", type=int, default=8, help="queries drawn, evenly sampled (default 8)"
    )
    rows.add_argument(
        "--k", type=int, default=5, help="retrieved images (or partners) per row, >= 1 (default 5)"
    )
    rows.add_argument(
        "--tile-height",
        type=int,
        default=200,
        help=f"image height in pixels, 16 to {MAX_TILE_HEIGHT} (default 200)",
    )

    mat = sub.add_parser("matrix", help="adjacency matrix of a pairs file, sorted by name")
    mat.add_argument(
        "--pairs",
        required=True,
        type=_path("--pairs", "a pairs file"),
        help="pairs file, one 'name_a name_b' per line",
    )
    mat.add_argument(
        "--output", required=True, type=_path("--output", "a PNG file"), help="PNG file to write"
    )
    mat.add_argument(
        "--images",
        type=_path("--images", "a folder"),
        default=None,
        help="folder of every image (mapping pairs) or of the database images: those in no "
        "pair are shown and counted too (default: only the images in the pairs)",
    )
    mat.add_argument(
        "--query-images",
        type=_path("--query-images", "a folder"),
        default=None,
        help="folder of every query image (query -> database pairs)",
    )
    mat.add_argument(
        "--descriptors",
        type=_path("--descriptors", "descriptor files (.h5)"),
        nargs="+",
        default=None,
        help="descriptor file(s) naming every image / database image, instead of --images",
    )

    loc = sub.add_parser("localize", help="megaloc-localize's retrievals, one PNG per query")
    loc.add_argument(
        "--log",
        required=True,
        type=_path("--log", "a file"),
        help="the log megaloc-localize wrote beside its poses (<output stem>_log.json)",
    )
    loc.add_argument(
        "--queries",
        required=True,
        type=_path("--queries", "a path"),
        help="megaloc-localize's --queries: a query folder, one image, or an hloc query list",
    )
    loc.add_argument(
        "--query-images",
        type=_path("--query-images", "a folder"),
        default=None,
        help="megaloc-localize's --query-images: the folder a query list's names are in",
    )
    loc.add_argument(
        "--reference-images",
        required=True,
        type=_path("--reference-images", "a folder"),
        help="the reference model's image folder (megaloc-localize's --reference-images)",
    )
    loc.add_argument(
        "--output",
        required=True,
        type=_path("--output", "a folder"),
        help="output folder (one PNG per query)",
    )
    loc.add_argument(
        "--num-queries", type=int, default=8, help="queries drawn, evenly sampled (default 8)"
    )
    loc.add_argument("--k", type=int, default=5, help="retrieved images per row (default 5)")
    loc.add_argument(
        "--tile-height",
        type=int,
        default=200,
        help=f"image height in pixels, 16 to {MAX_TILE_HEIGHT} (default 200)",
    )
    loc.add_argument(
        "--failed", action="store_true", help="draw only the queries that were not localized"
    )

    rec = sub.add_parser("reconstruction", help="top-down plot of a COLMAP model")
    rec.add_argument(
        "--model", required=True, type=_path("--model", "a folder"), help="COLMAP model folder"
    )
    rec.add_argument(
        "--output", required=True, type=_path("--output", "a PNG file"), help="PNG file to write"
    )

    for s in (rows, mat, rec, loc):
        s.add_argument("--overwrite", action="store_true", help="replace existing outputs")
        add_common_args(s, weights=False)
    return p


def _sources(args: argparse.Namespace) -> list[Path]:
    """The image folders a picture folder must not be, nor lie in."""
    if args.what == "localize":
        return [args.query_dir, args.reference_images]
    return [args.images, *([args.query_images] if args.query_images else [])]


def _free(args: argparse.Namespace) -> None:
    """Refuse an existing output unless ``--overwrite``; check a picture folder against the
    photos.

    The ``--output`` of rows and localize is a folder of pictures (never an image folder
    read, or inside it), the others one PNG file.
    """
    from ..io.pictures import check_picture_folder

    path, folder = args.output, args.what in ("rows", "localize")
    if folder:
        check_picture_folder(path, _sources(args), "--output")
    elif path.is_dir():
        raise VizError(f"--output must be a PNG file path, not a folder: {path}")
    if path.exists() and not args.overwrite and (path.is_file() or any(path.iterdir())):
        raise VizError(f"{path} already exists; pass --overwrite to replace it")


def _folder(option: str, path: Path) -> None:
    if not path.is_dir():
        what = "is not a folder" if path.exists() else "not found"
        raise VizError(f"{option} {path}: {what}; give the folder of the images")


def _check_sizes(args: argparse.Namespace) -> None:
    checks = [("--k", args.k, 1), ("--num-queries", args.num_queries, 1)]
    checks += [("--tile-height", args.tile_height, 16)]
    if getattr(args, "num", None) is not None:
        checks.append(("--num", args.num, 1))
    for option, value, low in checks:
        if value < low:
            raise VizError(f"{option} must be at least {low}, got {value}")
    if args.tile_height > MAX_TILE_HEIGHT:
        raise VizError(
            f"--tile-height must be at most {MAX_TILE_HEIGHT} pixels, got {args.tile_height}"
        )


def _matrix_names(args: argparse.Namespace) -> dict:
    """``names`` / ``query_names`` for the matrix from --images/--descriptors/--query-images,
    checked against the pairs (a name of the pairs missing there is refused)."""
    from ..io.h5 import list_names
    from ..io.images import list_images

    if args.images is not None and args.descriptors is not None:
        raise VizError("give --images or --descriptors for the matrix's names, not both")
    pairs = read_pairs(args.pairs)
    firsts, seconds = {a for a, _ in pairs}, {b for _, b in pairs}
    directed = args.query_images is not None or not (firsts & seconds)
    out: dict = {}
    if args.query_images is not None:
        _folder("--query-images", args.query_images)
        out["query_names"] = list_images(args.query_images)
        _check_listed(firsts, out["query_names"], f"--query-images {args.query_images}")
    if args.images is not None or args.descriptors is not None:
        if args.images is not None:
            _folder("--images", args.images)
            names, where = list_images(args.images), f"--images {args.images}"
        else:
            names = sorted({n for f in args.descriptors for n in list_names(f)})
            where = "--descriptors " + " ".join(map(str, args.descriptors))
        if directed and args.query_images is None:  # one folder: the database is the rest
            names = sorted(set(names) - firsts)
        _check_listed(seconds if directed else firsts | seconds, names, where)
        out["names"] = names
    return out


def _check_listed(needed: set[str], names: list[str], where: str) -> None:
    missing = sorted(needed - set(names))
    if missing:
        raise VizError(
            f"{len(missing)} image(s) of the pairs are not in {where}, e.g. {missing[0]}; give "
            "the folder (or descriptors) the pairs were made from"
        )


def _rows_from_descriptors(args: argparse.Namespace) -> list[Path]:
    import numpy as np
    import torch

    from ..io.h5 import read_descriptors
    from ..retrieval import topk
    from ..viz import save_retrieval_rows

    names, desc = read_descriptors(args.descriptors)
    if len(names) < 2:
        raise VizError("the descriptor file(s) hold fewer than 2 images; nothing to retrieve")
    n = len(names)
    pick = np.linspace(0, n - 1, min(args.num_queries, n)).round().astype(int)
    pick = sorted(set(pick.tolist()))
    q = torch.from_numpy(desc[pick])
    scores, idx = topk(q, torch.from_numpy(desc), min(args.k, n - 1), exclude=torch.tensor(pick))
    full_idx = np.full((n, idx.shape[1]), -1, np.int64)
    full_sc = np.zeros((n, idx.shape[1]), np.float32)
    full_idx[pick], full_sc[pick] = idx.numpy(), scores.numpy()
    drawn = {names[i] for i in [*pick, *idx.flatten().tolist()] if i >= 0}
    missing = sorted(n for n in drawn if not (args.images / n).is_file())
    if missing:  # before the output folder is made
        raise VizError(
            f"{len(missing)} image(s) of the descriptors are not in --images {args.images}, e.g. "
            f"{missing[0]}; give the folder that the descriptors were extracted from"
        )
    return save_retrieval_rows(
        args.images,
        names,
        args.images,
        names,
        full_idx,
        full_sc,
        args.output,
        select=pick,
        k=args.k,
        tile_height=args.tile_height,
    )


def _rows(args: argparse.Namespace) -> list[Path]:
    from .. import viz

    if args.pairs is None:
        return _rows_from_descriptors(args)
    return viz.save_pair_rows(
        args.pairs,
        args.images,
        args.output,
        descriptors=args.descriptors,
        num_queries=args.num_queries,
        k=args.k,
        tile_height=args.tile_height,
        query_dir=args.query_images,
        num=args.num,
        db_descriptors=args.db_descriptors,
    )


def _body(args: argparse.Namespace) -> int:
    from .. import viz

    if args.what in ("rows", "localize"):
        _check_sizes(args)
    if args.what == "rows":  # the arguments and folders before the output folder is touched
        if args.pairs is None and args.descriptors is None:
            raise VizError("megaloc-viz rows needs --descriptors and/or --pairs")
        if args.pairs is None and (args.query_images, args.num, args.db_descriptors) != (None,) * 3:
            raise VizError("--query-images, --num and --db-descriptors go with --pairs")
        if args.db_descriptors is not None and args.descriptors is None:
            raise VizError("--db-descriptors goes with --descriptors (the queries' files)")
        given = {"--pairs": [args.pairs] if args.pairs else [], "--descriptors": args.descriptors,
                 "--db-descriptors": args.db_descriptors}  # fmt: skip
        for option, f in [(o, f) for o, fs in given.items() for f in fs or ()]:
            if not f.is_file():  # before any old picture is removed
                raise VizError(f"{option} {f}: file not found")
        if args.query_images is not None and args.descriptors and not args.db_descriptors:
            firsts, seconds = zip(*read_pairs(args.pairs), strict=True)
            if set(firsts) & set(seconds):
                raise VizError("queries and database share names: give --db-descriptors too")
        _folder("--images", args.images)
        if args.query_images is not None:
            _folder("--query-images", args.query_images)
    if args.what == "localize":
        from ..colmap.queries import find_queries
        from ..viz_sfm import read_localization_log

        _folder("--reference-images", args.reference_images)
        entries = read_localization_log(args.log)
        args.query_dir = find_queries(args.queries, args.query_images)[0]
    names = _matrix_names(args) if args.what == "matrix" else {}
    _free(args)
    if args.what in ("rows", "localize"):
        from ..io.pictures import clear_pictures, record_pictures

        clear_pictures(args.output)  # only the pictures an earlier run recorded
        if args.what == "rows":
            written = _rows(args)
        else:
            written = viz.save_localization_rows(
                entries,
                args.query_dir,
                args.reference_images,
                args.output,
                num_queries=args.num_queries,
                k=args.k,
                tile_height=args.tile_height,
                failed_only=args.failed,
            )
        record_pictures(args.output, written)
        print(f"wrote {len(written)} picture(s) to {args.output}")
    elif args.what == "matrix":
        print(f"wrote {viz.plot_pair_matrix(args.pairs, args.output, **names)}")
    else:
        if not args.model.is_dir():
            raise VizError(f"reconstruction folder not found: {args.model}")
        try:
            import pycolmap

            rec = pycolmap.Reconstruction(str(args.model))
        except Exception as err:  # pycolmap raises plain exceptions on bad models
            raise VizError(f"cannot read the COLMAP model in {args.model}: {err}") from err
        print(f"wrote {viz.plot_reconstruction_topdown(rec, args.output)}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of ``megaloc-viz``."""
    return run(build_parser(), _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
