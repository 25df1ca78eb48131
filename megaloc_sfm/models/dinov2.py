"""DINOv2 ViT-B/14, the backbone of MegaLoc, with the published parameter names.

The tensors are named as in the MegaLoc checkpoint (``backbone.blocks.0.attn.qkv.weight``
and so on), so the published weights load with ``strict=True``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

PATCH = 14
PRETRAIN_GRID = 37  # 518 / 14: the grid the positional embedding was trained on
INTERPOLATE_OFFSET = 0.1  # DINOv2's offset that avoids floating-point errors in interpolation


class PatchEmbed(nn.Module):
    """Non-overlapping 14x14 patches -> tokens: ``[B, 3, H, W] -> [B, H/14 * W/14, C]``."""

    def __init__(self, dim: int = 768, patch: int = PATCH) -> None:
        super().__init__()
        self.proj = nn.Conv2d(3, dim, kernel_size=patch, stride=patch)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention; ``fused`` picks ``scaled_dot_product_attention``.

    ``fused=False`` is the textbook formulation (softmax of an explicit
    ``[B, heads, N, N]`` matrix), kept as the naive baseline for tests and benchmarks.
    """

    def __init__(self, dim: int = 768, heads: int = 12, fused: bool = True) -> None:
        super().__init__()
        self.heads = heads
        self.fused = fused
        self.qkv = nn.Linear(dim, dim * 3)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """``[B, N, C] -> [B, N, C]``."""
        B, N, C = x.shape
        qkv = self.qkv(x).reshape(B, N, 3, self.heads, C // self.heads).permute(2, 0, 3, 1, 4)
        q, k, v = qkv.unbind(0)  # each [B, heads, N, C / heads]
        if self.fused:
            out = F.scaled_dot_product_attention(q, k, v)
        else:
            attn = (q * (q.shape[-1] ** -0.5)) @ k.transpose(-2, -1)
            out = attn.softmax(dim=-1) @ v
        return self.proj(out.transpose(1, 2).reshape(B, N, C))


class Mlp(nn.Module):
    """``fc1 -> GELU -> fc2`` with hidden width 4x."""

    def __init__(self, dim: int = 768, hidden: int = 3072) -> None:
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU()
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.fc2(self.act(self.fc1(x)))


class LayerScale(nn.Module):
    """Per-channel scale ``gamma`` applied to a residual branch."""

    def __init__(self, dim: int = 768) -> None:
        super().__init__()
        self.gamma = nn.Parameter(torch.ones(dim))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x * self.gamma


class Block(nn.Module):
    """Pre-norm transformer block with layer scale on both branches."""

    def __init__(self, dim: int = 768, heads: int = 12, fused: bool = True) -> None:
        super().__init__()
        self.norm1 = nn.LayerNorm(dim, eps=1e-6)
        self.attn = Attention(dim, heads, fused)
        self.ls1 = LayerScale(dim)
        self.norm2 = nn.LayerNorm(dim, eps=1e-6)
        self.mlp = Mlp(dim, 4 * dim)
        self.ls2 = LayerScale(dim)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x + self.ls1(self.attn(self.norm1(x)))
        return x + self.ls2(self.mlp(self.norm2(x)))


class DINOv2(nn.Module):
    """ViT-B/14: 12 blocks, 768 wide, 12 heads, class token, no register tokens.

    ``forward`` returns the patch features as a map ``[B, C, H/14, W/14]`` and
    the class token ``[B, C]``, both after the final LayerNorm.
    """

    def __init__(
        self, dim: int = 768, depth: int = 12, heads: int = 12, fused: bool = True
    ) -> None:
        super().__init__()
        self.dim = dim
        self.patch_embed = PatchEmbed(dim)
        self.cls_token = nn.Parameter(torch.zeros(1, 1, dim))
        self.pos_embed = nn.Parameter(torch.zeros(1, PRETRAIN_GRID**2 + 1, dim))
        self.blocks = nn.ModuleList([Block(dim, heads, fused) for _ in range(depth)])
        self.norm = nn.LayerNorm(dim, eps=1e-6)

    def interpolate_pos_embed(self, rows: int, cols: int) -> torch.Tensor:
        """Positional embedding for a ``rows x cols`` patch grid: ``[1, 1 + rows * cols, C]``.

        Bicubic, without antialiasing, with DINOv2's scale factor ``(n + 0.1) / 37``
        (the offset changes the sampling positions, not only the output size).
        """
        pos = self.pos_embed.float()
        if rows == cols == PRETRAIN_GRID:
            return pos
        grid = pos[:, 1:].reshape(1, PRETRAIN_GRID, PRETRAIN_GRID, -1).permute(0, 3, 1, 2)
        scale = (
            (rows + INTERPOLATE_OFFSET) / PRETRAIN_GRID,
            (cols + INTERPOLATE_OFFSET) / PRETRAIN_GRID,
        )
        grid = F.interpolate(grid, scale_factor=scale, mode="bicubic", antialias=False)
        if grid.shape[-2:] != (rows, cols):  # pragma: no cover - guards the float arithmetic
            raise RuntimeError(f"positional grid {tuple(grid.shape[-2:])} != {(rows, cols)}")
        grid = grid.permute(0, 2, 3, 1).reshape(1, rows * cols, -1)
        return torch.cat([pos[:, :1], grid], dim=1)

    def tokens(self, x: torch.Tensor) -> torch.Tensor:
        """Embedded tokens before the blocks: ``[B, 3, H, W] -> [B, 1 + N, C]``."""
        rows, cols = x.shape[-2] // PATCH, x.shape[-1] // PATCH
        t = self.patch_embed(x)
        t = torch.cat([self.cls_token.expand(t.shape[0], -1, -1).to(t.dtype), t], dim=1)
        return t + self.interpolate_pos_embed(rows, cols).to(t.dtype)

    def head(self, t: torch.Tensor, rows: int, cols: int) -> tuple[torch.Tensor, torch.Tensor]:
        """Final norm and split: ``[B, 1 + N, C] -> ([B, C, rows, cols], [B, C])``."""
        t = self.norm(t)
        feats = t[:, 1:].reshape(t.shape[0], rows, cols, self.dim).permute(0, 3, 1, 2)
        return feats, t[:, 0]

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """``[B, 3, H, W]`` (sides multiples of 14) -> ``([B, C, H/14, W/14], [B, C])``."""
        if x.shape[-2] % PATCH or x.shape[-1] % PATCH:
            raise ValueError(f"image sides must be multiples of {PATCH}, got {tuple(x.shape[-2:])}")
        t = self.tokens(x)
        for blk in self.blocks:
            t = blk(t)
        return self.head(t, x.shape[-2] // PATCH, x.shape[-1] // PATCH)


def num_patches(height: int, width: int) -> int:
    """Patches the model sees for an input of ``height x width`` (after rounding to 14)."""
    return round_to_patch(height) * round_to_patch(width) // PATCH**2


def round_to_patch(side: int) -> int:
    """Nearest multiple of 14, as the published model rounds non-multiple sides."""
    return max(PATCH, round(side / PATCH) * PATCH) if side % PATCH else side


__all__ = ["PATCH", "DINOv2", "num_patches", "round_to_patch"]
