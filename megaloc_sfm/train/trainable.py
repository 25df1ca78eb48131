"""Which parts of MegaLoc train, and the forward pass that skips autograd on the frozen prefix.

The paper trains only the last 4 transformer blocks, the SALAD layer
(``aggregator.agg``) and the final linear layer (``aggregator.linear``); the
patch embedding, positional embedding, class token, the first blocks and the
final LayerNorm of the backbone stay frozen.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from ..models.dinov2 import PATCH
from ..models.megaloc import MegaLoc


def trainable_prefixes(model: MegaLoc, blocks: int = 4) -> tuple[str, ...]:
    """State-dict prefixes of the trained tensors (``backbone.blocks.8.`` ... ``aggregator.``)."""
    depth = len(model.backbone.blocks)
    if not 0 <= blocks <= depth:
        raise ValueError(f"trainable_blocks must be in 0..{depth}, got {blocks}")
    return (
        *(f"backbone.blocks.{i}." for i in range(depth - blocks, depth)),
        "aggregator.agg.",
        "aggregator.linear.",
    )


def set_trainable(model: MegaLoc, blocks: int = 4) -> list[str]:
    """Freeze everything but the trained parts; return the trained parameter names."""
    prefixes = trainable_prefixes(model, blocks)
    names = []
    for name, p in model.named_parameters():
        p.requires_grad_(name.startswith(prefixes))
        if p.requires_grad:
            names.append(name)
    return names


def set_dropout(model: MegaLoc, p: float) -> int:
    """Set the probability of SALAD's two dropout layers (active in train mode only);
    return how many were set."""
    layers = [m for m in model.aggregator.agg.modules() if isinstance(m, nn.Dropout)]
    for m in layers:
        m.p = p
    return len(layers)


def forward_train(model: MegaLoc, x: torch.Tensor, blocks: int = 4) -> torch.Tensor:
    """MegaLoc's forward with the frozen prefix under ``torch.no_grad()``.

    ``x``: normalised images ``[B, 3, H, W]``. Returns unit-norm descriptors
    ``[B, 8448]``, identical to ``model(x)``, with autograd recording only
    the last ``blocks`` blocks, the final norm and the aggregator.
    """
    x = model.resize_input(x)
    bb = model.backbone
    rows, cols = x.shape[-2] // PATCH, x.shape[-1] // PATCH
    split = len(bb.blocks) - blocks
    with torch.no_grad():
        t = bb.tokens(x)
        for blk in bb.blocks[:split]:
            t = blk(t)
    for blk in bb.blocks[split:]:
        t = blk(t)
    feats, token = bb.head(t, rows, cols)
    return F.normalize(model.aggregator(feats, token), dim=-1)
