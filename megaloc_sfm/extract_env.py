"""Where and how megaloc-extract runs: torchrun shards, devices, precision, file attributes."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import torch

from .devices import exact_fp32
from .devices import pick_device as pick_device  # re-exported: extract.pick_device
from .errors import UserError
from .extract_presets import PRECISIONS as PRECISIONS  # re-exported
from .extract_presets import recorded
from .models.megaloc import DESCRIPTOR_DIM


class ExtractError(UserError, RuntimeError):
    """A setting the device or the run cannot honour."""


def shard_from_env() -> tuple[int, int, int]:
    """``(rank, world_size, local_rank)`` from torchrun's variables; ``(0, 1, 0)`` without."""
    try:
        rank = int(os.environ.get("RANK", 0))
        world = int(os.environ.get("WORLD_SIZE", 1))
        local = int(os.environ.get("LOCAL_RANK", rank))
    except ValueError as err:
        raise ExtractError(f"RANK/WORLD_SIZE/LOCAL_RANK must be integers ({err})") from err
    if world < 1 or not 0 <= rank < world:
        raise ExtractError(f"invalid RANK={rank} for WORLD_SIZE={world}")
    return rank, world, local


def autocast_for(precision: str, device: torch.device):
    """The autocast context for ``precision`` on ``device`` (ExtractError if unsupported)."""
    if precision == "fp32":
        return exact_fp32() if device.type == "cuda" else contextlib.nullcontext()
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    if device.type == "cpu" and precision == "fp16":
        raise ExtractError("--precision fp16 needs a CUDA device; on the CPU use bf16 or fp32")
    if device.type == "cuda" and precision == "bf16" and not torch.cuda.is_bf16_supported():
        raise ExtractError("this GPU does not support bf16; use --precision fp16 or fp32")
    return torch.autocast(device_type=device.type, dtype=dtype)


def cast_for_autocast(model: torch.nn.Module, precision: str) -> torch.nn.Module:
    """Cast the Linear and Conv2d layers of ``model`` in place, once, to the dtype that autocast
    runs them in for ``precision`` (bf16 / fp16; fp32: unchanged).

    Autocast would cast these ~0.9 GB of weights again on every batch (its cache lives only as
    long as the context); cast once, the outputs are bit-identical (the same roundings) and a
    batch of one image runs about twice as fast on the CPU. Everything else (LayerNorm,
    LayerScale, embeddings, SALAD's transport) keeps float32.
    """
    if precision == "fp32":
        return model
    dtype = torch.bfloat16 if precision == "bf16" else torch.float16
    for module in model.modules():
        if isinstance(module, torch.nn.Linear | torch.nn.Conv2d):
            module.to(dtype)
    return model


def file_attrs(conf: Mapping[str, Any], info: Any) -> dict[str, Any]:
    """The attributes recorded in the descriptor file."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        ver = version("megaloc_sfm")
    except PackageNotFoundError:  # pragma: no cover - not installed
        ver = "unknown"
    attrs: dict[str, Any] = {
        "model": conf["model"]["name"],
        "descriptor_dim": DESCRIPTOR_DIM,
        "preprocessing": json.dumps(recorded(dict(conf["preprocessing"])), sort_keys=True),
        "conf": json.dumps(dict(conf), sort_keys=True),
        "precision": conf["precision"],
        "dtype": "float16" if conf["as_half"] else "float32",
        "created_by": f"megaloc_sfm {ver}",
    }
    if info is not None:
        attrs.update(info.as_attrs())
        if not attrs.get("weights_sha256") and getattr(info, "path", None):
            from .weights import file_sha256

            attrs["weights_sha256"] = file_sha256(Path(info.path))
    else:
        attrs.update(weights="", weights_source="", weights_sha256="", weights_revision="")
    return attrs


def fingerprint(path: Path) -> tuple[int, int]:
    """``(size in bytes, mtime in ns)`` of a file; ``(-1, -1)`` if it cannot be read."""
    try:
        st = os.stat(path)
    except OSError:
        return (-1, -1)
    return (int(st.st_size), int(st.st_mtime_ns))


#: file name endings accepted for descriptor files
H5_SUFFIXES = (".h5", ".hdf5")


def check_output(output: str | Path, option: str = "--output") -> None:
    """Refuse an ``output`` that is a folder or does not end in ``.h5``/``.hdf5``.

    The suffix rule keeps ``--overwrite`` from ever deleting a file that is not a
    descriptor file (a photo, a pairs list) given by mistake.
    """
    raw = os.fspath(output)
    if raw.endswith(("/", os.sep)) or Path(raw).is_dir():
        raise ExtractError(
            f"{option} must be a .h5 file path, not a folder: {raw} (e.g. {Path(raw) / 'feats.h5'})"
        )
    if Path(raw).suffix.lower() not in H5_SUFFIXES:
        raise ExtractError(
            f"{option} must be an HDF5 file path ending in .h5 (or .hdf5): {raw} "
            f"(e.g. {Path(raw).with_suffix('.h5')})"
        )


@contextlib.contextmanager
def eval_mode(model: torch.nn.Module) -> Iterator[None]:
    """``model`` in eval mode, then each of its modules back in the mode it came in (a
    wrapper in training mode around a model in eval mode stays so), error or not."""
    modes = [(m, m.training) for m in model.modules()]
    model.eval()
    try:
        yield
    finally:
        for m, training in modes:
            m.training = training
