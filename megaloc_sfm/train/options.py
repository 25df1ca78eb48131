"""The training configuration: defaults, number coercion, and every check made before any work.

:func:`normalise` turns a user configuration into the run's configuration
(merged on :data:`default_conf`, numbers coerced, every value checked), so a
bad setting fails with one line naming the option before a file is written
or a model is loaded.
"""

from __future__ import annotations

import contextlib
import logging
import math
from pathlib import Path
from typing import Any

from ..config import ConfigError, merge_conf
from ..models.dinov2 import PATCH, round_to_patch
from .init_weights import INITS
from .validate import RECALL_NS
from .validate import default_conf as val_default

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "seed": 0,
    "device": "auto",  # auto | cpu | cuda
    # megaloc: fine-tune a MegaLoc checkpoint (weights; None: $MEGALOC_WEIGHTS or the hub);
    # dinov2: the paper's start, a DINOv2 ViT-B/14 backbone (weights: its .pth; None: download)
    # with SALAD and the linear layer initialised anew
    "init": "megaloc",
    "weights": None,
    "datasets": [],  # list of {type: ..., root: ..., <options>}
    "train": {
        "iterations": 40000,
        "places_per_batch": 32,
        "images_per_place": 4,
        "image_size": 224,
        "trainable_blocks": 4,
        "dropout": 0.3,  # SALAD's dropout in training, as in the reference SALAD / MegaLoc code
        "lr": 1e-5,
        "weight_decay": 1e-4,
        "warmup": 500,  # capped at a tenth of the iterations when not shorter than them
        "schedule": "cosine",  # cosine | linear | constant (after warm-up)
        "min_lr_ratio": 0.1,
        "grad_clip": None,  # max global gradient norm, None: no clipping
        "precision": "bf16",  # bf16 autocast on GPU; fp32 on CPU always
        "num_workers": None,  # None: one per available CPU, at most 4
        "log_every": 10,
        "save_every": 1000,
    },
    "loss": {"alpha": 1.0, "beta": 50.0, "base": 0.0, "epsilon": 0.1},
    "augment": {"enabled": True, "ops": 3, "magnitude": 9.0},
    "val": dict(val_default),
}

SCHEDULES = ("cosine", "linear", "constant")
PRECISIONS = ("bf16", "fp32")
BLOCKS = 12  # transformer blocks of MegaLoc's DINOv2 ViT-B/14
MIN_PATCHES = 65  # SALAD's optimal transport needs more patches than its 64 clusters
WARMUP_CAP = 10  # a warm-up not shorter than the run is cut to iterations // WARMUP_CAP

# the command-line form of the options that have one, for the messages
FLAGS = {
    "train.iterations": "--iterations",
    "train.places_per_batch": "--places-per-batch",
    "train.image_size": "--image-size",
    "train.lr": "--lr",
    "device": "--device",
    "weights": "--weights",
    "val.root": "--val",
    "init": "--init",
}


def named(key: str) -> str:
    """``--iterations / train.iterations`` for options with a flag, else ``train.warmup``."""
    return f"{FLAGS[key]} / {key}" if key in FLAGS else key


def coerce_numbers(conf: Any, default: Any, where: str = "conf") -> Any:
    """Turn strings such as ``"1e-4"`` (YAML reads them as text) into floats where the default is
    a number; raise ConfigError when that fails."""
    if isinstance(conf, dict) and isinstance(default, dict):
        return {k: coerce_numbers(v, default.get(k), f"{where}.{k}") for k, v in conf.items()}
    if isinstance(default, float) and isinstance(conf, str | int) and not isinstance(conf, bool):
        try:
            return float(conf)
        except ValueError as err:
            raise ConfigError(f"{where} must be a number, got {conf!r}") from err
    if isinstance(default, int) and not isinstance(default, bool) and isinstance(conf, str):
        try:
            return int(conf)
        except ValueError as err:
            raise ConfigError(f"{where} must be an integer, got {conf!r}") from err
    return conf


def check_batch_shape(tc: dict[str, Any]) -> None:
    """Refuse sub-batch shapes that leave the multi-similarity loss nothing to learn from:
    fewer than 2 places has no negatives, fewer than 2 images per place no positives."""
    for key, what in (
        ("places_per_batch", "the negatives come from the other places"),
        ("images_per_place", "the positives come from the other images of a place"),
    ):
        value = tc[key]
        if not _is_int(value) or value < 2:
            raise ConfigError(
                f"{named('train.' + key)} must be an integer of at least 2, got {value!r}: "
                f"{what} of a sub-batch, so with fewer the loss is 0 and nothing is trained"
            )
    workers = tc["num_workers"]
    if workers is not None and (not _is_int(workers) or workers < 0):
        raise ConfigError(
            f"train.num_workers must be an integer >= 0 or null (one per CPU), got {workers!r}"
        )


def _is_int(value: Any) -> bool:
    return isinstance(value, int) and not isinstance(value, bool)


def _is_number(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)


def _need_int(conf: dict[str, Any], key: str, low: int, high: int | None = None) -> None:
    value = _get(conf, key)
    if _is_int(value) and value >= low and (high is None or value <= high):
        return
    span = f"from {low} to {high}" if high is not None else f"of at least {low}"
    raise ConfigError(f"{named(key)} must be an integer {span}, got {value!r}")


def _need_number(conf: dict[str, Any], key: str, what: str, ok) -> None:
    value = _get(conf, key)
    if not (_is_number(value) and ok(value)):
        raise ConfigError(f"{named(key)} must be {what}, got {value!r}")


def _need_choice(conf: dict[str, Any], key: str, choices: tuple[str, ...]) -> None:
    value = _get(conf, key)
    if value not in choices:
        raise ConfigError(f"{named(key)} must be one of {', '.join(choices)}, got {value!r}")


def _get(conf: dict[str, Any], key: str) -> Any:
    node: Any = conf
    for part in key.split("."):
        node = node[part]
    return node


def check_image_size(conf: dict[str, Any], key: str) -> None:
    """Images of ``size x size`` must give MegaLoc at least 65 patches of 14 px (126 px)."""
    size = _get(conf, key)
    side = round_to_patch(size) // PATCH if _is_int(size) and size > 0 else 0
    if side * side < MIN_PATCHES:
        low = math.ceil(math.sqrt(MIN_PATCHES)) * PATCH
        raise ConfigError(
            f"{named(key)} must be an integer of at least {low} (MegaLoc needs {MIN_PATCHES} "
            f"patches of {PATCH}x{PATCH} pixels), got {size!r}; the paper trains at 224"
        )
    if size % PATCH:
        logger.warning(
            "%s %d is not a multiple of %d: MegaLoc resizes the images again to %d",
            key,
            size,
            PATCH,
            round_to_patch(size),
        )


def check_conf(conf: dict[str, Any]) -> None:
    """Raise ConfigError for the first unusable value of a merged, coerced configuration."""
    if not _is_int(conf["seed"]) or conf["seed"] < 0:
        raise ConfigError(f"seed must be an integer >= 0, got {conf['seed']!r}")
    datasets = conf["datasets"]
    if not isinstance(datasets, list) or not all(isinstance(d, dict) for d in datasets):
        raise ConfigError("datasets must be a list of {type: ..., root: ...} entries")
    from .datasets import dataset_conf

    entries = [dataset_conf(spec, f"datasets.{i}")[1] for i, spec in enumerate(datasets)]
    tc = conf["train"]  # above: type, options and values of each dataset; reads no file
    check_batch_shape(tc)
    for i, entry in enumerate(entries):
        check_mining(entry, f"datasets.{i}", tc["places_per_batch"])
    _need_int(conf, "train.iterations", 1)
    check_image_size(conf, "train.image_size")
    _need_int(conf, "train.trainable_blocks", 0, BLOCKS)
    _need_number(conf, "train.lr", "a positive number (e.g. 1e-5)", lambda v: v > 0)
    _need_number(conf, "train.weight_decay", "a number >= 0", lambda v: v >= 0)
    _need_int(conf, "train.warmup", 0)
    _need_choice(conf, "init", INITS)
    _need_number(conf, "train.dropout", "a number from 0 to below 1", lambda v: 0 <= v < 1)
    _need_choice(conf, "train.schedule", SCHEDULES)
    _need_number(conf, "train.min_lr_ratio", "a number from 0 to 1", lambda v: 0 <= v <= 1)
    if tc["grad_clip"] is not None:
        _need_number(conf, "train.grad_clip", "a positive number or null", lambda v: v > 0)
    _need_choice(conf, "train.precision", PRECISIONS)
    _need_int(conf, "train.log_every", 1)
    _need_int(conf, "train.save_every", 1)
    for key in ("alpha", "beta", "base", "epsilon"):
        _need_number(conf, f"loss.{key}", "a number", lambda v: True)
    aug = conf["augment"]
    if not isinstance(aug["enabled"], bool):
        raise ConfigError(f"augment.enabled must be true or false, got {aug['enabled']!r}")
    if aug["enabled"]:
        from .augment import POLICY

        _need_int(conf, "augment.ops", 0, len(POLICY))
        if aug["ops"]:
            _need_number(conf, "augment.magnitude", "a number above 0 and below 30", _magnitude)
    val = conf["val"]
    if val["root"] is not None:
        check_image_size(conf, "val.image_size")
        _need_int(conf, "val.batch_size", 1)
        _need_int(conf, "val.every", 1)
        metrics = tuple(f"R@{n}" for n in RECALL_NS)
        _need_choice(conf, "val.metric", metrics)
        _need_choice(conf, "val.without_positive", ("miss", "skip"))


def check_mining(entry: dict[str, Any], where: str, places: int) -> None:
    """An ``msls`` entry that refreshes its descriptors must describe enough places for a
    sub-batch (``refresh_places`` >= ``train.places_per_batch``)."""
    count = entry.get("refresh_places")
    if entry.get("refresh_every") and count is not None and count < places:
        raise ConfigError(
            f"{where}.refresh_places {count} is below {named('train.places_per_batch')} "
            f"{places}: a refresh must describe at least the places of one sub-batch; raise "
            f"{where}.refresh_places (null: every place)"
        )


def _magnitude(value: float) -> bool:
    return 0 < value < 30  # strictly inside RandAugment's 31 bins (0 to 30)


def check_groups(default: dict[str, Any], conf: dict[str, Any], where: str = "") -> None:
    """Raise ConfigError when a group of options (``train``, ``val``, ...) is given a value
    that is not a mapping (``train=5``, ``train: [1, 2]``)."""
    for key, base in default.items():
        if not isinstance(base, dict) or not base:
            continue
        value, path = conf[key], f"{where}{key}"
        if not isinstance(value, dict):
            raise ConfigError(
                f"{path} is a group of options, not a value: set the options inside it "
                f"(e.g. {path}.{next(iter(base))}=...), got {path}={value!r}"
            )
        check_groups(base, value, f"{path}.")


def normalise(conf: dict[str, Any] | None, where: str = "conf") -> dict[str, Any]:
    """``conf`` merged on :data:`default_conf`, numbers coerced, every value checked."""
    out = merge_conf(default_conf, conf, where)
    check_groups(default_conf, out)
    out = coerce_numbers(out, default_conf)
    if isinstance(out["train"]["grad_clip"], str):
        with contextlib.suppress(ValueError):  # else check_conf names it
            out["train"]["grad_clip"] = float(out["train"]["grad_clip"])
    check_conf(out)
    return out


def effective_warmup(tc: dict[str, Any]) -> int:
    """The warm-up in iterations: ``train.warmup``, or a tenth of the run when the warm-up is
    not shorter than the run (it would never reach ``train.lr`` otherwise)."""
    warm, total = tc["warmup"], tc["iterations"]
    return warm if warm < total else total // WARMUP_CAP


def lr_factor(step: int, conf: dict[str, Any]) -> float:
    """Learning-rate multiplier at ``step``: linear warm-up, then the decay schedule."""
    warm, total = effective_warmup(conf), max(conf["iterations"], 1)
    if warm and step < warm:
        return (step + 1) / warm
    if conf["schedule"] == "constant":
        return 1.0
    progress = min(1.0, (step - warm) / max(total - warm, 1))
    low = conf["min_lr_ratio"]
    if conf["schedule"] == "linear":
        return 1.0 - (1.0 - low) * progress
    if conf["schedule"] == "cosine":
        return low + (1.0 - low) * 0.5 * (1.0 + math.cos(math.pi * progress))
    raise ConfigError(f"train.schedule must be one of {', '.join(SCHEDULES)}: {conf['schedule']}")


PATH_KEYS = ("root", "reconstructions", "descriptors")  # the path options of dataset entries


def _absolute(value: Any) -> Any:
    if isinstance(value, str | Path) and str(value):
        return str(Path(value).expanduser().resolve())
    if isinstance(value, list | tuple):
        return [_absolute(v) for v in value]
    return value


def absolute_paths(conf: dict[str, Any]) -> dict[str, Any]:
    """Make the path options of ``conf`` (``datasets[*]`` root, reconstructions,
    descriptors; ``val.root``) absolute against the working directory, in place."""
    for spec in conf["datasets"]:
        for key in PATH_KEYS:
            if isinstance(spec, dict) and spec.get(key) is not None:
                spec[key] = _absolute(spec[key])
    if conf["val"].get("root") is not None:
        conf["val"]["root"] = _absolute(conf["val"]["root"])
    return conf
