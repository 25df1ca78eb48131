"""Extraction settings: presets, their checks, and the image preprocessing.

Presets (hloc style, each carrying its output name) are described in
:mod:`megaloc_sfm.extract`; :func:`preprocess` turns a decoded image into the
network input.
"""

from __future__ import annotations

import copy
import math
import re
from collections.abc import Mapping
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .config import ConfigError, merge_conf
from .devices import check_device_name
from .extract_env import PRECISIONS
from .extract_presets import _max, _square, confs, default_conf
from .models import MODELS
from .models.megaloc import IMAGENET_MEAN, IMAGENET_STD, PATCH

MIN_PATCHES = 65  # SALAD's minimum (the model raises ValueError below it)
MIN_SIDE = 9 * PATCH  # 126: the smallest square side (9x9 = 81 patches) and long side accepted


def get_conf(conf: str | Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A preset by name (any ``megaloc-<N>``/``megaloc-max<N>``), or a dict merged strictly."""
    if conf is None:
        return copy.deepcopy(default_conf)
    if isinstance(conf, str):
        if conf in confs:
            return copy.deepcopy(confs[conf])
        m = re.fullmatch(r"megaloc-(max)?(\d+)", conf)
        if not m:
            raise ConfigError(
                f"unknown preset '{conf}'; known: {', '.join(confs)} (or megaloc-<N>, "
                "megaloc-max<N>)"
            )
        out = _max(int(m.group(2))) if m.group(1) else _square(int(m.group(2)))
    else:
        out = merge_conf(default_conf, conf)
    validate(out)
    return out


def validate(conf: Mapping[str, Any]) -> None:
    """Raise ConfigError on values the stage cannot use; each message names the key."""
    _check_types(conf)
    p = conf["preprocessing"]
    if p["resize"] is not None and p["resize_max"] is not None:
        raise ConfigError("set either preprocessing.resize or preprocessing.resize_max, not both")
    # resize_max only shrinks: the network input of a square image has at most
    # (resize_max / 14)^2 patches, so both settings need a side of at least 126.
    where = {
        "resize": "the side of the square preset megaloc-{v}",
        "resize_max": "--resize-max {v}, the long side of the preset megaloc-max{v}",
    }
    for key in ("resize", "resize_max"):
        v = p[key]
        if v is None:
            continue
        if isinstance(v, bool) or not isinstance(v, int) or v < MIN_SIDE:
            raise ConfigError(
                f"preprocessing.{key}={v!r} ({where[key].format(v=v)}) is not usable: MegaLoc "
                f"needs an integer of at least {MIN_SIDE} (9 patches of {PATCH} pixels)"
            )
    check_device_name(conf.get("device", "auto"))
    if p["interpolation"] not in INTERPOLATIONS:
        raise ConfigError(
            f"preprocessing.interpolation {p['interpolation']!r} is not supported; use one of "
            f"{', '.join(INTERPOLATIONS)}"
        )
    if conf["precision"] not in PRECISIONS:
        raise ConfigError(
            f"precision must be one of {', '.join(PRECISIONS)}, not {conf['precision']!r}"
        )


#: interpolation modes of ``torch.nn.functional.interpolate`` that the resizing accepts
INTERPOLATIONS = ("bilinear", "bicubic", "area", "nearest")
#: the integer settings and their smallest value
_INTEGERS = {"batch_size": 1, "num_workers": 0, "fold_every": 1}
#: the flags, ``group.key`` for those of a group
_BOOLEANS = (
    "as_half",
    "preprocessing.resize_force",
    "preprocessing.antialias",
    "preprocessing.exif_orientation",
)


def _check_types(conf: Mapping[str, Any]) -> None:
    """Groups are mappings, the model is registered, flags are bools and counts are ints."""
    for group in ("model", "preprocessing"):
        if not isinstance(conf[group], Mapping):
            key, value = next(iter(default_conf[group].items()))
            raise ConfigError(
                f"{group} must be a mapping of {', '.join(default_conf[group])} (e.g. "
                f"{group}.{key}={value}), not {conf[group]!r}"
            )
    if not isinstance(conf["output"], str) or not conf["output"].strip():
        raise ConfigError(f"output must be a file name (without .h5), not {conf['output']!r}")
    name = conf["model"]["name"]
    if not isinstance(name, str) or name not in MODELS:
        raise ConfigError(
            f"model.name {name!r} is not a model of megaloc_sfm; known: {', '.join(MODELS)}"
        )
    for key in _BOOLEANS:
        group, _, leaf = key.rpartition(".")
        value = (conf[group] if group else conf)[leaf]
        if not isinstance(value, bool):
            raise ConfigError(f"{key} must be true or false, not {value!r}")
    for key, low in _INTEGERS.items():
        value = conf[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ConfigError(f"{key} must be an integer >= {low}, not {value!r}")


def target_size(height: int, width: int, prep: Mapping[str, Any]) -> tuple[int, int]:
    """The network input size ``(H, W)`` for an image of ``height x width``.

    Both sides are multiples of 14 with at least 65 patches in all: an elongated
    image brought down to ``resize_max`` gets a wider short side (the long side
    stays the one asked for); a small image is enlarged with its aspect ratio kept
    (a portrait image stays portrait).
    """
    if prep["resize"] is not None:
        side = max(1, round(prep["resize"] / PATCH)) * PATCH
        return side, side
    scale = 1.0
    if prep["resize_max"] is not None:
        scale = prep["resize_max"] / max(height, width)
        if scale > 1.0 and not prep["resize_force"]:
            scale = 1.0
    hs, ws = height * scale / PATCH, width * scale / PATCH  # sides in patches
    ph, pw = max(1, round(hs)), max(1, round(ws))
    downscaled = prep["resize_max"] is not None and (scale < 1.0 or prep["resize_force"])
    if ph * pw < MIN_PATCHES and downscaled:
        # an elongated image whose long side is the one asked for: grow the short side only
        if ph <= pw:
            ph = min(pw, math.ceil(MIN_PATCHES / pw))
        else:
            pw = min(ph, math.ceil(MIN_PATCHES / ph))
    if ph * pw < MIN_PATCHES:
        # a very small image: enlarge both sides by one factor, so the aspect ratio and
        # the orientation are kept (ceil of each side: the product reaches the minimum)
        grow = math.sqrt(MIN_PATCHES / (hs * ws))
        ph, pw = max(1, math.ceil(hs * grow)), max(1, math.ceil(ws * grow))
    return ph * PATCH, pw * PATCH


def preprocess(image: np.ndarray, conf: Mapping[str, Any]) -> torch.Tensor:
    """``uint8 [H, W, 3]`` RGB -> normalised float ``[3, H', W']`` (see :func:`target_size`).

    ``conf`` is the stage conf or its ``preprocessing`` part.
    """
    prep = conf.get("preprocessing", conf)
    x = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1).float().div_(255.0)
    size = target_size(image.shape[0], image.shape[1], prep)
    if size != tuple(x.shape[-2:]):
        mode = prep["interpolation"]
        kwargs: dict[str, Any] = {"mode": mode}
        if mode in ("bilinear", "bicubic"):
            kwargs.update(align_corners=False, antialias=bool(prep["antialias"]))
        x = F.interpolate(x[None], size=size, **kwargs)[0]
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return (x - mean) / std
