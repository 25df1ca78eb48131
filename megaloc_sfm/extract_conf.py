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
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from .config import ConfigError, merge_conf
from .devices import check_device_name
from .extract_env import PRECISIONS
from .extract_presets import _fast, _max, _square, confs, default_conf
from .io.pixels import read_image_reduced
from .models import MODELS
from .models.megaloc import IMAGENET_MEAN, IMAGENET_STD, PATCH

MIN_PATCHES = 65  # SALAD's minimum (the model raises ValueError below it)
MIN_SIDE = 9 * PATCH  # 126: the smallest square side (9x9 = 81 patches) and long side accepted


def get_conf(conf: str | Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A preset by name (any ``megaloc-<N>``/``megaloc-max<N>``, each with a ``-fast``
    variant), or a dict merged strictly."""
    if conf is None:
        return copy.deepcopy(default_conf)
    if isinstance(conf, str):
        if conf in confs:
            return copy.deepcopy(confs[conf])
        m = re.fullmatch(r"megaloc-(max)?(\d+)(-fast)?", conf)
        if not m:
            raise ConfigError(
                f"unknown preset '{conf}'; known: {', '.join(confs)} (or megaloc-<N>, "
                "megaloc-max<N>, each also with -fast)"
            )
        out = _max(int(m.group(2))) if m.group(1) else _square(int(m.group(2)))
        if m.group(3):
            out = _fast(out)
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
    if p["jpeg_draft"] and (p["interpolation"] not in DRAFT_INTERPOLATIONS or not p["antialias"]):
        raise ConfigError(
            "preprocessing.jpeg_draft needs an antialiased resize (interpolation "
            f"{' or '.join(DRAFT_INTERPOLATIONS)}, antialias true), not interpolation "
            f"{p['interpolation']!r} with antialias {str(p['antialias']).lower()}: the smaller "
            "decode would change the input far more; set preprocessing.jpeg_draft=false"
        )
    if p["resize_uint8"] and p["interpolation"] not in UINT8_INTERPOLATIONS:
        raise ConfigError(
            f"preprocessing.resize_uint8 works with interpolation "
            f"{' or '.join(UINT8_INTERPOLATIONS)}, not {p['interpolation']!r}; set "
            "preprocessing.resize_uint8=false for it"
        )
    if conf["precision"] not in PRECISIONS:
        raise ConfigError(
            f"precision must be one of {', '.join(PRECISIONS)}, not {conf['precision']!r}"
        )


#: interpolation modes of ``torch.nn.functional.interpolate`` that the resizing accepts
INTERPOLATIONS = ("bilinear", "bicubic", "area", "nearest")
#: the one that ``preprocessing.resize_uint8`` runs on 8-bit pixels (within 1/255 of the
#: float resize; bicubic's overshoot, clamped to 8 bits, moves pixels by up to 14/255)
UINT8_INTERPOLATIONS = ("bilinear",)
#: those that ``preprocessing.jpeg_draft`` works with (antialiased: a JPEG decoded at 1/k
#: scale is then resampled as the whole file would be)
DRAFT_INTERPOLATIONS = ("bilinear", "bicubic")
#: the integer settings and their smallest value
_INTEGERS = {"batch_size": 1, "num_workers": 0, "fold_every": 1}
#: the flags, ``group.key`` for those of a group
_BOOLEANS = (
    "as_half",
    "preprocessing.resize_force",
    "preprocessing.antialias",
    "preprocessing.exif_orientation",
    "preprocessing.resize_uint8",
    "preprocessing.jpeg_draft",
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


def preprocess(
    image: np.ndarray,
    conf: Mapping[str, Any],
    full_hw: tuple[int, int] | None = None,
    orientation: int = 1,
) -> torch.Tensor:
    """``uint8 [H, W, 3]`` RGB -> normalised float ``[3, H', W']`` (see :func:`target_size`).

    ``conf`` is the stage conf or its ``preprocessing`` part. ``full_hw`` and
    ``orientation``: for an image that :func:`load_image` decoded at 1/k scale, as stored
    in the file, the upright ``(H, W)`` of the file and the EXIF orientation to turn it by
    (after resizing). The input gets the size of the whole file, each of its pixels
    sampled where the whole file's would be (the decoded image spans ``H / k`` rows, its
    last one only partly). With ``resize_uint8`` the resize runs on the 8-bit pixels
    (torch's uint8 kernels, rounded to 8 bits: within 1/255 of the float resize, several
    times faster for large images).
    """
    prep = conf.get("preprocessing", conf)
    h, w = image.shape[:2]
    full = full_hw or (h, w)
    size = target_size(full[0], full[1], prep)  # upright
    if orientation in (5, 6, 7, 8):  # sizes as stored: the turn swaps them
        size, full = (size[1], size[0]), (full[1], full[0])
    scale = None
    if full != (h, w):
        k = 2 ** round(math.log2(max(full[0] / h, full[1] / w)))  # Pillow's 2, 4 or 8
        scale = (size[0] * k / full[0], size[1] * k / full[1])
        # one more row and column (copies of the last), so that the sampled size, the floor
        # of (h + 1) * scale, is never under the input size (h * scale may round under it)
        image = np.pad(image, ((0, 1), (0, 1), (0, 0)), mode="edge")
    pixels = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)
    if size != (h, w) and prep.get("resize_uint8", False):
        x = _resize(pixels, size, prep, scale).float().div_(255.0)
    else:
        x = pixels.float().div_(255.0)
        if size != (h, w) or scale is not None:
            x = _resize(x, size, prep, scale)
    mean = torch.tensor(IMAGENET_MEAN).view(3, 1, 1)
    std = torch.tensor(IMAGENET_STD).view(3, 1, 1)
    return turn((x - mean) / std, orientation)


def turn(x: torch.Tensor, orientation: int) -> torch.Tensor:
    """``[..., H, W]`` as stored -> upright, for an EXIF orientation 1 to 8 (as Pillow's
    ``exif_transpose`` turns an image: 6 is a quarter turn clockwise)."""
    if orientation in (5, 6, 7, 8):
        x = x.transpose(-1, -2)
        orientation -= 4  # then 6 flips left-right, 7 both ways, 8 top-bottom
    if orientation in (2, 3):
        x = x.flip(-1)
    if orientation in (3, 4):
        x = x.flip(-2)
    return x.contiguous()


def _resize(
    x: torch.Tensor,
    size: tuple[int, int],
    prep: Mapping[str, Any],
    scale: tuple[float, float] | None = None,
) -> torch.Tensor:
    """``[3, H, W]`` (uint8 or float) -> ``[3, *size]`` of the same dtype; ``scale``: the
    output/input factors to sample with instead of ``size / (H, W)`` (the output is cut
    to ``size``)."""
    mode = prep["interpolation"]
    kwargs: dict[str, Any] = {"mode": mode}
    if mode in ("bilinear", "bicubic"):
        kwargs.update(align_corners=False, antialias=bool(prep["antialias"]))
    if scale is None:
        return F.interpolate(x[None], size=size, **kwargs)[0]
    out = F.interpolate(x[None], scale_factor=scale, recompute_scale_factor=False, **kwargs)[0]
    if out.shape[-2] < size[0] or out.shape[-1] < size[1]:  # not with preprocess's padding
        raise RuntimeError(f"resampling {tuple(x.shape)} by {scale} gave less than {size}")
    return out[:, : size[0], : size[1]]


def load_image(path: str | Path, conf: Mapping[str, Any]) -> tuple[torch.Tensor, tuple[int, int]]:
    """Read and preprocess one image file: ``(float [3, H', W'], (W, H) of the file)``.

    With ``jpeg_draft`` a JPEG is decoded at the smallest DCT scale that keeps it at least
    twice the network input (:func:`megaloc_sfm.io.pixels.read_image_reduced`); the input
    size is the one of the whole file either way. Raises ImageReadError naming the file.
    """
    prep = conf.get("preprocessing", conf)
    orient = prep["exif_orientation"]

    def wanted(h: int, w: int) -> tuple[int, int]:
        return target_size(h, w, prep)

    image, (w, h), orientation = read_image_reduced(
        path, exif_orientation=orient, min_hw=wanted if prep.get("jpeg_draft") else None
    )
    return preprocess(image, prep, (h, w), orientation), (w, h)
