"""Slow checks (run with -m slow): a bit-reproducible CPU run and the memory benchmark script."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import free_port, tiny_train_args, torchrun_env
from safetensors.torch import load_file

from megaloc_sfm.train import toydata

ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.slow
def test_two_cpu_runs_with_one_seed_are_identical(tmp_path, data_dir, fill_rule_weights):
    from megaloc_sfm.cli.train import main

    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:4])
    folders = toydata.make_folders(tmp_path / "f", photos)
    args = tiny_train_args(folders, fill_rule_weights)
    assert main([*args, "--output", str(tmp_path / "a")]) == 0
    assert main([*args, "--output", str(tmp_path / "b")]) == 0
    a = load_file(str(tmp_path / "a" / "model.safetensors"))
    b = load_file(str(tmp_path / "b" / "model.safetensors"))
    assert all(bool((a[k] == b[k]).all()) for k in a)
    la = (tmp_path / "a" / "metrics.jsonl").read_text().splitlines()
    lb = (tmp_path / "b" / "metrics.jsonl").read_text().splitlines()
    assert [json.loads(x)["loss"] for x in la] == [json.loads(x)["loss"] for x in lb]


@pytest.mark.slow
def test_train_memory_benchmark_runs_on_cpu(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "benchmarks" / "train_memory.py"),
            "--device",
            "cpu",
            "--subbatches",
            "2",
            "--places",
            "2",
            "--size",
            "126",
            "--iterations",
            "1",
            "--warmup",
            "0",
            "--json",
            str(out),
        ],
        capture_output=True,
        text=True,
        timeout=900,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    res = json.loads(out.read_text())
    assert res["per-sub-batch"]["sec_per_iter"] > 0 and res["summed"]["sec_per_iter"] > 0


@pytest.mark.slow
def test_torchrun_one_process_gloo(tmp_path, data_dir, fill_rule_weights):
    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:4])
    folders = toydata.make_folders(tmp_path / "f", photos)
    out = tmp_path / "run"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "1",
            "--master_port",
            str(free_port()),
            "-m",
            "megaloc_sfm.cli.train",
            "--dataset",
            f"folders:{folders}",
            "--iterations",
            "1",
            "--places-per-batch",
            "2",
            "--image-size",
            "126",
            "--weights",
            str(fill_rule_weights),
            "--device",
            "cpu",
            "--output",
            str(out),
            "train.num_workers=0",
        ],
        capture_output=True,
        text=True,
        timeout=900,
        env=torchrun_env(tmp_path),
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert "rank 0 of 1 (gloo)" in proc.stderr
    assert (out / "model.safetensors").is_file()
