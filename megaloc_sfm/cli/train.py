"""``megaloc-train``: fine-tune MegaLoc the way the paper trains it.

Examples::

    megaloc-train --config configs/train_colmap.yaml --output runs/mymap datasets.0.root=...
    megaloc-train --dataset folders:DIR --iterations 1000 --places-per-batch 32 \\
        --weights model.safetensors --output runs/x [--device cpu]

``key=value`` overrides use dots for nesting (``train.lr=2e-5``); the merged
configuration is written to ``OUTPUT/config.yaml``. ``megaloc-train --output
OUTPUT --resume`` continues a run with that saved configuration; options given
with ``--resume`` must agree with it, except the few that are safe to change
(``train.iterations`` to extend the run, workers, logging and saving intervals,
``val.every``, ``val.batch_size``, ``--device``).
"""

from __future__ import annotations

import argparse
import re
from collections.abc import Sequence
from pathlib import Path

from .common import add_common_args, nonempty, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-train",
        description="Fine-tune MegaLoc (last 4 blocks + SALAD + linear) with the multi-similarity "
        "loss, one sub-batch per dataset per iteration.",
    )
    p.add_argument("overrides", nargs="*", help="config overrides key=value (e.g. train.lr=2e-5)")
    p.add_argument(
        "--config",
        type=nonempty("--config", "a YAML file or a bundled name, or leave the option out"),
        help="YAML config: a file, or a bundled name (train, train_colmap)",
    )
    p.add_argument(
        "--output",
        required=True,
        type=nonempty("--output", "a run folder"),
        help="run folder (model.safetensors, state, config)",
    )
    p.add_argument(
        "--dataset",
        action="append",
        default=[],
        help="TYPE:DIR, e.g. folders:/data/places (repeatable; replaces the config's "
        "datasets). Types: folders, gsv_cities, sf_xl, msls, colmap, posed",
    )
    p.add_argument("--iterations", type=int, help="training iterations, at least 1")
    p.add_argument(
        "--places-per-batch", type=int, help="places per sub-batch, at least 2 (paper: 32)"
    )
    p.add_argument("--image-size", type=int, help="training image side, at least 126 (paper: 224)")
    p.add_argument("--lr", type=float, help="learning rate, above 0")
    p.add_argument("--device", help="auto (default), cpu or cuda")
    p.add_argument(
        "--val",
        type=nonempty("--val", "a validation set folder, or leave the option out"),
        help="validation set folder (query/, ref/, ground_truth.txt)",
    )
    p.add_argument(
        "--init",
        help="megaloc (default): fine-tune the MegaLoc checkpoint of --weights; dinov2: start as "
        "the paper does, from a DINOv2 ViT-B/14 backbone (--weights: dinov2_vitb14_pretrain.pth; "
        "without it, downloaded) with SALAD and the linear layer initialised anew",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the run in --output with its saved config.yaml (--output is enough; "
        "other options must agree with it, except --iterations to extend the run, --device, "
        "train.num_workers, train.log_every, train.save_every, val.every, val.batch_size)",
    )
    p.add_argument("--overwrite", action="store_true", help="replace an existing run in --output")
    add_common_args(p, weights=True)
    return p


def conf_from_args(args: argparse.Namespace) -> dict:
    """The user configuration: YAML file, then the quick options, then key=value overrides."""
    from ..config import load_config, merge_conf, parse_dotlist
    from ..train.datasets import parse_dataset_arg

    conf: dict = load_config(args.config) if args.config else {}
    quick: dict = {}
    if args.dataset:
        quick["datasets"] = [parse_dataset_arg(d) for d in args.dataset]
    train = {
        k: v
        for k, v in {
            "iterations": args.iterations,
            "places_per_batch": args.places_per_batch,
            "image_size": args.image_size,
            "lr": args.lr,
        }.items()
        if v is not None
    }
    if train:
        quick["train"] = train
    if args.device:
        quick["device"] = args.device
    if args.weights:
        quick["weights"] = args.weights
    if args.init:
        quick["init"] = args.init
    if args.val:
        quick["val"] = {"root": args.val}
    from ..train.loop import default_conf

    overrides = parse_dotlist(args.overrides)
    # fail early on unknown keys, naming where each came from
    if args.config:
        _check_keys(default_conf, conf, f"in {args.config}")
    _check_keys(default_conf, overrides, "(from the command line)")
    for layer in (quick, overrides):
        conf = _deep_update(conf, layer)
    merged = merge_conf(default_conf, conf)
    datasets = merged["datasets"]
    if not isinstance(datasets, list) or not all(isinstance(d, dict) for d in datasets):
        from ..config import ConfigError

        raise ConfigError(
            "datasets must be a list of {type: ..., root: ...} entries (datasets.N.key=value "
            "overrides only change entries that the config file already has)"
        )
    return conf


def _check_keys(default: dict, layer: dict, where: str) -> None:
    """Raise ConfigError for a key of ``layer`` that ``default`` lacks, as
    ``unknown option 'train.foo' <where>; known options here: ...``."""
    from ..config import ConfigError, merge_conf

    try:
        merge_conf(default, layer, where="conf")
    except ConfigError as err:
        message = re.sub(
            r"^unknown option 'conf\.([^']*)'",
            lambda m: f"unknown option '{m.group(1)}' {where}",
            str(err),
        )
        raise ConfigError(message) from None


def _deep_update(base, new):
    """``base`` updated with ``new``; ``{"0": {...}}`` updates list item 0 (``datasets.0.root``)."""
    if isinstance(base, list) and isinstance(new, dict) and all(str(k).isdigit() for k in new):
        out_list = list(base)
        for k, v in new.items():
            i = int(k)
            if i >= len(out_list):
                from ..config import ConfigError

                raise ConfigError(f"override index {i} is past the {len(out_list)} list items")
            out_list[i] = _deep_update(out_list[i], v)
        return out_list
    if not (isinstance(base, dict) and isinstance(new, dict)):
        return new
    out = dict(base)
    for k, v in new.items():
        out[k] = _deep_update(out[k], v) if k in out else v
    return out


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()

    def body(args: argparse.Namespace) -> int:
        from ..colmap.checks import writable_folder
        from ..train.loop import main as train_main

        writable_folder(Path(args.output), "--output")  # before datasets and weights are read
        out = train_main(
            conf_from_args(args), args.output, resume=args.resume, overwrite=args.overwrite
        )
        print(out / "model.safetensors")
        return 0

    return run(parser, body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
