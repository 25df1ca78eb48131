"""Training datasets. Each module has ``default_conf`` and ``build(conf) -> list[TrainSource]``.

A dataset entry of the training config names its ``type`` (a module here)
plus that module's options, e.g. ``{type: folders, root: /data/places}``.
Most datasets give one source (one sub-batch per iteration); ``sf_xl``
gives two (frontal and lateral).
"""

from __future__ import annotations

import importlib
from typing import Any

from ...config import merge_conf
from .base import DatasetError, ImageRef, TrainSource

TYPES = ("folders", "gsv_cities", "sf_xl", "msls", "colmap", "posed")


def build_sources(spec: dict[str, Any], where: str = "dataset") -> list[TrainSource]:
    """Build the source(s) of one dataset entry ``{type: ..., <options>}``."""
    spec = dict(spec)
    kind = spec.pop("type", None)
    if kind not in TYPES:
        raise DatasetError(f"{where}.type must be one of {', '.join(TYPES)}, got {kind!r}")
    module = importlib.import_module(f"{__name__}.{kind}")
    conf = merge_conf(module.default_conf, spec, where)
    if conf.get("root") is None:
        raise DatasetError(f"{where}: the {kind} dataset needs a 'root' folder")
    return module.build(conf)


def parse_dataset_arg(text: str) -> dict[str, Any]:
    """``"folders:DIR"`` (quick CLI form) -> ``{"type": "folders", "root": "DIR"}``."""
    kind, sep, root = text.partition(":")
    if not sep or not root:
        raise DatasetError(
            f"--dataset must look like TYPE:DIR (e.g. folders:/data/places), got {text!r}"
        )
    return {"type": kind, "root": root}


__all__ = ["TYPES", "DatasetError", "ImageRef", "TrainSource", "build_sources", "parse_dataset_arg"]
