"""MSLS hard-place mining with descriptors the trained model refreshes (CliqueMining's way):
options, refresh iterations, draws that follow the descriptors in force (worker processes
included), torchrun shares, and a resumed run that goes on with the saved descriptors."""

from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml

from megaloc_sfm.config import ConfigError
from megaloc_sfm.train import mining, toydata
from megaloc_sfm.train.data import SubBatches, loader
from megaloc_sfm.train.datasets import DatasetError, build_sources, dataset_conf
from megaloc_sfm.train.distributed import DistInfo


@pytest.fixture(scope="module")
def msls_root(tmp_path_factory, data_dir: Path) -> Path:
    """6 MSLS places of 4 images (2 sequences), 200 m apart, one photo each."""
    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:6])
    return toydata.make_msls(tmp_path_factory.mktemp("refresh") / "msls", photos)


def _source(root: Path, **options):
    (src,) = build_sources({"type": "msls", "root": str(root), "hard_pool": 1, **options})
    return src


def _groups(*groups: list[int], n: int = 6, dim: int = 8) -> np.ndarray:
    """Unit descriptors ``[n, dim]``: the places of a group share one direction, the others
    have their own."""
    out = np.zeros((n, dim), np.float32)
    for g, members in enumerate(groups):
        out[members, g] = 1.0
    rest = [p for p in range(n) if not any(p in m for m in groups)]
    for j, p in enumerate(rest):
        out[p, len(groups) + j] = 1.0
    return out


def _ids(source, groups_drawn) -> list[int]:
    index = {ref: p for p, (_, members) in enumerate(source.places) for ref, _ in members}
    return [index[g[0]] for g in groups_drawn]


@pytest.mark.parametrize(
    ("option", "value", "message"),
    [
        ("refresh_every", 0, "refresh_every must be a number of iterations >= 1, or null, got 0"),
        ("refresh_every", "often", "refresh_every must be a number of iterations"),
        ("refresh_every", True, "refresh_every must be a number of iterations"),
        ("refresh_places", 0, "refresh_places must be a number of places >= 1, or null"),
        ("refresh_images", None, "refresh_images must be an integer >= 1, got None"),
    ],
)
def test_refresh_options_are_checked(tmp_path, option, value, message):
    spec = {"type": "msls", "root": str(tmp_path), option: value}
    with pytest.raises(DatasetError, match="datasets\\[2\\]." + message) as caught:
        dataset_conf(spec, "datasets[2]")
    assert "\n" not in str(caught.value)


def test_refresh_places_below_a_sub_batch_refused_before_any_work(tmp_path):
    from megaloc_sfm.train.options import normalise

    entry = {"type": "msls", "root": str(tmp_path), "refresh_every": 5, "refresh_places": 3}
    conf = {"datasets": [{"type": "folders", "root": str(tmp_path)}, entry]}
    with pytest.raises(ConfigError, match=r"datasets\.1\.refresh_places 3 is below") as caught:
        normalise({**conf, "train": {"places_per_batch": 4}})
    assert "--places-per-batch / train.places_per_batch 4" in str(caught.value)
    normalise({**conf, "train": {"places_per_batch": 3}})  # enough
    entry["refresh_every"] = None
    normalise({**conf, "train": {"places_per_batch": 4}})  # no refresh: not used


def test_defaults_keep_the_draws_of_old_runs(msls_root):
    from megaloc_sfm.train.resume import full_dataset

    old_entry = {"type": "msls", "root": str(msls_root)}  # a config.yaml of before the option
    full = full_dataset(old_entry)
    assert full["refresh_every"] is None and full["refresh_places"] == 10000
    plain = build_sources(old_entry)[0]
    explicit = _source(msls_root, hard_pool=4, refresh_every=None)
    assert plain.pool is None and explicit.pool is None
    assert mining.Mining([plain, explicit], {"seed": 0}, DistInfo(), "cpu").targets == {}
    for it in range(4):
        a = SubBatches(plain, 0, 3, 4, 16, seed=1, iterations=4).draw(it)
        b = SubBatches(explicit, 0, 3, 4, 16, seed=1, iterations=4).draw(it)
        assert a == b


def test_refresh_iterations_with_and_without_a_descriptor_file():
    at = [s for s in range(10) if mining.refresh_at(s, 4, from_file=False)]
    assert at == [0, 4, 8]
    assert [s for s in range(10) if mining.refresh_at(s, 4, from_file=True)] == [4, 8]
    assert [mining.last_refresh(s, 4, False) for s in (0, 3, 4, 9)] == [0, 0, 4, 8]
    assert [mining.last_refresh(s, 4, True) for s in (0, 3, 4, 9)] == [None, None, 4, 8]
    assert [mining.next_refresh(s, 4) for s in (0, 3, 4)] == [4, 4, 8]
    assert mining.next_refresh(3, None) is None and not mining.refresh_at(0, None, False)
    assert [mining.share(5, r, 2) for r in range(2)] == [slice(0, 3), slice(3, 5)]
    assert mining.share(1, 1, 2) == slice(1, 1)  # a rank without places


def test_draws_follow_the_descriptors_in_force(msls_root):
    src = _source(msls_root)
    src.set_mining(np.arange(6), _groups([0, 1, 2]))
    seen = set()
    for seed in range(12):
        ids = _ids(src, src.sample(np.random.default_rng(seed), 3, 4))
        assert (set(ids) == {0, 1, 2}) == (ids[0] in (0, 1, 2))  # a look-alike: all three
        seen.add(ids[0])
    assert seen & {0, 1, 2} and seen - {0, 1, 2}
    src.set_mining(np.arange(6), _groups([3, 4, 5]))  # the model now confuses 3, 4 and 5
    for seed in range(12):
        ids = _ids(src, src.sample(np.random.default_rng(seed), 3, 4))
        assert (set(ids) == {3, 4, 5}) == (ids[0] in (3, 4, 5))
    src.set_mining(np.array([1, 3, 5]), _groups(n=3))  # mined among the described places only
    for seed in range(6):
        assert set(_ids(src, src.sample(np.random.default_rng(seed), 3, 4))) == {1, 3, 5}


def test_loader_segments_draw_with_the_refreshed_descriptors_in_workers(msls_root):
    src = _source(msls_root)
    data = SubBatches(src, 0, places=2, per_place=4, size=16, seed=3, iterations=8)
    old, new = _groups([0, 1], [2, 3], [4, 5]), _groups([1, 2], [3, 4], [5, 0])
    src.set_mining(np.arange(6), old)
    first = list(loader(data, 0, workers=1, stop=4))
    assert len(first) == 4  # the segment ends at the next refresh: nothing after is drawn
    before = [data.fetch(it).images for it in range(4, 8)]
    src.set_mining(np.arange(6), new)  # the refresh of iteration 4, then a new loader
    after = list(loader(data, 4, workers=1, stop=8))
    for it, images in zip(range(4, 8), after, strict=True):
        assert torch.equal(images, data.fetch(it).images)  # (seed, it, descriptors in force)
    assert any(not torch.equal(a, b) for a, b in zip(before, after, strict=True))


class _MeanColour(torch.nn.Module):
    """A stand-in model: unit descriptors of the mean colour projected by ``weight``
    ``[3, 4]``, with a dropout to see the train mode come back."""

    def __init__(self, seed: int) -> None:
        super().__init__()
        self.weight = torch.nn.Parameter(
            torch.randn(3, 4, generator=torch.Generator().manual_seed(seed))
        )
        self.drop = torch.nn.Dropout(0.5)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        assert not self.training and not torch.is_grad_enabled()
        return torch.nn.functional.normalize(self.drop(x.mean((2, 3)) @ self.weight), dim=-1)


def test_a_refresh_describes_places_as_the_training_input(msls_root, caplog):
    from megaloc_sfm.train.augment import TrainTransform, resize_square

    src = _source(msls_root, refresh_every=3, refresh_places=4, refresh_images=2)
    conf = {"seed": 7, "train": {"images_per_place": 4, "image_size": 20, "places_per_batch": 2,
                                 "num_workers": 1, "precision": "fp32"}}  # fmt: skip
    run = mining.Mining([src], conf, DistInfo(), torch.device("cpu"))
    model = _MeanColour(0).train()
    assert run.refresh(1, model) == [] and src.pool is None  # not a refresh iteration
    with caplog.at_level(logging.INFO, logger="megaloc_sfm.train.mining"):
        assert run.refresh(0, model) == [0]
    assert model.training  # back in train mode
    assert any("described 4 places" in r.getMessage() for r in caplog.records)
    pool = src.pool
    assert len(pool) == 4 and list(pool) == sorted(pool)
    assert np.array_equal(pool, mining.pick_places(src, 7, 0, 0, 4))  # reproducible
    model.eval()
    for row, p in enumerate(pool):  # the first 2 images, resized square, normalised, averaged
        refs = src.mining_images(int(p), 2)
        images = np.stack([resize_square(src.load(r), 20) for r in refs])
        x = TrainTransform(enabled=False)(torch.from_numpy(images).permute(0, 3, 1, 2))
        with torch.no_grad():
            want = torch.nn.functional.normalize(model(x).mean(0), dim=0)
        assert np.array_equal(src.pool_descriptors[row], want.half().float().numpy())
    model.train()
    saved = run.state()
    assert saved[0]["at"] == 0 and saved[0]["descriptors"].dtype == torch.float16
    with torch.no_grad():
        model.weight.mul_(-1).add_(0.5)  # training moved the weights
    assert run.refresh(3, model) == [0]
    assert run.state()[0]["at"] == 3
    now = run.state()[0]
    assert not np.array_equal(now["pool"], saved[0]["pool"])  # other places drawn
    for p in set(now["pool"].tolist()) & set(saved[0]["pool"].tolist()):  # described anew
        before = saved[0]["descriptors"][saved[0]["pool"].tolist().index(p)]
        assert not torch.equal(now["descriptors"][now["pool"].tolist().index(p)], before)
    # resuming at iteration 2 puts back the descriptors of the refresh at 0, exactly
    again = _source(msls_root, refresh_every=3, refresh_places=4, refresh_images=2)
    resumed = mining.Mining([again], conf, DistInfo(), torch.device("cpu"))
    resumed.restore(saved, 2, "run/training_state.pt")
    assert np.array_equal(again.pool, pool)
    assert np.array_equal(again.pool_descriptors, saved[0]["descriptors"].float())
    resumed.restore({}, 3, "x")  # a refresh iteration: the loop refreshes, nothing to restore
    with pytest.raises(Exception, match="holds no msls descriptors of the refresh at iteration 0"):
        resumed.restore({}, 2, "run/training_state.pt")


def _run_conf(root: Path, weights: Path, workers: int, save_every: int) -> dict:
    entry = {"type": "msls", "root": str(root), "hard_pool": 1, "refresh_every": 2}
    entry["refresh_places"] = 5
    train = {"iterations": 2, "places_per_batch": 2, "images_per_place": 2, "image_size": 126}
    train |= {"num_workers": workers, "log_every": 1, "save_every": save_every, "warmup": 0}
    return {"seed": 2, "device": "cpu", "weights": str(weights), "datasets": [entry],
            "train": {**train, "lr": 1e-4}}  # fmt: skip


def _losses(run: Path) -> list[tuple[int, float]]:
    lines = (run / "metrics.jsonl").read_text().splitlines()
    return [(r["step"], r["loss"]) for r in map(json.loads, lines) if "loss" in r]


def _described(caplog) -> list[str]:
    return [r.getMessage() for r in caplog.records if "msls: described" in r.getMessage()]


def test_a_run_refreshes_and_resumes_with_the_descriptors_in_force(
    tmp_path, msls_root, fill_rule_weights, monkeypatch, caplog
):
    """A refresh at iteration 0 (with a worker process, then none): a run killed after its
    checkpoint of iteration 1 and resumed with the saved descriptors ends bit-identical to
    an uninterrupted one."""
    from safetensors.torch import load_file

    from megaloc_sfm.cli.train import main
    from megaloc_sfm.train import checkpoint as ckpt

    straight, killed = tmp_path / "straight", tmp_path / "killed"
    for run, workers, every in ((straight, 1, 100), (killed, 0, 1)):
        conf = _run_conf(msls_root, fill_rule_weights, workers, every)
        (tmp_path / f"{run.name}.yaml").write_text(yaml.safe_dump(conf))
    caplog.set_level(logging.INFO, logger="megaloc_sfm.train.mining")
    assert main(["--config", str(tmp_path / "straight.yaml"), "--output", str(straight)]) == 0
    (line,) = _described(caplog)  # before iteration 0 (the next one would be at 2)
    assert "described 5 places with the current weights in " in line
    real_save = ckpt.save_checkpoint

    def killed_at_2(output, model, state):
        if state["step"] == 2:
            raise KeyboardInterrupt
        real_save(output, model, state)

    with monkeypatch.context() as m:
        m.setattr(ckpt, "save_checkpoint", killed_at_2)
        assert main(["--config", str(tmp_path / "killed.yaml"), "--output", str(killed)]) == 130
    first = ckpt.read_state(killed)
    assert first["step"] == 1 and first["mining"][0]["at"] == 0  # saved with its descriptors
    caplog.clear()
    assert main(["--output", str(killed), "--resume", "train.save_every=100"]) == 0
    assert not _described(caplog)  # iteration 1 mined with the saved descriptors
    a, b = load_file(str(straight / ckpt.MODEL_FILE)), load_file(str(killed / ckpt.MODEL_FILE))
    assert not [k for k in a if not torch.equal(a[k], b[k])]
    assert _losses(killed) == _losses(straight)
    last = ckpt.read_state(killed)["mining"][0]
    assert last["at"] == 0 and torch.equal(last["descriptors"], first["mining"][0]["descriptors"])
    assert torch.equal(last["descriptors"], ckpt.read_state(straight)["mining"][0]["descriptors"])
