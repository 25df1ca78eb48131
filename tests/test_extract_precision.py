"""bf16 extraction casts the Linear / Conv2d weights once (not on every batch, as autocast would):
the descriptors are bit-identical to autocast's, the other tensors stay float32."""

from __future__ import annotations

import copy
import shutil
from pathlib import Path

import numpy as np
import torch

from megaloc_sfm.extract import get_conf, run
from megaloc_sfm.extract_env import autocast_for, cast_for_autocast
from megaloc_sfm.io.h5 import read_descriptors


def test_cast_once_gives_autocasts_descriptors(fill_rule_model):
    cast = cast_for_autocast(copy.deepcopy(fill_rule_model), "bf16")
    assert cast.aggregator.linear.weight.dtype == torch.bfloat16
    assert cast.backbone.patch_embed.proj.weight.dtype == torch.bfloat16
    assert cast.aggregator.agg.score[0].weight.dtype == torch.bfloat16
    assert cast.backbone.norm.weight.dtype == torch.float32  # LayerNorm: float32 under autocast
    assert cast.backbone.blocks[0].ls1.gamma.dtype == torch.float32
    assert cast.backbone.pos_embed.dtype == torch.float32
    assert cast_for_autocast(fill_rule_model, "fp32") is fill_rule_model
    assert fill_rule_model.aggregator.linear.weight.dtype == torch.float32
    x = torch.rand(2, 3, 126, 154, generator=torch.Generator().manual_seed(0))
    with torch.inference_mode(), autocast_for("bf16", torch.device("cpu")):
        assert torch.equal(cast(x).float(), fill_rule_model(x).float())


def test_bf16_extraction_matches_autocast_of_the_float32_model(
    tmp_path: Path, data_dir: Path, fill_rule_weights: Path, fill_rule_model
):
    images = tmp_path / "images"
    images.mkdir()
    for name in sorted((data_dir / "lund" / "images").glob("*.jpg"))[:2]:
        shutil.copy(name, images / name.name)
    conf = get_conf("megaloc")
    conf.update(precision="bf16", num_workers=0)
    loaded = run(conf, images, tmp_path / "own.h5", weights=fill_rule_weights)  # cast once
    given = run(conf, images, tmp_path / "given.h5", model=fill_rule_model)  # autocast per batch
    assert len(loaded.extracted) == len(given.extracted) == 2
    names, own = read_descriptors(tmp_path / "own.h5")
    _, ref = read_descriptors(tmp_path / "given.h5", names)
    np.testing.assert_array_equal(own, ref)
    assert fill_rule_model.aggregator.linear.weight.dtype == torch.float32  # a caller's model
