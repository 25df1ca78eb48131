"""MegaLoc: DINOv2 ViT-B/14 + SALAD + linear projection to 8448 + L2 norm."""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import nn

from .dinov2 import PATCH, DINOv2, round_to_patch
from .salad import SALAD

if TYPE_CHECKING:
    from ..weights import WeightsInfo

DESCRIPTOR_DIM = 8448
SALAD_DIM = 64 * 256 + 256  # 16640
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)
INFERENCE_SIZE = 322  # the paper's (and SALAD's) inference resolution
TRAIN_SIZE = 224

__all__ = [
    "DESCRIPTOR_DIM",
    "IMAGENET_MEAN",
    "IMAGENET_STD",
    "INFERENCE_SIZE",
    "PATCH",
    "TRAIN_SIZE",
    "Aggregator",
    "MegaLoc",
]


class Aggregator(nn.Module):
    """SALAD, then the linear 16640 -> 8448 projection (``aggregator.*`` in the checkpoint)."""

    def __init__(self, fused: bool = True) -> None:
        super().__init__()
        self.agg = SALAD(fused=fused)
        self.linear = nn.Linear(SALAD_DIM, DESCRIPTOR_DIM)

    def forward(self, feats: torch.Tensor, token: torch.Tensor) -> torch.Tensor:
        return self.linear(self.agg(feats, token))


class MegaLoc(nn.Module):
    """The published MegaLoc retrieval model.

    ``forward(x)`` takes ImageNet-normalised RGB ``[B, 3, H, W]`` (float) and
    returns unit-norm descriptors ``[B, 8448]``. Sides that are not multiples
    of 14 are first resized to the nearest multiples (bilinear, antialiased),
    as the published model does. Inputs need at least 65 patches of 14x14.

    Args:
        fused: True (default) uses ``scaled_dot_product_attention`` and an
            einsum aggregation; False is the naive formulation of the
            reference code (explicit attention matrix, repeat-based
            aggregation), for comparison. Both give the same descriptors.

    Example:
        >>> model = MegaLoc().eval()
        >>> model(torch.randn(2, 3, 322, 322)).shape
        torch.Size([2, 8448])
    """

    # where the weights came from: set by load_megaloc and init_weights, absent before
    # (readers use getattr(model, "weights_info", None)); declared only, not defined here
    weights_info: WeightsInfo | None

    def __init__(self, fused: bool = True) -> None:
        super().__init__()
        self.backbone = DINOv2(fused=fused)
        self.aggregator = Aggregator(fused=fused)

    @property
    def min_patches(self) -> int:
        return self.aggregator.agg.min_patches

    def check_size(self, height: int, width: int) -> tuple[int, int]:
        """Return the model's working size for an input, or raise ValueError if too small."""
        h, w = round_to_patch(height), round_to_patch(width)
        if (h // PATCH) * (w // PATCH) < self.min_patches:
            side = PATCH * 9  # 9 x 9 = 81 patches: the smallest square that works
            raise ValueError(
                f"image of {height}x{width} pixels is too small for MegaLoc: it needs at least "
                f"{self.min_patches} patches of {PATCH}x{PATCH} pixels (e.g. {side}x{side}), "
                f"got {(h // PATCH) * (w // PATCH)}; use a larger resize"
            )
        return h, w

    def resize_input(self, x: torch.Tensor) -> torch.Tensor:
        """Resize ``[B, 3, H, W]`` to the nearest multiples of 14 when needed."""
        h, w = self.check_size(x.shape[-2], x.shape[-1])
        if (h, w) != tuple(x.shape[-2:]):
            x = F.interpolate(x, size=(h, w), mode="bilinear", align_corners=False, antialias=True)
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, 3, H, W]`` normalised images -> ``[B, 8448]`` unit-norm descriptors."""
        if x.ndim != 4 or x.shape[1] != 3:
            raise ValueError(f"MegaLoc expects images [B, 3, H, W], got {tuple(x.shape)}")
        feats, token = self.backbone(self.resize_input(x))
        return F.normalize(self.aggregator(feats, token), dim=-1)
