"""torchvision's RandAugment (``T.RandAugment``, 14 operations), in plain torch, on float images.

GSV-Cities trains with ``T.RandAugment(num_ops=3, interpolation=BILINEAR)`` (magnitude 9 of
31 bins, ``fill=None``); this module reproduces torchvision's definitions
(``transforms/autoaugment.py`` and the tensor kernels of ``_functional_tensor.py``) on float
images in ``[0, 1]``:

- each of ``num_ops`` rounds draws one of :data:`OPS` uniformly (with replacement), then, for a
  signed operation, flips the magnitude's sign with probability 1/2, from torch's global
  generator in torchvision's order (``randint(14)``, then ``randint(2)`` for signed ones);
- magnitudes are those of bin ``m`` of 31 (:func:`magnitude_value`); a fractional ``m``
  interpolates linearly between bins ``floor(m)`` and ``ceil(m)`` (torchvision takes ints only);
- geometric operations resample bilinearly with zeros outside (torchvision's tensor path with
  ``fill=None``); shears pivot on the top-left corner, rotations on the centre;
- Posterize and Equalize work on 8-bit values ``round(255 x)``, as torchvision's uint8 kernels.

Images are independent, so each round applies an operation to all the images that drew it
at once; the result equals applying the draws image by image.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import cast

import torch
import torch.nn.functional as F
from torch import Tensor, nn

OPS: tuple[str, ...] = (
    "identity",
    "shear_x",
    "shear_y",
    "translate_x",
    "translate_y",
    "rotate",
    "brightness",
    "color",
    "contrast",
    "sharpness",
    "posterize",
    "solarize",
    "auto_contrast",
    "equalize",
)
"""The operations, in torchvision's order (``RandAugment._augmentation_space``)."""
SIGNED = frozenset(OPS[1:10])
"""The operations whose magnitude takes a random sign."""
BINS = 31
_LINEAR = {"shear_x": 0.3, "shear_y": 0.3, "rotate": 30.0}  # value at the last bin
_LINEAR.update(dict.fromkeys(("brightness", "color", "contrast", "sharpness"), 0.9))
_GRAY = (0.2989, 0.587, 0.114)


def _posterize_bits(k: int) -> int:
    return 8 - round(k / ((BINS - 1) / 4))


def magnitude_value(op: str, m: float, height: int, width: int) -> float:
    """Unsigned magnitude of ``op`` at bin ``m`` (0..30, fractional allowed) for an H x W image.

    Shear: the shear factor (torchvision's angle is ``degrees(atan(value))``); translate: pixels
    (truncated to an integer when applied); rotate: degrees; brightness/color/contrast/
    sharpness: the factor minus 1; posterize: bits kept (truncated when applied); solarize:
    the threshold; 0 for the others.
    """
    t = m / (BINS - 1)
    if op in _LINEAR:
        return _LINEAR[op] * t
    if op in ("translate_x", "translate_y"):
        return 150.0 / 331.0 * (width if op == "translate_x" else height) * t
    if op == "posterize":
        lo, hi = _posterize_bits(math.floor(m)), _posterize_bits(math.ceil(m))
        return float(lo + (hi - lo) * (m - math.floor(m)))
    if op == "solarize":
        return 1.0 - t
    return 0.0


def _warp(x: Tensor, inv: Tensor, off: Tensor) -> Tensor:
    """Bilinear warp, zeros outside: output pixel p samples ``inv @ p + off``.

    ``x [N, C, H, W]``, ``inv [N, 2, 2]``, ``off [N, 2]``; coordinates ``(x, y)`` in pixels from
    the image centre, pixel centres at half-integers (torchvision's ``_gen_affine_grid``).
    """
    h, w = x.shape[-2:]
    xs = torch.arange(w, device=x.device, dtype=x.dtype) + 0.5 - w / 2
    ys = torch.arange(h, device=x.device, dtype=x.dtype) + 0.5 - h / 2
    base = torch.stack(torch.meshgrid(xs, ys, indexing="xy"), dim=-1)  # [H, W, 2]
    src = torch.einsum("nij,hwj->nhwi", inv, base) + off[:, None, None, :]
    grid = src / torch.tensor([w / 2, h / 2], device=x.device, dtype=x.dtype)
    return F.grid_sample(x, grid, mode="bilinear", padding_mode="zeros", align_corners=False)


def _eye(v: Tensor) -> Tensor:
    return torch.eye(2, device=v.device, dtype=v.dtype).repeat(len(v), 1, 1)


def _shear(x: Tensor, v: Tensor, axis: int) -> Tensor:
    """Shear by factor ``v [N]`` about the top-left corner: x_src = x + v y (axis 0) or y_src =
    y + v x (axis 1), in pixels from the top-left corner (torchvision's ``center=[0, 0]``)."""
    inv = _eye(v)
    inv[:, axis, 1 - axis] = v
    corner = -torch.tensor([x.shape[-1] / 2, x.shape[-2] / 2], device=x.device, dtype=x.dtype)
    return _warp(x, inv, corner - inv @ corner)


def _translate(x: Tensor, v: Tensor, axis: int) -> Tensor:
    """Shift by ``int(v)`` pixels along x (axis 0) or y (axis 1); positive: right or down."""
    off = torch.zeros(len(v), 2, device=x.device, dtype=x.dtype)
    off[:, axis] = -v.trunc()
    return _warp(x, _eye(v), off)


def _rotate(x: Tensor, v: Tensor) -> Tensor:
    """Rotate by ``v [N]`` degrees counter-clockwise (as seen, y down) about the centre."""
    a = torch.deg2rad(v)
    c, s = torch.cos(a), torch.sin(a)
    inv = torch.stack([torch.stack([c, -s], -1), torch.stack([s, c], -1)], -2)
    return _warp(x, inv, torch.zeros(len(v), 2, device=x.device, dtype=x.dtype))


def _gray(x: Tensor) -> Tensor:
    """``[N, 3, H, W]`` -> luma ``[N, 1, H, W]`` with torchvision's weights."""
    return cast(Tensor, sum(w * x[:, i : i + 1] for i, w in enumerate(_GRAY)))  # never the 0


def _blend(x: Tensor, other: Tensor, factor: Tensor) -> Tensor:
    """``factor x + (1 - factor) other``, clamped to [0, 1]; ``factor [N]``."""
    f = factor.view(-1, 1, 1, 1)
    return (f * x + (1 - f) * other).clamp(0, 1)


def _sharpness(x: Tensor, f: Tensor) -> Tensor:
    """Blend with the 3x3 ``[[1,1,1],[1,5,1],[1,1,1]] / 13`` smoothed image (border kept)."""
    if x.shape[-1] <= 2 or x.shape[-2] <= 2:
        return x
    kernel = torch.ones(3, 3, device=x.device, dtype=x.dtype)
    kernel[1, 1] = 5.0
    kernel = (kernel / kernel.sum()).expand(x.shape[1], 1, 3, 3)
    blurred = x.clone()
    blurred[..., 1:-1, 1:-1] = F.conv2d(x, kernel, groups=x.shape[1])
    return _blend(x, blurred, f)


def _to8(x: Tensor) -> Tensor:
    return (x * 255).round().clamp(0, 255).long()


def _posterize(x: Tensor, bits: Tensor) -> Tensor:
    """Keep the top ``int(bits)`` bits of each 8-bit value."""
    step = (2 ** (8 - bits.trunc())).view(-1, 1, 1, 1)
    return torch.div(_to8(x), step, rounding_mode="floor") * step / 255


def _auto_contrast(x: Tensor) -> Tensor:
    """Stretch each channel's [min, max] to [0, 1] (a constant channel is left as it is)."""
    lo, hi = x.amin((-2, -1), keepdim=True), x.amax((-2, -1), keepdim=True)
    flat = hi <= lo
    scale = torch.where(flat, torch.ones_like(hi), 1 / (hi - lo).where(~flat, 1))
    return ((x - torch.where(flat, 0, lo)) * scale).clamp(0, 1)


def _equalize(x: Tensor) -> Tensor:
    """Per-channel histogram equalisation of the 8-bit values (torchvision's ``_scale_channel``).

    The step is the pixel count outside the highest occupied bin over 255 (floor); a channel
    with step 0 is left as it is; value k maps to ``(cumhist[k - 1] + step // 2) // step``.
    """
    n, c, h, w = x.shape
    v = _to8(x).view(n, c, h * w)
    hist = torch.zeros(n, c, 256, device=x.device, dtype=torch.long).scatter_add_(
        -1, v, torch.ones_like(v)
    )
    top = hist.gather(-1, v.amax(-1, keepdim=True))
    step = torch.div(h * w - top, 255, rounding_mode="floor")
    lut = torch.div(hist.cumsum(-1) + step // 2, step.clamp(min=1), rounding_mode="floor")
    lut = F.pad(lut, (1, 0))[..., :-1].clamp(0, 255)
    out = torch.where(step == 0, v, lut.gather(-1, v))
    return out.view(n, c, h, w).to(x.dtype) / 255


_KERNELS: dict[str, Callable[[Tensor, Tensor], Tensor]] = {
    "identity": lambda x, v: x,
    "shear_x": lambda x, v: _shear(x, v, 0),
    "shear_y": lambda x, v: _shear(x, v, 1),
    "translate_x": lambda x, v: _translate(x, v, 0),
    "translate_y": lambda x, v: _translate(x, v, 1),
    "rotate": _rotate,
    "brightness": lambda x, v: (x * (1 + v).view(-1, 1, 1, 1)).clamp(0, 1),  # blend with black
    "color": lambda x, v: _blend(x, _gray(x), 1 + v),
    "contrast": lambda x, v: _blend(x, _gray(x).mean((-3, -2, -1), keepdim=True), 1 + v),
    "sharpness": lambda x, v: _sharpness(x, 1 + v),
    "posterize": _posterize,
    "solarize": lambda x, v: torch.where(x >= v.view(-1, 1, 1, 1), 1 - x, x),
    "auto_contrast": lambda x, v: _auto_contrast(x),
    "equalize": lambda x, v: _equalize(x),
}


def apply_op(x: Tensor, op: str, value: Tensor | float) -> Tensor:
    """Float ``[N, 3, H, W]`` -> ``op`` applied with signed ``value`` (scalar or ``[N]``)."""
    v = torch.as_tensor(value, device=x.device, dtype=x.dtype).reshape(-1).expand(len(x))
    return _KERNELS[op](x, v)


class RandAugment(nn.Module):
    """Float ``[B, 3, H, W]`` in [0, 1] -> the same, ``num_ops`` random operations per image.

    ``magnitude``: the bin (0 to 30, fractional allowed) of torchvision's 31.
    """

    def __init__(self, num_ops: int = 3, magnitude: float = 9.0) -> None:
        super().__init__()
        self.num_ops, self.magnitude = num_ops, float(magnitude)

    def draw(self, n: int) -> list[list[tuple[int, float]]]:
        """Per image, per round: ``(index in OPS, sign)``, in torchvision's draw order."""
        out = []
        for _ in range(n):
            rounds = []
            for _ in range(self.num_ops):
                k = int(torch.randint(len(OPS), (1,)).item())
                flip = OPS[k] in SIGNED and bool(torch.randint(2, (1,)).item())
                rounds.append((k, -1.0 if flip else 1.0))
            out.append(rounds)
        return out

    def forward(self, x: Tensor) -> Tensor:
        h, w = x.shape[-2:]
        draws = self.draw(len(x))
        for r in range(self.num_ops):
            groups: dict[int, list[int]] = {}
            for i, rounds in enumerate(draws):
                groups.setdefault(rounds[r][0], []).append(i)
            x = x.clone()
            for k, images in groups.items():
                if OPS[k] == "identity":
                    continue
                size = magnitude_value(OPS[k], self.magnitude, h, w)
                value = torch.tensor([draws[i][r][1] * size for i in images], dtype=x.dtype)
                idx = torch.tensor(images, device=x.device)
                x[idx] = apply_op(x[idx], OPS[k], value.to(x.device))
        return x
