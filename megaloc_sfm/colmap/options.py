"""pycolmap option objects built from plain config dicts, checked against pycolmap itself.

A config names pycolmap options by their attribute names, nested the same way
pycolmap nests them (``mapper: {init_min_num_inliers: 50}``, ``sift: {...}``).
Every key is checked against the option object's own ``todict()``, so an option
that pycolmap does not have is an error naming it, and a value of the wrong type
is an error naming the expected type. Enum options take their member name as a
string (``image_selection_method: MIN_UNCERTAINTY``).
"""

from __future__ import annotations

import enum
from collections.abc import Mapping
from pathlib import Path
from typing import Any, TypeVar

import pycolmap

from ..config import ConfigError

T = TypeVar("T")


def _known(obj: Any) -> dict[str, Any]:
    return obj.todict() if hasattr(obj, "todict") else {}


def _is_options(value: Any) -> bool:
    return hasattr(value, "todict") and hasattr(value, "mergedict")


def _enum_members(value: Any) -> dict[str, Any] | None:
    members = getattr(type(value), "__members__", None)
    if isinstance(members, Mapping) and not isinstance(value, bool | int | float | str):
        return dict(members)
    if isinstance(value, enum.Enum):
        return {m.name: m for m in type(value)}
    return None


def _convert(current: Any, value: Any, where: str) -> Any:
    """Turn a YAML value into what the attribute currently holds (enum, path, float)."""
    members = _enum_members(current)
    if members is not None:
        if isinstance(value, str) and value.upper() in members:
            return members[value.upper()]
        raise ConfigError(f"option '{where}' must be one of {', '.join(members)}; got {value!r}")
    if isinstance(current, Path):
        return Path(value)
    if isinstance(current, bool):
        if not isinstance(value, bool):
            raise ConfigError(f"option '{where}' must be true or false; got {value!r}")
        return value
    if isinstance(current, float) and isinstance(value, int) and not isinstance(value, bool):
        return float(value)
    if isinstance(current, set) and isinstance(value, list):
        return set(value)
    return value


def apply_options(obj: T, overrides: Mapping[str, Any] | None, where: str = "options") -> T:
    """Set ``overrides`` on the pycolmap option object ``obj`` (in place) and return it.

    Raises ConfigError naming the full key (``where.key.sub``) for an option
    that ``obj`` does not have, or a value pycolmap refuses.
    """
    if overrides is not None and not isinstance(overrides, Mapping):
        raise ConfigError(f"option '{where}' is a group of options; give a mapping")
    known = _known(obj)
    for key, value in (overrides or {}).items():
        path = f"{where}.{key}"
        if key not in known:
            names = ", ".join(sorted(known)) or "(none)"
            raise ConfigError(
                f"unknown pycolmap option '{path}' for {type(obj).__name__}; known: {names}"
            )
        current = getattr(obj, key)
        if _is_options(current):
            if not isinstance(value, Mapping):
                raise ConfigError(f"option '{path}' is a group of options; give a mapping")
            apply_options(current, value, path)
            setattr(obj, key, current)
            continue
        new = _convert(current, value, path)
        try:
            setattr(obj, key, new)
        except (TypeError, ValueError) as err:
            raise ConfigError(
                f"option '{path}' expects a value like {current!r} "
                f"({type(current).__name__}); got {value!r}"
            ) from err
    return obj


def check_options(factory: type, overrides: Mapping[str, Any] | None, where: str) -> None:
    """Validate ``overrides`` against a fresh ``factory()`` without keeping it."""
    apply_options(factory(), overrides, where)


def extraction_options(
    max_image_size: int,
    num_threads: int,
    overrides: Mapping[str, Any] | None,
    where: str = "features.extraction",
) -> pycolmap.FeatureExtractionOptions:
    """SIFT extraction options (``overrides`` may hold any FeatureExtractionOptions key).

    ``where`` names the overrides in errors (the config key they came from).
    """
    opts = pycolmap.FeatureExtractionOptions()
    opts.max_image_size = int(max_image_size)
    opts.num_threads = int(num_threads)
    return apply_options(opts, overrides, where)


def matching_options(
    num_threads: int, overrides: Mapping[str, Any] | None, where: str = "matching.matching"
) -> pycolmap.FeatureMatchingOptions:
    opts = pycolmap.FeatureMatchingOptions()
    opts.num_threads = int(num_threads)
    return apply_options(opts, overrides, where)


def verification_options(
    overrides: Mapping[str, Any] | None, where: str = "matching.verification"
) -> pycolmap.TwoViewGeometryOptions:
    """Two-view verification options; its RANSAC is seeded (0) so that reruns verify alike.

    ``ransac.random_seed: -1`` in the overrides restores pycolmap's random seeding.
    """
    opts = pycolmap.TwoViewGeometryOptions()
    opts.ransac.random_seed = 0
    return apply_options(opts, overrides, where)


def reader_options(
    camera_model: str, overrides: Mapping[str, Any] | None, where: str = "features.reader"
) -> pycolmap.ImageReaderOptions:
    opts = pycolmap.ImageReaderOptions()
    opts.camera_model = str(camera_model)
    return apply_options(opts, overrides, where)


def mapper_options(
    mapper: str, num_threads: int, overrides: Mapping[str, Any] | None, seed: int = -1
) -> pycolmap.IncrementalPipelineOptions | pycolmap.GlobalPipelineOptions:
    """Pipeline options for ``mapper``: "incremental" or "global" (errors name mapping.MAPPER)."""
    if mapper == "incremental":
        opts: Any = pycolmap.IncrementalPipelineOptions()
    elif mapper == "global":
        opts = pycolmap.GlobalPipelineOptions()
    else:
        raise ConfigError(f"option 'mapper' must be 'incremental' or 'global'; got {mapper!r}")
    opts.num_threads = int(num_threads)
    opts.random_seed = int(seed)
    return apply_options(opts, overrides, f"mapping.{mapper}")


CAMERA_MODES = {
    "auto": pycolmap.CameraMode.AUTO,
    "single": pycolmap.CameraMode.SINGLE,
    "per_folder": pycolmap.CameraMode.PER_FOLDER,
    "per_image": pycolmap.CameraMode.PER_IMAGE,
    "exif": pycolmap.CameraMode.PER_IMAGE,  # then shared by EXIF camera (.exif_cameras)
}


def camera_mode(name: str) -> pycolmap.CameraMode:
    """pycolmap's mode for ``single`` (one shared camera), ``per_folder``, ``per_image``,
    ``auto`` or ``exif`` (imported per image, then shared: :mod:`.exif_cameras`)."""
    try:
        return CAMERA_MODES[str(name).lower()]
    except KeyError:
        raise ConfigError(
            f"option 'features.camera_mode' must be one of {', '.join(CAMERA_MODES)}; got {name!r}"
        ) from None
