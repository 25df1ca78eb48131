"""The loss, the schedule, the frozen/trained split and the per-sub-batch backward."""

from __future__ import annotations

import copy
import itertools

import pytest
import torch
import torch.nn.functional as F

from megaloc_sfm.train.loop import accumulate_step, coerce_numbers, default_conf, lr_factor
from megaloc_sfm.train.losses import MultiSimilarity, make_labels
from megaloc_sfm.train.trainable import forward_train, set_dropout, set_trainable


def test_multi_similarity_loss_and_mined_fraction():
    loss_fn = MultiSimilarity()
    labels = make_labels(3, 4)
    assert labels.tolist() == [0] * 4 + [1] * 4 + [2] * 4
    g = torch.Generator().manual_seed(0)
    centres = F.normalize(torch.randn(3, 32, generator=g), dim=1)
    tight = F.normalize(centres[labels] + 0.01 * torch.randn(12, 32, generator=g), dim=1)
    loose = F.normalize(torch.randn(12, 32, generator=g), dim=1)
    easy, hard = loss_fn(tight, labels), loss_fn(loose, labels)
    assert hard.loss > easy.loss >= 0
    assert 0 <= easy.mined_fraction < hard.mined_fraction <= 1
    # alpha=1, beta=50, base=0: the pytorch-metric-learning formula by hand on the mined pairs
    from pytorch_metric_learning import losses, miners

    pairs = miners.MultiSimilarityMiner(epsilon=0.1)(loose, labels)
    ref = losses.MultiSimilarityLoss(alpha=1, beta=50, base=0)(loose, labels, pairs)
    assert torch.allclose(hard.loss, ref)


def test_missing_metric_learning_package_is_one_line_saying_what_to_install(monkeypatch):
    from megaloc_sfm.errors import UserError

    monkeypatch.setitem(__import__("sys").modules, "pytorch_metric_learning", None)
    with pytest.raises(UserError, match=r"pip install 'megaloc_sfm\[train\]'"):
        MultiSimilarity()


def test_lr_schedule_and_number_coercion():
    tc = dict(default_conf["train"], iterations=100, warmup=10, min_lr_ratio=0.1)
    f = [lr_factor(s, dict(tc, schedule="cosine")) for s in range(100)]
    assert f[0] == pytest.approx(0.1) and f[9] == pytest.approx(1.0)
    assert all(a >= b for a, b in itertools.pairwise(f[9:])) and f[-1] > 0.1 - 1e-9
    lin = [lr_factor(s, dict(tc, schedule="linear")) for s in (10, 55, 100)]
    assert lin == pytest.approx([1.0, 0.55, 0.1])
    conf = coerce_numbers({"train": {"lr": "1e-4", "iterations": "5"}}, default_conf)
    assert conf["train"] == {"lr": 1e-4, "iterations": 5}


class Tiny(torch.nn.Module):
    def __init__(self) -> None:
        super().__init__()
        self.a = torch.nn.Linear(12, 16)
        self.b = torch.nn.Linear(16, 8)

    def forward(self, x):
        return F.normalize(self.b(torch.tanh(self.a(x))), dim=-1)


def _grads(model):
    return {n: p.grad.clone() for n, p in model.named_parameters() if p.grad is not None}


def test_accumulated_gradient_equals_summed_loss_tiny():
    torch.manual_seed(0)
    model, loss_fn = Tiny().double(), MultiSimilarity()
    labels = make_labels(3, 4)
    batches = [(torch.randn(12, 12, dtype=torch.float64), labels) for _ in range(3)]
    stats = accumulate_step(model, batches, loss_fn)
    accumulated = _grads(model)
    model.zero_grad()
    total = sum(loss_fn(model(x), y).loss for x, y in batches)
    total.backward()
    summed = _grads(model)
    assert total.item() == pytest.approx(sum(s[0] for s in stats))
    for name in summed:
        assert torch.allclose(accumulated[name], summed[name], rtol=1e-10, atol=1e-12), name
    assert all(g.abs().sum() > 0 for g in summed.values())


def test_megaloc_split_forward_and_accumulation(fill_rule_model):
    model = copy.deepcopy(fill_rule_model)
    names = set_trainable(model, blocks=4)
    assert all(
        n.startswith(
            (
                "backbone.blocks.8.",
                "backbone.blocks.9.",
                "backbone.blocks.10.",
                "backbone.blocks.11.",
                "aggregator.",
            )
        )
        for n in names
    )
    assert "aggregator.linear.weight" in names and "aggregator.agg.dust_bin" in names
    assert "backbone.blocks.7.mlp.fc1.weight" not in names and "backbone.norm.weight" not in names
    assert "backbone.pos_embed" not in names and "backbone.patch_embed.proj.weight" not in names
    g = torch.Generator().manual_seed(0)
    x = torch.randn(8, 3, 126, 126, generator=g)
    with torch.no_grad():
        ref = model(x)
    labels = make_labels(2, 2)
    batches = [(x[:4], labels), (x[4:], labels)]
    fwd = lambda im: forward_train(model, im)  # noqa: E731
    out = fwd(x[:4])
    assert torch.allclose(out, ref[:4], atol=1e-5)
    # autograd recorded nothing in the frozen prefix: the graph starts at block 8
    assert model.backbone.blocks[0].attn.qkv.weight.grad is None
    model.zero_grad(set_to_none=True)
    accumulate_step(fwd, batches, MultiSimilarity())
    accumulated = _grads(model)
    assert set(accumulated) == set(names)
    model.zero_grad(set_to_none=True)
    loss_fn = MultiSimilarity()
    (loss_fn(fwd(x[:4]), labels).loss + loss_fn(fwd(x[4:]), labels).loss).backward()
    summed = _grads(model)
    for name, grad in summed.items():
        scale = grad.abs().max().clamp_min(1e-12)
        assert (accumulated[name] - grad).abs().max() / scale < 1e-4, name
    assert summed["backbone.blocks.8.attn.qkv.weight"].abs().sum() > 0


@torch.no_grad()
def test_salad_dropout_acts_in_training_only(fill_rule_model):
    """SALAD's two dropout layers (0.3, as the reference trains) change train-mode outputs,
    not eval-mode ones, and add no tensor to the checkpoint."""
    model = copy.deepcopy(fill_rule_model)
    assert set(model.state_dict()) == set(fill_rule_model.state_dict())
    x = torch.randn(2, 3, 126, 126, generator=torch.Generator().manual_seed(3))
    ref = model(x)  # eval mode
    assert set_dropout(model, 0.3) == 2
    model.train()
    torch.manual_seed(0)
    a = model(x)
    torch.manual_seed(0)
    assert torch.equal(a, model(x))  # seeded
    assert not torch.allclose(a, ref, atol=1e-3)
    set_dropout(model, 0.0)
    assert torch.allclose(model(x), ref, atol=1e-5)
    model.eval()
    set_dropout(model, 0.3)
    assert torch.allclose(model(x), ref, atol=1e-6)


def test_easy_batch_mines_nothing_and_still_backpropagates():
    labels = make_labels(2, 4)
    x = torch.zeros(8, 8)
    x[:4, 0], x[4:, 1] = 1.0, 1.0
    x.requires_grad_(True)
    out = MultiSimilarity()(x, labels)
    assert out.mined_fraction == 0.0 and out.loss.item() == 0.0
    out.loss.backward()  # connected to the graph: no error, zero gradient
    assert x.grad is not None and x.grad.abs().sum() == 0


def test_augmentation_is_seeded_and_normalises():
    from megaloc_sfm.train.augment import TrainTransform

    t = TrainTransform()
    images = (torch.rand(3, 3, 48, 48, generator=torch.Generator().manual_seed(1)) * 255).byte()
    torch.manual_seed(7)
    a = t(images)
    torch.manual_seed(7)
    b = t(images)
    assert torch.equal(a, b)
    assert not torch.equal(a, t(images))  # a fresh draw differs
    plain = TrainTransform(enabled=False)(images)
    mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
    assert torch.allclose(plain, (images.float() / 255 - mean) / std)


def test_mined_fraction_of_a_handmade_batch():
    """2 places x 2 images on a circle (cosine = cos of the angle between them):
    a1 0°, a2 60° (place 0), b1 90°, b2 200° (place 1). With epsilon 0.1 the miner keeps a
    positive pair (anchor, p) when s(p) - 0.1 < the anchor's hardest negative, and a
    negative pair (anchor, n) when s(n) + 0.1 > the anchor's easiest positive:

    a1: pos a2 0.5; negs b1 0, b2 -0.94      -> none
    a2: pos a1 0.5; negs b1 0.87, b2 -0.77   -> (a2, a1), (a2, b1)
    b1: pos b2 -0.34; negs a1 0, a2 0.87     -> (b1, b2), (b1, a1), (b1, a2)
    b2: pos b1 -0.34; negs a1 -0.94, a2 -0.77 -> none

    5 pairs mined of the 4 x 3 = 12 ordered pairs of distinct images (4 positive, 8 negative).
    """
    import math

    angles = torch.tensor([0.0, 60.0, 90.0, 200.0]) * math.pi / 180
    x = torch.stack([angles.cos(), angles.sin()], dim=1)
    out = MultiSimilarity()(x, make_labels(2, 2))
    assert out.mined_fraction == pytest.approx(5 / 12)
    # 3 places x 3 images at one point each (all positives easy, all negatives -1 or -0.5):
    # nothing is mined
    pts = torch.tensor([[1.0, 0.0], [-0.5, 0.866], [-0.5, -0.866]]).repeat_interleave(3, dim=0)
    assert MultiSimilarity()(pts, make_labels(3, 3)).mined_fraction == 0.0
