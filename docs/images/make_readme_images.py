"""Make the README pictures of docs/images/ from the bundled photos.

    python docs/images/make_readme_images.py --weights CHECKPOINT [--model COLMAP_MODEL]
        [--skip-retrieval] [--skip-reconstruction]

Without --weights it writes the deterministic fill-rule weights (untrained:
the retrieval pictures then show an untrained model's rankings, which is what
the file names say) to a temporary file. --model draws the top-down view of an
existing reconstruction; without it a small one is built with pycolmap (SIFT,
exhaustive matching) from data/sacre_coeur.
"""

from __future__ import annotations

import argparse
import logging
import tempfile
from pathlib import Path

import numpy as np
from PIL import Image

ROOT = Path(__file__).resolve().parents[2]
LUND = ROOT / "data" / "lund" / "images"
SACRE_COEUR = ROOT / "data" / "sacre_coeur"
OUT = Path(__file__).resolve().parent


def _stack(paths: list[Path], out: Path) -> Path:
    rows = [np.asarray(Image.open(p).convert("RGB")) for p in paths]
    width = max(r.shape[1] for r in rows)
    rows = [np.pad(r, ((0, 0), (0, width - r.shape[1]), (0, 0)), constant_values=255) for r in rows]
    Image.fromarray(np.concatenate(rows, axis=0)).save(out)
    return out


def retrieval_and_pairs(weights: Path, tmp: Path, tag: str) -> None:
    import shutil

    import torch

    from megaloc_sfm import evaluate, viz
    from megaloc_sfm.io.h5 import read_descriptors
    from megaloc_sfm.io.pairs import write_pairs
    from megaloc_sfm.recall import format_recall_table
    from megaloc_sfm.retrieval import topk

    names = sorted(p.name for p in LUND.glob("*.jpg"))
    db_dir, q_dir = tmp / "db", tmp / "queries"
    db_dir.mkdir()
    q_dir.mkdir()
    for i, n in enumerate(names):
        shutil.copy(LUND / n, (q_dir if i % 4 == 2 else db_dir) / n)
    conf = {
        "extract": "megaloc-max322",
        "extract_overrides": {"device": "cpu"},
        "predictions": {"num": 3, "k": 4, "tile_height": 160},
    }
    result = evaluate.evaluate(
        conf, db_dir, q_dir, cache_dir=tmp / "cache", weights=weights, predictions_dir=tmp / "pred"
    )
    print(format_recall_table(result))
    # the first 3 of the 7 queries (every fourth photo from 03.jpg) against the other 22
    rows = sorted((tmp / "pred").glob("*.png"))
    _stack(rows, OUT / f"retrieval_rows_lund_{tag}.png")
    # pairs among all 29 photos: top-5 by descriptor similarity, as megaloc-pairs does
    cache = sorted((tmp / "cache").glob("*.h5"))
    all_names, desc = read_descriptors(cache)
    d = torch.from_numpy(desc)
    _, idx = topk(d, d, 5, exclude=torch.arange(len(all_names)))
    pairs = [(all_names[i], all_names[j]) for i, row in enumerate(idx.tolist()) for j in row]
    write_pairs(tmp / "pairs.txt", pairs)
    viz.plot_pair_matrix(
        tmp / "pairs.txt",
        OUT / f"pair_matrix_lund_{tag}.png",
        title=f"lund: top-5 pairs of 29 photos ({tag})",
        names=all_names,
    )


def build_sacre_coeur_model(tmp: Path) -> Path:
    """A small SIFT reconstruction of data/sacre_coeur with pycolmap (about a minute on a CPU)."""
    import pycolmap

    db = tmp / "sacre_coeur.db"
    eo = pycolmap.FeatureExtractionOptions()
    eo.max_image_size = 1024
    pycolmap.extract_features(
        db,
        SACRE_COEUR,
        extraction_options=eo,
        camera_mode=pycolmap.CameraMode.PER_IMAGE,
        device=pycolmap.Device.cpu,
    )
    pycolmap.match_exhaustive(db)
    sparse = tmp / "sparse"
    sparse.mkdir()
    maps = pycolmap.incremental_mapping(db, SACRE_COEUR, sparse)
    best = max(maps, key=lambda k: maps[k].num_reg_images())
    return sparse / str(best)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--weights", type=Path, default=None)
    p.add_argument(
        "--label",
        default=None,
        help="what the weights are, for the file names (required with --weights), e.g. "
        "megaloc_published or untrained_fill_rule_weights",
    )
    p.add_argument("--model", type=Path, default=None)
    p.add_argument("--skip-retrieval", action="store_true")
    p.add_argument(
        "--skip-reconstruction",
        action="store_true",
        help="leave the top-down view as it is (a new SIFT reconstruction may differ)",
    )
    args = p.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(name)s %(message)s")
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        if not args.skip_retrieval:
            weights, tag = args.weights, args.label
            if weights is not None and not tag:
                p.error("--weights needs --label (say which weights, e.g. megaloc_published)")
            if weights is None:
                from megaloc_sfm.testing import write_fill_rule_checkpoint

                weights = write_fill_rule_checkpoint(tmp / "fill_rule.safetensors")
                tag = "untrained_fill_rule_weights"
            retrieval_and_pairs(weights, tmp, tag)
        if args.skip_reconstruction:
            return
        import pycolmap

        from megaloc_sfm.viz import plot_reconstruction_topdown

        model = args.model or build_sacre_coeur_model(tmp)
        rec = pycolmap.Reconstruction(str(model))
        plot_reconstruction_topdown(
            rec,
            OUT / "reconstruction_topdown_sacre_coeur.png",
            title=f"sacre_coeur: {rec.num_reg_images()} of 10 photos registered, "
            f"{rec.num_points3D()} points (pycolmap, SIFT)",
        )


if __name__ == "__main__":
    main()
