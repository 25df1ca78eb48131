"""Deterministic stand-in weights for tests (the fill rule of ``data/reference/README.md``).

The published checkpoint cannot be downloaded on the build machines; these
weights have its exact names and shapes, and the reference descriptors in
``data/reference/megaloc_reference_public.npz`` were computed with them.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterable
from pathlib import Path

import torch


def fill_tensor(name: str, shape: Iterable[int]) -> torch.Tensor:
    """The fill-rule value of one checkpoint tensor (float32)."""
    shape = tuple(int(s) for s in shape)
    g = torch.Generator().manual_seed(zlib.crc32(name.encode()))
    x = torch.randn(shape, generator=g, dtype=torch.float32)
    if name.endswith("gamma"):
        return 0.5 + 0.1 * x
    if name.endswith("dust_bin"):
        return 1.0 + 0.1 * x
    if name.endswith(("pos_embed", "cls_token")):
        return x
    if len(shape) >= 2:
        s = 8.0 if ".score." in name else 1.0
        return s * x / math.sqrt(math.prod(shape[1:]))
    if "norm" in name and name.endswith(".weight"):
        return 1.0 + 0.1 * x
    return 0.01 * x


def fill_rule_state_dict(shapes: dict[str, Iterable[int]] | None = None) -> dict[str, torch.Tensor]:
    """Fill-rule tensors for ``shapes`` (default: the published MegaLoc layout)."""
    if shapes is None:
        from .models.megaloc import MegaLoc

        with torch.device("meta"):
            model = MegaLoc()
        shapes = {k: v.shape for k, v in model.state_dict().items()}
    return {name: fill_tensor(name, shape) for name, shape in shapes.items()}


def write_fill_rule_checkpoint(path: str | Path) -> Path:
    """Write the fill-rule weights as ``.safetensors`` (or a wrapped ``.pth``)."""
    path = Path(path)
    sd = fill_rule_state_dict()
    if path.suffix == ".safetensors":
        from safetensors.torch import save_file

        save_file(sd, str(path))
    else:
        torch.save({"state_dict": {f"module.{k}": v for k, v in sd.items()}}, path)
    return path
