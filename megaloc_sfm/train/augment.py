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

# torchvision's RandAugment operations (the ones GSV-Cities uses), in kornia's policy format
POLICY = [
    [("auto_contrast", 0, 1)],
    [("equalize", 0, 1)],
    [("rotate", -30.0, 30.0)],
    [("posterize", 4.0, 8.0)],
    [("solarize", 0.0, 1.0)],
    [("color", 0.1, 1.9)],
    [("contrast", 0.1, 1.9)],
    [("brightness", 0.1, 1.9)],
    [("sharpness", 0.1, 1.9)],
    [("shear_x", -0.3, 0.3)],
    [("shear_y", -0.3, 0.3)],
    [("translate_x", -0.1, 0.1)],
    [("translate_y", -0.1, 0.1)],
]


def resize_square(image: np.ndarray, size: int) -> np.ndarray:
    """uint8 ``[H, W, 3]`` -> ``[size, size, 3]`` (aspect not kept, as GSV-Cities' Resize)."""
    h, w = image.shape[:2]
    interp = cv2.INTER_AREA if size < min(h, w) else cv2.INTER_LINEAR
    return cv2.resize(image, (size, size), interpolation=interp)


class TrainTransform(nn.Module):
    """uint8 ``[B, 3, S, S]`` -> augmented, normalised float ``[B, 3, S, S]``.

    RandAugment (``ops`` operations of magnitude ``magnitude`` out of 30) is
    drawn per image, as torchvision's per-sample transform does. Randomness
    comes from torch's global generator (seed it for reproducible runs).
    """

    def __init__(self, ops: int = 3, magnitude: float = 9.0, enabled: bool = True) -> None:
        super().__init__()
        from kornia.augmentation.auto import RandAugment

        self.augment = RandAugment(n=ops, m=magnitude, policy=POLICY) if enabled and ops else None
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)

    def forward(self, images: torch.Tensor) -> torch.Tensor:
        x = images.float() / 255.0
        if self.augment is not None and self.training:
            x = torch.cat([self.augment(x[i : i + 1]) for i in range(len(x))]).clamp(0, 1)
        return (x - self.mean.to(x.device)) / self.std.to(x.device)
