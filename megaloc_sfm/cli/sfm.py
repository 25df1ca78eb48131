"""megaloc-sfm: a pycolmap reconstruction from MegaLoc-retrieved pairs."""

from __future__ import annotations

import argparse
import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .common import add_common_args, add_set_arg, nonempty, run


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="megaloc-sfm",
        description="Structure from motion with pycolmap on image pairs found by MegaLoc. "
        "Stages (descriptors, pairs, SIFT, matching, mapping) are skipped when their outputs "
        "exist and their inputs are unchanged.",
    )
    p.add_argument(
        "--images",
        type=nonempty("--images", "a folder", Path),
        required=True,
        help="image folder (searched recursively)",
    )
    p.add_argument(
        "--outputs",
        type=nonempty("--outputs", "a folder", Path),
        required=True,
        help="output folder",
    )
    p.add_argument(
        "--config",
        type=nonempty("--config", "a YAML file or a bundled name, or leave the option out", Path),
        default=None,
        help="YAML config: a file, or a bundled name (sfm, sfm_global, sfm_exhaustive, "
        "sfm_sequential)",
    )
    p.add_argument(
        "--image-list",
        type=nonempty("--image-list", "a text file of image names, or leave the option out", Path),
        default=None,
        help="only these images (one per line)",
    )
    p.add_argument("--num", type=int, default=None, help="retrieved pairs per image (default 20)")
    p.add_argument(
        "--retrieval", choices=["megaloc", "exhaustive", "sequential", "file"], default=None
    )
    p.add_argument(
        "--pairs-file",
        type=nonempty("--pairs-file", "a pairs file, or leave the option out", Path),
        default=None,
        help="match the pairs of this file (megaloc-pairs, hloc or COLMAP: name_a name_b per "
        "line, names relative to --images) instead of retrieving them; sets --retrieval file",
    )
    p.add_argument("--max-image-size", type=int, default=None, help="SIFT long side, px")
    p.add_argument(
        "--camera-mode",
        choices=["auto", "single", "per_folder", "per_image", "exif"],
        default=None,
        help="single: one shared camera; per_folder; per_image; exif: one camera per EXIF "
        "camera, focal length and size (for photos of one camera, walks above all); auto: "
        "pycolmap's default (one camera per image, as per_image)",
    )
    p.add_argument("--mapper", choices=["incremental", "global"], default=None)
    p.add_argument("--min-registered", type=int, default=None, help="fail below this many images")
    p.add_argument("--threads", type=int, default=None, help="pycolmap threads (-1: all cores)")
    add_set_arg(p, "mapping.incremental.mapper.init_min_num_inliers=50")
    p.add_argument("--overwrite", action="store_true", help="replace files no run recorded")
    add_common_args(p, weights=True)
    return p


def merge_user_conf(
    conf: Mapping[str, Any], override: Mapping[str, Any] | None, source: str
) -> dict[str, Any]:
    """``merge_conf`` whose errors name the user's key and where it came from.

    ``source`` is e.g. ``"(from --set)"`` or ``"in configs/my.yaml"``: an unknown
    key reads "unknown option 'features.foo' (from --set); known options here: ...".
    """
    from ..config import ConfigError, merge_conf

    out = merge_conf(conf, {}, "")
    for key, value in (override or {}).items():
        if key not in out:
            known = ", ".join(sorted(map(str, out)))
            raise ConfigError(f"unknown option '{key}' {source}; known options here: {known}")
        try:
            out.update(merge_conf({key: out[key]}, {key: value}, "").items())
        except ConfigError as err:
            msg = str(err).replace("unknown option '.", "unknown option '", 1)
            if "'; known" in msg:
                msg = msg.replace("'; known", f"' {source}; known", 1)
            else:
                msg = f"{msg} ({source})"
            raise ConfigError(msg) from None
    return out


def user_conf(
    default: Mapping[str, Any], config: Path | None, dotlist: Sequence[str]
) -> dict[str, Any]:
    """``default`` with the YAML file ``config``, then the ``--set`` items, on top.

    Each source is checked against ``default`` on its own (errors name the
    source); then they are combined, so that both may fill the same open slot
    (e.g. pycolmap options under ``matching.verification``).
    """
    from ..config import deep_update, load_config, parse_dotlist

    from_file = load_config(config) if config else {}
    from_set = parse_dotlist(list(dotlist))
    schema = _schema(default)
    _check_source(schema, from_file, f"in {config}")
    _check_source(schema, from_set, "(from --set)")
    return merge_user_conf(default, deep_update(from_file, from_set), "")


def _schema(default: Mapping[str, Any]) -> dict[str, Any]:
    """``default`` with the open slots that have known keys filled in, for checking only.

    ``pairs`` takes megaloc_sfm.pairs' keys and ``descriptors.conf`` megaloc_sfm.extract's,
    so that a misspelled one is reported with its source like any other key.
    """
    from ..config import merge_conf
    from ..extract_conf import default_conf as extract_default
    from ..pairs import default_conf as pairs_default

    out = merge_conf(default, {}, "")
    if out.get("pairs") == {}:
        out["pairs"] = merge_conf(pairs_default, {}, "")
    if isinstance(out.get("descriptors"), dict) and out["descriptors"].get("conf") == {}:
        out["descriptors"]["conf"] = merge_conf(extract_default, {}, "")
    return out


def _check_source(schema: Mapping[str, Any], override: Mapping[str, Any], source: str) -> None:
    """Unknown keys, and values given for a group of options, named with their ``source``."""
    from ..colmap.checks import groups
    from ..config import ConfigError

    merged = merge_user_conf(schema, override, source)
    try:
        groups(schema, merged)
    except ConfigError as err:
        raise ConfigError(f"{err} {source}") from None


def conf_from_args(args: argparse.Namespace) -> dict[str, Any]:
    """The config file, then --set, then the dedicated options (strictly merged later)."""
    from ..colmap.sfm import default_conf

    conf = user_conf(default_conf, args.config, args.set)
    flags: dict[str, Any] = {
        "num_pairs": args.num,
        "retrieval": args.retrieval,
        "min_registered": args.min_registered,
    }
    if args.pairs_file is not None:
        flags["pairs_file"] = str(args.pairs_file.absolute())
        flags["retrieval"] = flags["retrieval"] or "file"
    for key, value in flags.items():
        if value is not None:
            conf[key] = value
    if args.max_image_size is not None:
        conf["features"]["max_image_size"] = args.max_image_size
    if args.camera_mode is not None:
        conf["features"]["camera_mode"] = args.camera_mode
    if args.mapper is not None:
        conf["mapping"]["mapper"] = args.mapper
    if args.threads is not None:
        for key in ("features", "matching", "mapping"):
            conf[key]["num_threads"] = args.threads
    return conf


def _body(args: argparse.Namespace) -> int:
    from ..colmap import sfm
    from ..colmap.reconstruction import MappingError

    conf = conf_from_args(args)
    summary_path = args.outputs / sfm.SUMMARY_NAME
    try:
        model = sfm.main(
            conf,
            args.images,
            args.outputs,
            image_list=args.image_list,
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
        f"model: {model} ({s['registered']}/{s['images']} images, {s['points']} points, "
        f"mean reprojection error {s['mean_reprojection_error']:.2f} px, "
        f"{s['pairs']['listed']} pairs of {s['pairs']['exhaustive']} exhaustive)"
    )
    if s.get("plot"):
        print(f"plot: {args.outputs / s['plot']}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    return run(build_parser(), _body, argv)


if __name__ == "__main__":
    raise SystemExit(main())
