"""RandAugment with torchvision's semantics: each operation by hand, the magnitudes, the draws."""

from __future__ import annotations

import math
from collections import Counter

import pytest
import torch

from megaloc_sfm.train.augment import POLICY, TrainTransform
from megaloc_sfm.train.randaugment import OPS, SIGNED, RandAugment, apply_op, magnitude_value

M = 9  # GSV-Cities: torchvision's default magnitude


def _const(rgb, h=4, w=4):
    return torch.tensor(rgb, dtype=torch.float32).view(1, 3, 1, 1).expand(1, 3, h, w).clone()


def _gray_image(values):
    """``[H, W]`` values -> ``[1, 3, H, W]`` with equal channels."""
    v = torch.as_tensor(values, dtype=torch.float32)
    return v.expand(1, 3, *v.shape).clone()


def _value(op, h=8, w=8, sign=1.0):
    return sign * magnitude_value(op, M, h, w)


def test_fourteen_operations_in_torchvision_order():
    assert len(POLICY) == len(OPS) == 14
    assert OPS[0] == "identity" and OPS[-1] == "equalize"
    assert set(SIGNED) == set(OPS[1:10])  # shears, translates, rotate and the four blends


def test_magnitude_table_is_torchvision_s():
    h, w = 224, 160
    tv = {
        "shear_x": torch.linspace(0.0, 0.3, 31),
        "shear_y": torch.linspace(0.0, 0.3, 31),
        "translate_x": torch.linspace(0.0, 150.0 / 331.0 * w, 31),
        "translate_y": torch.linspace(0.0, 150.0 / 331.0 * h, 31),
        "rotate": torch.linspace(0.0, 30.0, 31),
        "brightness": torch.linspace(0.0, 0.9, 31),
        "color": torch.linspace(0.0, 0.9, 31),
        "contrast": torch.linspace(0.0, 0.9, 31),
        "sharpness": torch.linspace(0.0, 0.9, 31),
        "posterize": 8 - (torch.arange(31) / ((31 - 1) / 4)).round(),
        "solarize": torch.linspace(1.0, 0.0, 31),  # linspace(255, 0) on uint8
    }
    for op in OPS:
        got = torch.tensor([magnitude_value(op, k, h, w) for k in range(31)], dtype=torch.float32)
        want = tv.get(op, torch.zeros(31))
        assert torch.allclose(got, want.float(), rtol=1e-6, atol=1e-6), op
    # at magnitude 9 (224 px): the values the hand checks below use
    assert magnitude_value("brightness", 9, 224, 224) == pytest.approx(0.27)
    assert magnitude_value("posterize", 9, 224, 224) == 7
    assert magnitude_value("solarize", 9, 224, 224) == pytest.approx(0.7)
    assert magnitude_value("rotate", 9, 224, 224) == pytest.approx(9.0)
    assert int(magnitude_value("translate_x", 9, 224, 224)) == int(150 / 331 * 224 * 9 / 30) == 30
    # torchvision's shear angle degrees(atan(v)) gives back the factor v
    assert math.tan(math.radians(math.degrees(math.atan(0.09)))) == pytest.approx(0.09)
    # a fractional magnitude interpolates linearly between bins
    for op in OPS:
        mid = magnitude_value(op, 9.5, h, w)
        ends = magnitude_value(op, 9, h, w), magnitude_value(op, 10, h, w)
        assert mid == pytest.approx(sum(ends) / 2), op
    assert magnitude_value("posterize", 3.5, h, w) == 7.5  # bins 3 and 4: 8 and 7 bits


def test_identity_leaves_the_image_unchanged():
    x = torch.rand(2, 3, 9, 7, generator=torch.Generator().manual_seed(0))
    assert torch.equal(apply_op(x, "identity", 0.0), x)


def test_brightness_blends_with_black_both_ways():
    x = _const([0.4, 0.4, 0.4])
    assert torch.allclose(apply_op(x, "brightness", _value("brightness")), x * 0 + 0.508)
    assert torch.allclose(apply_op(x, "brightness", _value("brightness", sign=-1)), x * 0 + 0.292)
    assert torch.equal(
        apply_op(_const([0.9] * 3), "brightness", 0.27), _const([1.0] * 3)
    )  # clamped


def test_color_blends_with_the_grayscale_image():
    x = _const([0.6, 0.4, 0.2])
    g = 0.2989 * 0.6 + 0.587 * 0.4 + 0.114 * 0.2  # 0.43694
    up = apply_op(x, "color", 0.27)[0, :, 0, 0]
    down = apply_op(x, "color", -0.27)[0, :, 0, 0]
    assert torch.allclose(up, torch.tensor([0.6440262, 0.3900262, 0.1360262]))
    assert torch.allclose(down, torch.tensor([0.5559738, 0.4099738, 0.2639738]))
    assert torch.allclose(up, 1.27 * x[0, :, 0, 0] - 0.27 * g)


def test_contrast_blends_with_the_grayscale_mean():
    x = _gray_image([[0.2, 0.6]])  # grayscale mean 0.4 * 0.9999 (the weights sum to 0.9999)
    up = apply_op(x, "contrast", 0.27)[0, 0, 0]
    down = apply_op(x, "contrast", -0.27)[0, 0, 0]
    assert torch.allclose(up, torch.tensor([0.1460108, 0.6540108]))
    assert torch.allclose(down, torch.tensor([0.2539892, 0.5459892]))


def test_sharpness_blends_with_the_smoothed_image_and_keeps_the_border():
    v = torch.full((5, 5), 0.2)
    v[2, 2] = 0.5
    for f in (1.27, 0.73):
        out = apply_op(_gray_image(v), "sharpness", f - 1)[0, 0]
        centre = f * 0.5 + (1 - f) * (8 * 0.2 + 5 * 0.5) / 13
        ring = f * 0.2 + (1 - f) * (12 * 0.2 + 0.5) / 13
        assert out[2, 2].item() == pytest.approx(centre, abs=1e-6)
        assert out[1, 1].item() == pytest.approx(ring, abs=1e-6)
        assert out[1, 2].item() == pytest.approx(ring, abs=1e-6)
        border = torch.ones(5, 5, dtype=torch.bool)
        border[1:-1, 1:-1] = False
        assert torch.allclose(out[border], torch.tensor(0.2))
    assert torch.allclose(apply_op(_gray_image(v[:2]), "sharpness", 0.27), _gray_image(v[:2]))


def test_posterize_keeps_7_bits_at_magnitude_9():
    x = _gray_image([[0, 3, 128, 255]]) / 255
    out = apply_op(x, "posterize", _value("posterize"))
    assert torch.allclose(out * 255, _gray_image([[0, 2, 128, 254]]))
    assert torch.allclose(apply_op(x, "posterize", 4.0) * 255, _gray_image([[0, 0, 128, 240]]))


def test_solarize_inverts_from_0_7_at_magnitude_9():
    x = _gray_image([[0, 178, 179, 255]]) / 255
    out = apply_op(x, "solarize", _value("solarize"))
    assert torch.allclose(out * 255, _gray_image([[0, 178, 76, 0]]), atol=1e-4)


def test_auto_contrast_stretches_each_channel():
    x = torch.zeros(1, 3, 1, 3)
    x[0, 0, 0] = torch.tensor([0.2, 0.6, 0.6])
    x[0, 1, 0] = torch.tensor([0.1, 0.3, 0.5])
    x[0, 2, 0] = 0.4  # constant: left as it is
    out = apply_op(x, "auto_contrast", 0.0)[0, :, 0]
    want = torch.tensor([[0.0, 1.0, 1.0], [0.0, 0.5, 1.0], [0.4, 0.4, 0.4]])
    assert torch.allclose(out, want, atol=1e-6)


def test_equalize_by_hand():
    v = torch.full((32, 32), 10.0)  # 512 pixels at 10, 256 at 100, 256 at 200
    v[16:24] = 100.0
    v[24:] = 200.0
    # step = (1024 - 256) // 255 = 3; 10 -> (0 + 1) // 3, 100 -> (512 + 1) // 3, 200 -> 256
    out = apply_op(_gray_image(v) / 255, "equalize", 0.0) * 255
    want = v.clone()
    want[v == 10], want[v == 100], want[v == 200] = 0, 171, 255
    assert torch.allclose(out, _gray_image(want), atol=1e-4)
    small = _gray_image([[10, 100], [200, 200]]) / 255  # step 0: unchanged
    assert torch.allclose(apply_op(small, "equalize", 0.0), small)


def _dot(h, w, row, col):
    x = torch.zeros(1, 3, h, w)
    x[..., row, col] = 1.0
    return x


def test_translate_moves_by_30_pixels_on_224():
    x = _dot(224, 224, 100, 50)
    shift = magnitude_value("translate_x", M, 224, 224)  # 30.45: int() gives 30
    for op, sign, row, col in [
        ("translate_x", 1, 100, 80),
        ("translate_x", -1, 100, 20),
        ("translate_y", 1, 130, 50),
        ("translate_y", -1, 70, 50),
    ]:
        # float32 grid arithmetic leaves ~4e-6 on the neighbour (as in torchvision's kernel)
        assert torch.allclose(apply_op(x, op, sign * shift), _dot(224, 224, row, col), atol=1e-5)


def test_shear_about_the_top_left_corner():
    # output (u, v) samples input (u + s v, v) for shear_x, (u, v + s u) for shear_y, with u, v
    # from the top-left corner (pixel centres at +0.5): s = 0.4 moves row 2 (v = 2.5) by -1
    dot = _dot(12, 12, 2, 10)
    assert torch.allclose(apply_op(dot, "shear_x", 0.4), _dot(12, 12, 2, 9), atol=1e-5)
    dot = _dot(12, 12, 10, 2)
    assert torch.allclose(apply_op(dot, "shear_y", 0.4), _dot(12, 12, 9, 2), atol=1e-5)
    # a ramp is reproduced exactly by bilinear sampling: check the formula at magnitude 9
    w = 32
    u = torch.arange(w) + 0.5
    s = magnitude_value("shear_x", M, w, w)
    out = apply_op(_gray_image(u.expand(w, w) / w), "shear_x", s)[0, 0]
    src = u[None, :] + s * u[:, None]  # [row v, column u]
    inside = src <= w - 0.5
    assert inside.sum() > w * w / 2
    assert torch.allclose(out[inside], (src / w)[inside], atol=1e-5)
    out = apply_op(_gray_image(u[:, None].expand(w, w) / w), "shear_y", -s)[0, 0]
    src = u[:, None] - s * u[None, :]
    inside = src >= 0.5
    assert torch.allclose(out[inside], (src / w)[inside], atol=1e-5)


def test_rotate_counter_clockwise_about_the_centre():
    # 90 degrees maps pixel centres to pixel centres: (x, y) = (2.5, -0.5) from the centre
    # (column 10, row 7 of 16) goes to (-0.5, -2.5) (column 7, row 5): right of centre -> above
    dot = _dot(16, 16, 7, 10)
    assert torch.allclose(apply_op(dot, "rotate", 90.0), _dot(16, 16, 5, 7), atol=1e-5)
    w = 32
    c = torch.arange(w) + 0.5 - w / 2
    ramp = _gray_image((c.expand(w, w) + w / 2) / w)  # x from the centre, shifted into [0, 1]
    a = math.radians(magnitude_value("rotate", M, w, w))
    for sign in (1, -1):
        out = apply_op(ramp, "rotate", sign * math.degrees(a))[0, 0]
        xs = math.cos(a) * c[None, :] - sign * math.sin(a) * c[:, None]
        ys = sign * math.sin(a) * c[None, :] + math.cos(a) * c[:, None]
        inside = (xs.abs() <= w / 2 - 0.5) & (ys.abs() <= w / 2 - 0.5)
        assert torch.allclose(out[inside], ((xs + w / 2) / w)[inside], atol=1e-5)


def test_every_operation_keeps_shape_and_range():
    x = torch.rand(3, 3, 10, 12, generator=torch.Generator().manual_seed(2))
    for op in OPS:
        for sign in (1.0, -1.0):
            out = apply_op(x, op, sign * magnitude_value(op, M, 10, 12))
            assert out.shape == x.shape and out.dtype == x.dtype, op
            assert out.min() >= 0 and out.max() <= 1, op


def test_draws_cover_all_ops_and_both_signs():
    torch.manual_seed(0)
    draws = [d for rounds in RandAugment(num_ops=3).draw(700) for d in rounds]
    counts = Counter(k for k, _ in draws)
    assert sorted(counts) == list(range(14))
    assert all(100 < n < 200 for n in counts.values())  # 2100 / 14 = 150 each
    for k in range(14):
        signs = {s for kk, s in draws if kk == k}
        assert signs == ({1.0, -1.0} if OPS[k] in SIGNED else {1.0}), OPS[k]


def test_draw_order_is_torchvision_s():
    torch.manual_seed(5)
    got = RandAugment(num_ops=4).draw(3)
    torch.manual_seed(5)
    want = []
    for _ in range(3):
        rounds = []
        for _ in range(4):
            k = int(torch.randint(14, (1,)))
            flip = OPS[k] in SIGNED and bool(torch.randint(2, (1,)))
            rounds.append((k, -1.0 if flip else 1.0))
        want.append(rounds)
    assert got == want


def test_seeded_reproducibility_and_batching_equals_one_by_one():
    images = (torch.rand(6, 3, 32, 32, generator=torch.Generator().manual_seed(1)) * 255).byte()
    t = TrainTransform()
    torch.manual_seed(3)
    a = t(images)
    torch.manual_seed(3)
    assert torch.equal(a, t(images))
    torch.manual_seed(4)
    assert not torch.equal(a, t(images))
    ra, x = RandAugment(), images.float() / 255
    torch.manual_seed(3)
    draws = ra.draw(len(x))
    one = []
    for i, rounds in enumerate(draws):
        y = x[i : i + 1]
        for k, sign in rounds:
            y = apply_op(y, OPS[k], sign * magnitude_value(OPS[k], 9.0, 32, 32))
        one.append(y)
    torch.manual_seed(3)
    assert torch.allclose(ra(x), torch.cat(one), atol=1e-6)
    t.eval()
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.allclose(t(images), (images.float() / 255 - mean) / std)  # eval: no augmentation


def test_colour_ops_go_both_ways_over_many_draws():
    # the old kornia policy applied a fixed factor 0.64 at magnitude 9: never brighter
    x = _const([0.6, 0.4, 0.2], 6, 6).expand(400, 3, 6, 6)
    g = 0.2989 * 0.6 + 0.587 * 0.4 + 0.114 * 0.2
    torch.manual_seed(0)
    out = RandAugment(num_ops=1, magnitude=9)(x)[:, :, 0, 0]
    rgb = x[0, :, 0, 0]

    def count(want):
        return int(torch.isclose(out, want.expand_as(out), atol=1e-6).all(1).sum())

    assert count(1.27 * rgb) > 0 and count(0.73 * rgb) > 0  # brightness up and down
    assert count(1.27 * rgb - 0.27 * g) > 0 and count(0.73 * rgb + 0.27 * g) > 0  # colour/contrast
