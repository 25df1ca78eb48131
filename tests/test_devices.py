"""Device names: every command takes auto/cpu/cuda/cuda:N and refuses the rest before any work."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from conftest import unit, write_h5

from megaloc_sfm.cli.pairs import main as pairs_cli
from megaloc_sfm.config import ConfigError
from megaloc_sfm.devices import DeviceError, check_device_name, pick_device
from megaloc_sfm.pairs import get_conf as pairs_conf
from megaloc_sfm.train.loop import pick_device as train_device

GPUS = torch.cuda.device_count() if torch.cuda.is_available() else 0


@pytest.mark.parametrize("bad", ["foo", "gpu", "cuda:", "cuda:x", "CPU", " cpu", 0, None])
def test_bad_names_refused(bad) -> None:
    with pytest.raises(DeviceError, match="is not a device: use auto, cpu, cuda or cuda:N"):
        check_device_name(bad)
    with pytest.raises(ConfigError, match="--device"):  # DeviceError is a ConfigError
        pairs_conf({"device": bad})


def test_cpu_and_auto() -> None:
    assert pick_device("cpu") == torch.device("cpu")
    assert pick_device("auto").type == ("cuda" if GPUS else "cpu")
    assert train_device("cpu", 3) == torch.device("cpu")


def test_cuda_follows_the_machine() -> None:
    if not GPUS:
        for name in ("cuda", "cuda:0", "cuda:3"):
            with pytest.raises(DeviceError, match="CUDA is not available; use cpu"):
                pick_device(name)
        with pytest.raises(DeviceError, match="CUDA is not available"):
            train_device("cuda", 0)
        return
    # torchrun's LOCAL_RANK picks the GPU, wrapping round when there are more processes
    assert pick_device("cuda", local_rank=GPUS + 1) == torch.device("cuda", 1 % GPUS)
    assert pick_device(f"cuda:{GPUS - 1}") == torch.device("cuda", GPUS - 1)
    with pytest.raises(DeviceError, match=f"this machine has {GPUS} CUDA device"):
        pick_device(f"cuda:{GPUS}")


def test_pairs_cli_refuses_a_device_before_reading(tmp_path: Path, capsys) -> None:
    names = [f"im{i}.jpg" for i in range(6)]
    h5 = write_h5(tmp_path / "feats.h5", dict(zip(names, unit(6), strict=True)))
    out = tmp_path / "pairs.txt"
    base = ["--descriptors", str(h5), "--num", "2", "--output", str(out)]
    assert pairs_cli([*base, "--device", "tpu"]) == 1
    err = capsys.readouterr().err
    assert "--device 'tpu'" in err and "Traceback" not in err
    missing = "cuda:7" if GPUS <= 7 else "cuda:99"
    assert pairs_cli([*base, "--device", missing]) == 1
    err = capsys.readouterr().err
    assert f"--device {missing}" in err and "Traceback" not in err
    assert not out.exists()
    assert pairs_cli([*base, "--device", "cpu"]) == 0
    auto = tmp_path / "auto.txt"
    assert pairs_cli([*base[:-1], str(auto), "--device", "auto"]) == 0
    assert out.read_text() == auto.read_text() != ""
