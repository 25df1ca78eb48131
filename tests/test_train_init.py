"""megaloc-train's start as in the paper (``init: dinov2``): a DINOv2 ViT-B/14 backbone from
DINOv2's own checkpoint names, SALAD and the linear layer initialised anew from the seed."""

from __future__ import annotations

import shutil
import urllib.error
from pathlib import Path

import pytest
import torch
import yaml
from conftest import tiny_train_args
from safetensors.torch import load_file

from megaloc_sfm.train import toydata
from megaloc_sfm.train.init_weights import DINOV2_URL, load_dinov2_init
from megaloc_sfm.weights import WeightsError


@pytest.fixture(scope="module")
def dinov2_file(tmp_path_factory, fill_rule_model):
    """A checkpoint under DINOv2's names (no ``backbone.`` prefix, with its ``mask_token``;
    ~340 MB, removed when the module's tests are done)."""
    sd = {
        k.removeprefix("backbone."): v.clone()
        for k, v in fill_rule_model.state_dict().items()
        if k.startswith("backbone.")
    }
    sd["mask_token"] = torch.zeros(1, 768)
    path = tmp_path_factory.mktemp("dinov2") / "dinov2_vitb14_pretrain.pth"
    torch.save(sd, path)
    yield path
    shutil.rmtree(path.parent, ignore_errors=True)


def test_backbone_from_dinov2_and_a_fresh_seeded_aggregator(dinov2_file, fill_rule_model):
    ref = fill_rule_model.state_dict()
    model, info = load_dinov2_init(dinov2_file, "cpu", seed=0)
    sd = model.state_dict()
    assert set(sd) == set(ref)  # the published names: the result works with megaloc-extract
    for name in (k for k in ref if k.startswith("backbone.")):
        assert torch.equal(sd[name], ref[name]), name
    assert not torch.equal(sd["aggregator.linear.weight"], ref["aggregator.linear.weight"])
    assert sd["aggregator.agg.dust_bin"].item() == 1.0  # SALAD's initial dustbin score
    again, _ = load_dinov2_init(dinov2_file, "cpu", seed=0)
    other, _ = load_dinov2_init(dinov2_file, "cpu", seed=1)
    for name in ("aggregator.linear.weight", "aggregator.agg.score.0.weight"):
        assert torch.equal(again.state_dict()[name], sd[name])
        assert not torch.equal(other.state_dict()[name], sd[name])
    assert info.path == dinov2_file and info.sha256 and not model.training
    with torch.no_grad():
        out = model(torch.rand(1, 3, 126, 126))
    assert out.shape == (1, 8448) and torch.allclose(out.norm(dim=1), torch.ones(1))


def test_other_checkpoints_are_refused(tmp_path, fill_rule_weights):
    with pytest.raises(WeightsError) as err:
        load_dinov2_init(fill_rule_weights, "cpu", seed=0)
    msg = str(err.value)
    assert "is not a DINOv2 ViT-B/14 checkpoint" in msg and "unexpected: aggregator." in msg
    assert "init=megaloc" in msg  # what to do with a MegaLoc checkpoint
    with pytest.raises(WeightsError, match="DINOv2 weights file not found"):
        load_dinov2_init(tmp_path / "missing.pth", "cpu", seed=0)


def test_download_into_torch_hub_cache(tmp_path, monkeypatch, dinov2_file):
    """Without weights the file comes from torch hub's cache; a failed download says what to
    do and leaves no partial file."""
    monkeypatch.setattr(torch.hub, "get_dir", lambda: str(tmp_path / "hub"))

    def offline(url, dst, progress=True):
        Path(dst).write_bytes(b"partial")
        raise urllib.error.URLError("no network")

    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    with pytest.raises(WeightsError) as err:
        load_dinov2_init(None, "cpu", seed=0)
    assert DINOV2_URL in str(err.value) and "--weights PATH with init=dinov2" in str(err.value)
    assert not [p for p in (tmp_path / "hub").rglob("*") if p.is_file()]

    def fetch(url, dst, progress=True):
        assert url == DINOV2_URL
        Path(dst).write_bytes(dinov2_file.read_bytes())

    monkeypatch.setattr(torch.hub, "download_url_to_file", fetch)
    _, info = load_dinov2_init(None, "cpu", seed=0)
    cached = tmp_path / "hub" / "checkpoints" / "dinov2_vitb14_pretrain.pth"
    assert info.path == cached and info.description == DINOV2_URL and cached.is_file()
    monkeypatch.setattr(torch.hub, "download_url_to_file", offline)
    _, again = load_dinov2_init(None, "cpu", seed=0)  # cached: no download
    assert again.path == cached


def test_megaloc_train_starts_from_dinov2(tmp_path, data_dir, dinov2_file, capsys):
    from megaloc_sfm.cli.train import main

    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:2])
    folders = toydata.make_folders(tmp_path / "folders", photos)
    args = tiny_train_args(folders, dinov2_file)
    assert main([*args, "--output", str(tmp_path / "bad"), "--init", "dino"]) == 1
    assert "--init / init must be one of megaloc, dinov2" in capsys.readouterr().err
    out = tmp_path / "run"
    assert main([*args, "--output", str(out), "--init", "dinov2"]) == 0
    conf = yaml.safe_load((out / "config.yaml").read_text())
    assert conf["init"] == "dinov2" and conf["weights"] == str(dinov2_file)
    sd = load_file(str(out / "model.safetensors"))
    start = torch.load(dinov2_file, weights_only=True)
    assert torch.equal(sd["backbone.blocks.0.attn.qkv.weight"], start["blocks.0.attn.qkv.weight"])
    assert len(sd) == 189


def test_missing_train_extra_is_named_before_any_work(tmp_path, monkeypatch, capsys):
    """scipy (overlap graphs, k-d trees) and pytorch-metric-learning come with [train]."""
    import importlib.util

    from megaloc_sfm.cli.train import main

    real = importlib.util.find_spec
    monkeypatch.setattr(
        importlib.util, "find_spec", lambda name, *a: None if name == "scipy" else real(name, *a)
    )
    out = tmp_path / "run"
    args = ["--dataset", f"folders:{tmp_path}", "--output", str(out), "--device", "cpu"]
    assert main(args) == 1
    err = capsys.readouterr().err
    assert "megaloc-train needs scipy: pip install 'megaloc_sfm[train]'" in err, err
    assert not out.exists()


def test_resume_of_a_run_older_than_its_options_goes_on_as_it_began(tmp_path):
    """A config.yaml written before init, train.dropout and val.without_positive existed: the
    resume keeps what the run did (no dropout, queries without positive left out), and asking
    for exactly that is no change."""
    from megaloc_sfm.config import ConfigError, save_yaml
    from megaloc_sfm.train.options import normalise
    from megaloc_sfm.train.resume import resume_conf

    conf = normalise({"datasets": [{"type": "folders", "root": str(tmp_path)}]})
    del conf["init"], conf["train"]["dropout"], conf["val"]["without_positive"]
    run = tmp_path / "run"
    run.mkdir()
    save_yaml(conf, run / "config.yaml")
    same = {"train": {"dropout": 0.0}, "val": {"without_positive": "skip"}, "init": "megaloc"}
    saved, changes = resume_conf(run, same)
    assert changes == {}
    assert (saved["init"], saved["train"]["dropout"]) == ("megaloc", 0.0)
    assert saved["val"]["without_positive"] == "skip"
    with pytest.raises(ConfigError, match=r"train\.dropout 0\.3 \(run: 0\.0\)"):
        resume_conf(run, {"train": {"dropout": 0.3}})
