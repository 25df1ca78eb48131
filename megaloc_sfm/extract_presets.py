"""The extraction presets and default settings (torch-free: the CLI's ``--help`` reads them).

:mod:`megaloc_sfm.extract_conf` checks and uses them; :mod:`megaloc_sfm.extract`
re-exports them.
"""

from __future__ import annotations

import copy
from typing import Any

from .config import merge_conf

PRECISIONS: tuple[str, ...] = ("fp32", "bf16", "fp16")
"""The extraction precisions: fp32, or autocast in bf16 / fp16."""

default_conf: dict[str, Any] = {
    "output": "global-feats-megaloc",
    "model": {"name": "megaloc"},
    "preprocessing": {
        "resize": 322,  # square side; None to keep the aspect ratio
        "resize_max": None,  # long side (hloc's resize_max), with resize None
        "resize_force": False,  # also enlarge images smaller than resize_max
        "interpolation": "bilinear",
        "antialias": True,
        "exif_orientation": True,
    },
    "batch_size": 8,
    "num_workers": 2,
    "device": "auto",
    "precision": "fp32",
    "as_half": False,
    "fold_every": 2048,
}


def _square(n: int) -> dict[str, Any]:
    return merge_conf(
        default_conf, {"output": f"global-feats-megaloc-{n}", "preprocessing": {"resize": n}}
    )


def _max(n: int) -> dict[str, Any]:
    return merge_conf(
        default_conf,
        {
            "output": f"global-feats-megaloc-max{n}",
            "preprocessing": {"resize": None, "resize_max": n},
        },
    )


confs: dict[str, dict[str, Any]] = {
    "megaloc": copy.deepcopy(default_conf),
    "megaloc-224": _square(224),
    "megaloc-168": _square(168),
    "megaloc-max224": _max(224),
    "megaloc-max322": _max(322),
    "megaloc-max512": _max(512),
    "megaloc-max1024": _max(1024),
}


__all__ = ["PRECISIONS", "confs", "default_conf"]
