"""The model against the published reference descriptors, and its fast paths."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from megaloc_sfm import MegaLoc
from megaloc_sfm.models.salad import matching_probs

CASES = ["real_322x322_b2", "real_308x224_b1", "real_300x400_b1"]


@pytest.fixture(scope="module")
def reference(data_dir):
    return np.load(data_dir / "reference" / "megaloc_reference_public.npz")


@pytest.fixture(scope="module")
def naive_model(fill_rule_model):
    model = MegaLoc(fused=False).eval()
    model.load_state_dict(fill_rule_model.state_dict())
    return model


def test_state_dict_matches_published_layout(data_dir):
    layout = json.loads((data_dir / "reference" / "megaloc_state_dict_keys.json").read_text())
    with torch.device("meta"):
        sd = MegaLoc().state_dict()
    assert [(k, list(v.shape)) for k, v in sd.items()] == [
        (t["name"], t["shape"]) for t in layout["tensors"]
    ]
    assert sum(v.numel() for v in sd.values()) == layout["num_parameters"]


@pytest.mark.parametrize("case", CASES)
def test_reference_descriptors(fill_rule_model, naive_model, reference, case):
    x = torch.from_numpy(reference[f"{case}__input"])
    expected = reference[f"{case}__descriptor"]
    with torch.inference_mode():
        fast = fill_rule_model(x).numpy()
        naive = naive_model(x).numpy()
    assert fast.shape == expected.shape == (x.shape[0], 8448)
    assert np.abs(fast - expected).max() < 1e-5
    assert np.abs(naive - expected).max() < 1e-5
    np.testing.assert_allclose(np.linalg.norm(fast, axis=1), 1.0, atol=1e-5)


def test_descriptors_depend_on_the_image(fill_rule_model, reference):
    with torch.inference_mode():
        d = fill_rule_model(torch.from_numpy(reference["real_322x322_b2__input"]))
    cos = float(d[0] @ d[1])
    assert 0.5 < cos < 0.95  # the reference README gives 0.82 for these two photos


def test_batch_is_independent(fill_rule_model, reference):
    x = torch.from_numpy(reference["real_322x322_b2__input"])
    with torch.inference_mode():
        both = fill_rule_model(x)
        one = fill_rule_model(x[1:])
    assert torch.allclose(both[1:], one, atol=1e-5)


def test_bfloat16_autocast_close_to_float32(fill_rule_model, reference):
    x = torch.from_numpy(reference["real_322x322_b2__input"])
    with torch.inference_mode():
        ref = fill_rule_model(x)
        with torch.autocast("cpu", dtype=torch.bfloat16):
            low = fill_rule_model(x).float()
    cos = torch.nn.functional.cosine_similarity(ref, low, dim=-1)
    assert cos.min() > 0.99


@pytest.mark.parametrize("size", [(112, 112), (98, 126), (40, 300)])
def test_too_small_inputs_raise_a_clear_error(fill_rule_model, size):
    with pytest.raises(ValueError, match="at least 65 patches"):
        fill_rule_model(torch.zeros(1, 3, *size))


def test_smallest_accepted_input(fill_rule_model):
    # 5 x 13 = 65 patches: exactly the minimum.
    with torch.inference_mode():
        d = fill_rule_model(torch.randn(1, 3, 70, 182))
    assert torch.isfinite(d).all() and d.shape == (1, 8448)


def test_sinkhorn_marginals():
    g = torch.Generator().manual_seed(0)
    scores = torch.randn(2, 4, 10, generator=g)
    p = matching_probs(scores, torch.tensor(1.0), iters=50)
    # Each feature's mass (clusters + dustbin) is 1 once converged; clusters alone take less.
    assert p.shape == (2, 4, 10)
    assert (p.sum(1) <= 1 + 1e-4).all()
    assert torch.allclose(p.sum(2), torch.full((2, 4), 1.0), atol=1e-3)
