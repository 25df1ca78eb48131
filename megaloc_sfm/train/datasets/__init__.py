"""Training datasets. Each module has ``default_conf`` and ``build(conf) -> list[TrainSource]``.

A dataset entry of the training config names its ``type`` (a module here)
plus that module's options, e.g. ``{type: folders, root: /data/places}``.
Most datasets give one source (one sub-batch per iteration); ``sf_xl``
gives two (frontal and lateral).
"""

from __future__ import annotations

import importlib
from collections.abc import Mapping
from types import ModuleType
from typing import Any

from ...config import merge_conf
from .base import DatasetError, ImageRef, TrainSource, need_path

TYPES = ("folders", "gsv_cities", "sf_xl", "msls", "colmap", "posed")


def dataset_conf(spec: dict[str, Any], where: str = "dataset") -> tuple[ModuleType, dict]:
    """The module of one dataset entry ``{type: ..., <options>}`` and its checked options.

    Raises a one-line error naming ``where.key`` for an unknown type or option, a missing
    or empty ``root`` and an unusable value (each module's ``check_conf``); reads no file.
    """
    if not isinstance(spec, Mapping):
        raise DatasetError(f"{where} must be a mapping {{type: ..., root: ...}}, got {spec!r}")
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind not in TYPES:
        raise DatasetError(f"{where}.type must be one of {', '.join(TYPES)}, got {kind!r}")
    module = importlib.import_module(f"{__name__}.{kind}")
    conf = merge_conf(module.default_conf, spec, where)
    if conf.get("root") is None:
        raise DatasetError(f"{where}: the {kind} dataset needs a 'root' folder")
    need_path(conf, "root", where, f"the {kind} dataset's folder", optional=False)
    module.check_conf(conf, where)
    return module, conf


def build_sources(spec: dict[str, Any], where: str = "dataset") -> list[TrainSource]:
    """Build the source(s) of one dataset entry ``{type: ..., <options>}``."""
    module, conf = dataset_conf(spec, where)
    return module.build(conf)


def parse_dataset_arg(text: str) -> dict[str, Any]:
    """``"folders:DIR"`` (quick CLI form) -> ``{"type": "folders", "root": "DIR"}``."""
    kind, sep, root = text.partition(":")
    if not sep or not root:
        raise DatasetError(
            f"--dataset must look like TYPE:DIR (e.g. folders:/data/places), got {text!r}"
        )
    return {"type": kind, "root": root}


__all__ = [
    "TYPES",
    "DatasetError",
    "ImageRef",
    "TrainSource",
    "build_sources",
    "dataset_conf",
    "parse_dataset_arg",
]
