"""megaloc-sfm's settings: the defaults and their checks (every value, before any work)."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pycolmap

from ..config import ConfigError
from . import features, matching, reconstruction
from .checks import boolean, groups, integer, pycolmap_check
from .options import (
    camera_mode,
    extraction_options,
    mapper_options,
    matching_options,
    reader_options,
    verification_options,
)
from .retrieval_stages import check_retrieval_conf

RETRIEVALS = ("megaloc", "exhaustive", "sequential", "file")
MAPPERS = ("incremental", "global")

default_conf: dict[str, Any] = {
    # megaloc | exhaustive | sequential (baselines without retrieval) | file (pairs_file)
    "retrieval": "megaloc",
    "pairs_file": None,  # retrieval file: a pairs file (megaloc-pairs, hloc, COLMAP) to match
    "num_pairs": 20,  # retrieved pairs per image (megaloc)
    "sequential_overlap": 10,  # neighbours in name order (sequential)
    "descriptors": {"preset": "megaloc", "conf": {}},  # megaloc_sfm.extract preset + overrides
    "pairs": {},  # overrides for megaloc_sfm.pairs' conf
    "features": features.default_conf,
    "matching": matching.default_conf,
    "mapping": reconstruction.default_conf,
    "min_registered": 2,
    "check_disk_space": True,  # refuse SIFT when the disk cannot hold the database's estimate
}


def pairs_name(conf: Mapping[str, Any]) -> str:
    return f"pairs-{conf['retrieval']}.txt"


def check_features(f: Mapping[str, Any], where: str = "features", sfm: bool = True) -> None:
    """SIFT settings: device, sizes, threads, camera model and every pycolmap option.

    ``sfm``: also the settings only the database stage uses (camera mode, reader).
    ``max_image_size`` may be null when ``sfm`` is False (localization: the reference's).
    """
    features.device(f["device"], f"{where}.device")
    size = f["max_image_size"]
    if not (size is None and not sfm):
        integer(size, f"{where}.max_image_size", -1, " (-1: full size)")
        if size == 0:
            raise ConfigError(f"option '{where}.max_image_size' must be -1 (full size) or >= 1")
    threads = integer(f["num_threads"], f"{where}.num_threads", -1, " (-1: all cores)")
    ext = extraction_options(
        1600 if size is None else size, threads, f["extraction"], f"{where}.extraction"
    )
    pycolmap_check(ext, f"{where}.extraction")
    if not sfm:
        return
    camera_mode(f["camera_mode"])
    model = f["camera_model"]
    known = [m for m in pycolmap.CameraModelId.__members__ if m != "INVALID"]
    if not isinstance(model, str) or model not in known:
        raise ConfigError(
            f"option '{where}.camera_model' must be one of {', '.join(known)}; got {model!r}"
        )
    reader = reader_options(model, f["reader"], f"{where}.reader")
    if str(f["camera_mode"]).lower() == "exif" and int(reader.existing_camera_id) != -1:
        raise ConfigError(
            f"option '{where}.reader.existing_camera_id' cannot be set with camera_mode exif, "
            "which gives the cameras by EXIF camera; leave it out, or use camera_mode single"
        )
    _camera_params(model, reader.camera_params, f"{where}.reader.camera_params")
    pycolmap_check(reader, f"{where}.reader (camera model {model})")


def _camera_params(model: str, params: str, key: str) -> None:
    """``"f,cx,cy,k"``-style intrinsics: numbers, as many as ``model`` takes (or none)."""
    if not str(params).strip():
        return
    info = pycolmap.Camera(model=model, width=1, height=1).params_info
    try:
        values = [float(v) for v in str(params).split(",")]
        cam = pycolmap.Camera(model=model, width=1, height=1, params=values)
        ok = cam.verify_params()
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(
            f"option '{key}' must list the {len(info.split(','))} parameters of {model} "
            f"({info}), comma-separated; got {params!r}"
        )


def check_conf(conf: Mapping[str, Any]) -> None:
    """Check names, types and every pycolmap override before any work (ConfigError naming it)."""
    groups(default_conf, conf)
    if conf["retrieval"] not in RETRIEVALS:
        raise ConfigError(
            f"option 'retrieval' must be one of {', '.join(RETRIEVALS)}; got {conf['retrieval']!r}"
        )
    _check_pairs_file(conf)
    owned = {
        "num": "set num_pairs (--num) instead",
        "unique": "its pairs are always unique (COLMAP matches a pair once)",
        "output": "the pairs file is named by the pipeline, in the outputs folder",
    }
    for key, why in owned.items():
        if isinstance(conf["pairs"], Mapping) and key in conf["pairs"]:
            raise ConfigError(f"option 'pairs.{key}' is megaloc-sfm's own: {why}")
    integer(conf["num_pairs"], "num_pairs", 1)
    integer(conf["sequential_overlap"], "sequential_overlap", 1)
    integer(conf["min_registered"], "min_registered", 0)
    boolean(conf["check_disk_space"], "check_disk_space")
    f, m, mp = conf["features"], conf["matching"], conf["mapping"]
    # descriptors and pairs are checked whatever the retrieval; devices only when they are used
    check_retrieval_conf(conf["descriptors"], conf["pairs"], devices=conf["retrieval"] == "megaloc")
    check_features(f)
    features.device(m["device"], "matching.device")
    threads = integer(m["num_threads"], "matching.num_threads", -1, " (-1: all cores)")
    pycolmap_check(matching_options(threads, m["matching"]), "matching.matching")
    ransac = verification_options(m["verification"]).ransac
    pycolmap_check(ransac, "matching.verification.ransac")
    if mp["mapper"] not in MAPPERS:
        raise ConfigError(
            f"option 'mapping.mapper' must be incremental or global; got {mp['mapper']!r}"
        )
    threads = integer(mp["num_threads"], "mapping.num_threads", -1, " (-1: all cores)")
    seed = integer(mp["seed"], "mapping.seed", -1, " (-1: random)")
    integer(mp["retries"], "mapping.retries", 0)
    for name in MAPPERS:  # both are checked for names and types, the one in use by pycolmap too
        opts = mapper_options(name, threads, mp[name], seed)
        if name == mp["mapper"]:
            pycolmap_check(opts, f"mapping.{name}")


def mapping_settings(mapping: Mapping[str, Any]) -> dict[str, Any]:
    """What the mapping stage's result depends on: the mapper in use and its options only."""
    name = mapping["mapper"]
    return {"mapper": name, "seed": mapping["seed"], name: mapping.get(name) or {}}


def _check_pairs_file(conf: Mapping[str, Any]) -> None:
    """``pairs_file`` goes with ``retrieval: file``, and names a file."""
    path = conf["pairs_file"]
    if conf["retrieval"] != "file":
        if path is not None:
            raise ConfigError(
                "option 'pairs_file' is read by retrieval file only (--pairs-file sets both); "
                f"retrieval is {conf['retrieval']!r}"
            )
        return
    if not isinstance(path, str) or not path.strip():
        raise ConfigError(
            "retrieval file needs option 'pairs_file': a pairs file of megaloc-pairs, hloc or "
            "COLMAP (name_a name_b per line); give it with --pairs-file PATH"
        )
    if not Path(path).is_file():
        raise ConfigError(f"option 'pairs_file': file not found: {path}")
