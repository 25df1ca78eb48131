"""megaloc-train option checks that need no model: batch shape, config key names, loader workers."""

from __future__ import annotations

import warnings
from pathlib import Path

import pytest
import torch
import yaml
from conftest import train_cli_args

from megaloc_sfm.train import toydata


@pytest.fixture(scope="module")
def folders(tmp_path_factory, data_dir: Path) -> Path:
    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:3])
    return toydata.make_folders(tmp_path_factory.mktemp("cli") / "folders", photos)


@pytest.mark.parametrize(
    ("extra", "named", "why"),
    [
        (["--places-per-batch", "1"], "--places-per-batch / train.places_per_batch", "at least 2"),
        (["--places-per-batch", "0"], "--places-per-batch / train.places_per_batch", "at least 2"),
        (["train.images_per_place=1"], "train.images_per_place", "at least 2"),
        (["train.num_workers=-1"], "train.num_workers", ">= 0"),
    ],
)
def test_train_refuses_batches_that_train_nothing(tmp_path, folders, capsys, extra, named, why):
    from megaloc_sfm.cli.train import main

    out = tmp_path / "run"
    assert main(train_cli_args(folders, out) + extra) == 1
    err = capsys.readouterr().err
    assert named in err and why in err, err
    assert err.count("\n") == 1  # one line, no traceback
    assert not out.exists()


def test_train_unknown_keys_name_their_source(tmp_path, folders, capsys):
    from megaloc_sfm.cli.train import main

    out = tmp_path / "run"
    assert main([*train_cli_args(folders, out), "train.foo=1"]) == 1
    err = capsys.readouterr().err
    assert "unknown option 'train.foo' (from the command line)" in err, err
    assert "conf." not in err and "known options here:" in err and "places_per_batch" in err

    cfg = tmp_path / "my.yaml"
    cfg.write_text(yaml.safe_dump({"train": {"iterations": 2, "lerning_rate": 1e-4}}))
    assert main([*train_cli_args(folders, out), "--config", str(cfg)]) == 1
    err = capsys.readouterr().err
    assert f"unknown option 'train.lerning_rate' in {cfg}" in err, err
    assert "conf." not in err
    cfg.write_text(yaml.safe_dump({"trian": {"iterations": 2}}))
    assert main([*train_cli_args(folders, out), "--config", str(cfg)]) == 1
    assert f"unknown option 'trian' in {cfg}" in capsys.readouterr().err
    assert not out.exists()


def test_default_workers_capped_at_available_cpus(monkeypatch):
    import os

    from megaloc_sfm.train import data
    from megaloc_sfm.train.loop import default_conf

    assert default_conf["train"]["num_workers"] is None  # the default is "auto"
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    assert data.available_cpus() == 1
    assert data.resolve_workers(None) == 1
    assert data.resolve_workers(3) == 3  # an explicit value is kept
    assert data.resolve_workers(0) == 0
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)), raising=False)
    assert data.resolve_workers(None) == data.DEFAULT_MAX_WORKERS == 4


class _Tiny(torch.utils.data.Dataset):
    def __len__(self) -> int:
        return 2

    def __getitem__(self, i: int) -> torch.Tensor:
        return torch.full((1, 3, 4, 4), i, dtype=torch.uint8)


def test_default_workers_give_no_torch_warning(monkeypatch):
    """torch warns when a DataLoader asks for more workers than CPUs; the default never does."""
    import os

    from megaloc_sfm.train.data import loader, resolve_workers
    from megaloc_sfm.train.loop import default_conf

    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0}, raising=False)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        it = loader(_Tiny(), 0, resolve_workers(default_conf["train"]["num_workers"]))
        assert int(next(it).max()) == 0 and int(next(it).max()) == 1
        del it
    assert not [w for w in caught if "worker" in str(w.message)], [str(w.message) for w in caught]
