"""The multi-similarity loss with its miner, as in the GSV-Cities / SALAD / MegaLoc recipes."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn

from ..errors import UserError


@dataclass
class LossOutput:
    """One sub-batch's loss and how many pairs the miner kept."""

    loss: torch.Tensor
    mined_fraction: float  # mined (positive + negative) pairs / all pairs of the sub-batch


class MultiSimilarity(nn.Module):
    """pytorch-metric-learning's MultiSimilarityLoss on the pairs of MultiSimilarityMiner.

    ``forward(descriptors [N, D], labels [N])`` returns a :class:`LossOutput`;
    the descriptors are cast to float32 (the loss is computed outside autocast).
    """

    def __init__(
        self, alpha: float = 1.0, beta: float = 50.0, base: float = 0.0, epsilon: float = 0.1
    ) -> None:
        super().__init__()
        try:
            from pytorch_metric_learning import losses, miners
        except ImportError as err:
            raise UserError(
                "megaloc-train needs pytorch-metric-learning: pip install 'megaloc_sfm[train]' "
                "(or pip install pytorch-metric-learning)"
            ) from err

        self.loss = losses.MultiSimilarityLoss(alpha=alpha, beta=beta, base=base)
        self.miner = miners.MultiSimilarityMiner(epsilon=epsilon)

    def forward(self, descriptors: torch.Tensor, labels: torch.Tensor) -> LossOutput:
        x = descriptors.float()
        with torch.autocast(device_type=x.device.type, enabled=False):
            pairs = self.miner(x, labels)
            loss = self.loss(x, labels, pairs)
        same = labels[:, None] == labels[None, :]
        n = len(labels)
        total_pos = int(same.sum()) - n
        total_neg = n * n - int(same.sum())
        mined = sum(len(p) for p in (pairs[0], pairs[2]))
        return LossOutput(loss, mined / max(total_pos + total_neg, 1))


def make_labels(places: int, per_place: int, device: torch.device | str = "cpu") -> torch.Tensor:
    """Class labels ``[places * per_place]`` for images stored place by place."""
    return torch.arange(places, device=device).repeat_interleave(per_place)
