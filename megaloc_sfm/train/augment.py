"""Training-time image pipeline: resize to a square, RandAugment, ImageNet normalisation.

Decoding and resizing run in the data loader (uint8, CPU); RandAugment and
normalisation run on the training device in :class:`TrainTransform`.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
from torch import nn

from ..models.megaloc import IMAGENET_MEAN, IMAGENET_STD
from .randaugment import OPS, RandAugment

POLICY = OPS
"""torchvision's 14 RandAugment operations (the ones GSV-Cities uses): ``augment.ops`` <= 14."""


def resize_square(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 ``[H, W, 3]`` -> ``[size, size, 3]`` (aspect not kept, as GSV-Cities' Resize)."""
    h, w = image.shape[:2]
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    return cv2.resize(image, (size, size), interpolation=interp)


class TrainTransform(nn.Module):
    """uint8 ``[B, 3, S, S]`` -> augmented, normalised float ``[B, 3, S, S]``.

    torchvision's RandAugment (``ops`` operations of magnitude ``magnitude`` out of
    30, bilinear, as GSV-Cities; see :mod:`.randaugment`) is drawn per image, as
    torchvision's per-sample transform does. Randomness comes from torch's global
    generator (seed it for reproducible runs).
    """

    mean: torch.Tensor  # [1, 3, 1, 1] buffers, registered in __init__
    std: torch.Tensor

    def __init__(self, ops: int = 3, magnitude: float = 9.0, enabled: bool = True) -> None:
        super().__init__()
        self.augment = RandAugment(ops, magnitude) if enabled and ops else None
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.float() / 255.0
        if self.augment is not None and self.training:
            x = self.augment(x)
        return (x - self.mean.to(x.device)) / self.std.to(x.device)
