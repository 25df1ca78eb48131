"""megaloc-viz: pictures of retrieval results, pair graphs and reconstructions (PNG)."""

from __future__ import annotations

import argparse
from collections.abc import Sequence
from pathlib import Path

from ..errors import UserError
from .common import add_common_args, nonempty, run


class VizError(UserError, ValueError):
    """Inputs of megaloc-viz that do not fit together."""


MAX_TILE_HEIGHT = 2000  # px: a row of 1 + k tiles this tall is already ~100 MB of RGB


def _path(option: str, what: str):
    return nonempty(option, what, Path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-viz",
        description="Draw retrieval rows (query + top-k), the pair matrix of a pairs file, or a "
        "top-down view of a reconstruction.",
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
        "--pairs",
        type=_path("--pairs", "a pairs file"),
        default=None,
        help="pairs file: show each query's partners (ranked by --descriptors when given)",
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

    rec = sub.add_parser("reconstruction", help="top-down plot of a COLMAP model")
    rec.add_argument(
        "--model", required=True, type=_path("--model", "a folder"), help="COLMAP model folder"
    )
    rec.add_argument(
        "--output", required=True, type=_path("--output", "a PNG file"), help="PNG file to write"
    )

    for s in (rows, mat, rec):
        s.add_argument("--overwrite", action="store_true", help="replace existing outputs")
        add_common_args(s, weights=False)
    return p


def _free(args: argparse.Namespace) -> None:
    """Refuse an existing output unless ``--overwrite``; check a rows folder against the photos.

    A rows ``--output`` is a folder of pictures (never the ``--images`` folder or inside it),
    the others one PNG file.
    """
    from ..io.pictures import check_picture_folder

    path, folder = args.output, args.what == "rows"
    if folder:
        check_picture_folder(path, [args.images], "--output")
    elif path.is_dir():
        raise VizError(f"--output must be a PNG file path, not a folder: {path}")
    if path.exists() and not args.overwrite and (path.is_file() or any(path.iterdir())):
        raise VizError(f"{path} already exists; pass --overwrite to replace it")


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


def _body(args: argparse.Namespace) -> int:
    from .. import viz

    if args.what == "rows":
        for option, value, low in (
            ("--k", args.k, 1),
            ("--num-queries", args.num_queries, 1),
            ("--tile-height", args.tile_height, 16),
        ):
            if value < low:
                raise VizError(f"{option} must be at least {low}, got {value}")
        if args.tile_height > MAX_TILE_HEIGHT:
            raise VizError(
                f"--tile-height must be at most {MAX_TILE_HEIGHT} pixels, got {args.tile_height}"
            )
    if args.what == "rows" and args.pairs is None and args.descriptors is None:
        raise VizError("megaloc-viz rows needs --descriptors and/or --pairs")
    if args.what == "rows" and not args.images.is_dir():  # before the output folder is made
        what = "is not a folder" if args.images.exists() else "not found"
        raise VizError(f"--images {args.images}: {what}; give the folder of the images")
    _free(args)
    if args.what == "rows":
        from ..io.pictures import clear_pictures, record_pictures

        clear_pictures(args.output)  # only the pictures an earlier run recorded
        if args.pairs is not None:
            written = viz.save_pair_rows(
                args.pairs,
                args.images,
                args.output,
                descriptors=args.descriptors,
                num_queries=args.num_queries,
                k=args.k,
                tile_height=args.tile_height,
            )
        else:
            written = _rows_from_descriptors(args)
        record_pictures(args.output, written)
        print(f"wrote {len(written)} picture(s) to {args.output}")
    elif args.what == "matrix":
        print(f"wrote {viz.plot_pair_matrix(args.pairs, args.output)}")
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
