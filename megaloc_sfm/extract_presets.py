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
        "resize_uint8": False,  # resize the 8-bit pixels (rounded to 8 bits): the -fast presets
        "jpeg_draft": False,  # decode a JPEG at 1/2-1/8 scale, >= 2x the input: the -fast presets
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


#: what a ``-fast`` preset changes: the resize works on the 8-bit pixels and a large JPEG is
#: decoded at 1/2, 1/4 or 1/8 scale while at least twice the network input (README, "Faster
#: preprocessing", gives the measured speed and the differences from the exact path)
FAST = {"resize_uint8": True, "jpeg_draft": True}


def _fast(conf: dict[str, Any]) -> dict[str, Any]:
    return merge_conf(conf, {"output": conf["output"] + "-fast", "preprocessing": FAST})


confs: dict[str, dict[str, Any]] = {
    "megaloc": copy.deepcopy(default_conf),
    "megaloc-224": _square(224),
    "megaloc-168": _square(168),
    "megaloc-max224": _max(224),
    "megaloc-max322": _max(322),
    "megaloc-max512": _max(512),
    "megaloc-max1024": _max(1024),
    "megaloc-fast": _fast(default_conf),
}

#: preprocessing keys added after the first descriptor files were written, at the value those
#: files were made with: a record leaves a key out at that value (:func:`recorded`), so that
#: older files and caches still match the runs that use the same preprocessing
LATER_KEYS: dict[str, Any] = {"resize_uint8": False, "jpeg_draft": False}


def recorded(prep: dict[str, Any]) -> dict[str, Any]:
    """``prep`` as descriptor files and caches record it (see :data:`LATER_KEYS`)."""
    return {k: v for k, v in prep.items() if k not in LATER_KEYS or v != LATER_KEYS[k]}


__all__ = ["FAST", "LATER_KEYS", "PRECISIONS", "confs", "default_conf", "recorded"]
