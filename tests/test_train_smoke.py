"""CPU smoke run of megaloc-train on tiny images: folders + colmap, validation, resume, reload."""

from __future__ import annotations

import io
import json
import logging
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml
from conftest import Terminal
from safetensors.torch import load_file

from megaloc_sfm.train import toydata

LOG_LINE = re.compile(r"\[\d\d:\d\d:\d\d megaloc_sfm\.[\w.]+ (INFO|WARNING)\] ")


@pytest.fixture(scope="module")
def train_data(tmp_path_factory, data_dir: Path) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("train_data")
    lund = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:4])
    sacre = toydata.load_photos(sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:8])
    folders = toydata.make_folders(root / "folders", lund)
    images, sparse = toydata.make_colmap(root / "colmap", sacre)
    # a tiny validation set in the megaloc-eval format, from the bundled corridor set
    val = root / "val"
    gt_lines = []
    for q in range(0, 60, 12):
        name = f"{q:07d}.jpg"
        (val / "query").mkdir(parents=True, exist_ok=True)
        (val / "query" / name).write_bytes((data_dir / "corridor" / "query" / name).read_bytes())
        gt_lines.append(f"{name} {name}")
    (val / "ref").mkdir(parents=True, exist_ok=True)
    for r in range(0, 60, 4):  # 15 database images: R@10 tells models apart
        name = f"{r:07d}.jpg"
        (val / "ref" / name).write_bytes((data_dir / "corridor" / "ref" / name).read_bytes())
    (val / "ground_truth.txt").write_text("# query positives\n" + "\n".join(gt_lines) + "\n")
    return {"folders": folders, "images": images, "sparse": sparse, "val": val}


def _config(tmp: Path, data: dict[str, Path], weights: Path) -> Path:
    conf = {
        "seed": 3,
        "device": "cpu",
        "weights": str(weights),
        "datasets": [
            {"type": "folders", "root": str(data["folders"])},
            {"type": "colmap", "root": str(data["images"]), "reconstructions": str(data["sparse"])},
        ],
        "train": {
            "iterations": 2,
            "places_per_batch": 2,
            "image_size": 126,
            "num_workers": 0,
            "warmup": 0,
            "lr": 1e-4,
            "log_every": 1,
            "grad_clip": 1.0,
        },
        "val": {"root": str(data["val"]), "image_size": 126, "every": 2, "batch_size": 8},
    }
    path = tmp / "smoke.yaml"
    path.write_text(yaml.safe_dump(conf))
    return path


def test_train_smoke_resume_and_reload(tmp_path, train_data, fill_rule_weights):
    from megaloc_sfm.cli.train import main
    from megaloc_sfm.weights import load_megaloc

    cfg = _config(tmp_path, train_data, fill_rule_weights)
    out = tmp_path / "run"
    assert main(["--config", str(cfg), "--output", str(out)]) == 0
    for name in (
        "model.safetensors",
        "training_state.pt",
        "config.yaml",
        "metrics.jsonl",
        "best/model.safetensors",
    ):
        assert (out / name).is_file(), name
    merged = yaml.safe_load((out / "config.yaml").read_text())
    assert merged["train"]["places_per_batch"] == 2 and merged["loss"]["beta"] == 50.0
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    steps = [r for r in records if "loss" in r]
    assert [r["step"] for r in steps] == [1, 2]
    assert all(np.isfinite(r["loss"]) and r["loss"] > 0 for r in steps)
    assert all(0 < r["mined_fraction"] <= 1 and r["lr"] > 0 for r in steps)
    assert {"loss/folders", "loss/colmap"} <= set(steps[0])
    val = [r["val"] for r in records if "val" in r]
    assert val and set(val[0]) == {"R@1", "R@5", "R@10"}
    assert 0 <= val[0]["R@1"] <= val[0]["R@5"] <= val[0]["R@10"] <= 100
    best = [r["best"] for r in records if "best" in r]
    assert best and best[-1]["metric"] == "R@1"

    start = load_file(str(fill_rule_weights))
    trained = load_file(str(out / "model.safetensors"))
    assert list(trained) == list(start) or set(trained) == set(start)
    keys = json.loads(
        (Path(__file__).parents[1] / "data/reference/megaloc_state_dict_keys.json").read_text()
    )["tensors"]
    assert set(trained) == {t["name"] for t in keys}
    moving = (
        "backbone.blocks.8.",
        "backbone.blocks.9.",
        "backbone.blocks.10.",
        "backbone.blocks.11.",
        "aggregator.",
    )
    for name, value in start.items():
        if name.startswith(moving):
            continue
        assert bool((trained[name] == value).all()), f"frozen tensor {name} changed"
    for name in (
        "aggregator.linear.weight",
        "aggregator.agg.score.0.weight",
        "backbone.blocks.8.attn.qkv.weight",
        "backbone.blocks.11.mlp.fc2.weight",
    ):
        assert not bool((trained[name] == start[name]).all()), f"trained tensor {name} unchanged"

    model, _ = load_megaloc(out / "model.safetensors")
    assert sum(p.numel() for p in model.parameters()) == 228639553

    # an existing run is never overwritten without --resume / --overwrite
    assert main(["--config", str(cfg), "--output", str(out)]) == 1
    # resume: one more iteration, continuing from the saved step (extending is a safe change)
    assert main(["--config", str(cfg), "--output", str(out), "--resume", "train.iterations=3"]) == 0
    records = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [r["step"] for r in records if "loss" in r] == [1, 2, 3]
    resumed_conf = yaml.safe_load((out / "config.yaml").read_text())
    assert resumed_conf["train"]["iterations"] == 3
    assert resumed_conf["weights"] == merged["weights"]  # the starting weights record stays
    resumed = load_file(str(out / "model.safetensors"))
    assert not bool(
        (resumed["aggregator.linear.weight"] == trained["aggregator.linear.weight"]).all()
    )
    assert bool(
        (
            resumed["backbone.blocks.0.attn.qkv.weight"]
            == start["backbone.blocks.0.attn.qkv.weight"]
        ).all()
    )

    # the fine-tuned checkpoint drops into megaloc-extract --weights
    h5 = tmp_path / "desc.h5"
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "megaloc_sfm.cli.extract",
            "--images",
            str(train_data["folders"]),
            "--image-list",
            str(_list(tmp_path, train_data["folders"])),
            "--output",
            str(h5),
            "--conf",
            "megaloc-126",
            "--weights",
            str(out / "model.safetensors"),
            "--device",
            "cpu",
            "--num-workers",
            "0",
        ],
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    from megaloc_sfm.io.h5 import read_descriptors

    names, desc = read_descriptors(h5)
    assert len(names) == 2 and desc.shape == (2, 8448)
    assert np.allclose(np.linalg.norm(desc, axis=1), 1, atol=1e-4)


def _list(tmp: Path, root: Path) -> Path:
    names = sorted(p.relative_to(root).as_posix() for p in root.rglob("*.jpg"))[:2]
    path = tmp / "list.txt"
    path.write_text("\n".join(names) + "\n")
    return path


def test_train_cli_errors(tmp_path, train_data, capsys):
    from megaloc_sfm.cli.train import main

    out = tmp_path / "r"
    code = main(
        [
            "--dataset",
            "folders:" + str(tmp_path / "none"),
            "--output",
            str(out),
            "--weights",
            "x.safetensors",
            "--device",
            "cpu",
        ]
    )
    assert code == 1 and "folders dataset not found" in capsys.readouterr().err
    assert not out.exists()  # nothing written for a run that could not start
    code = main(
        [
            "--dataset",
            "folders:" + str(train_data["folders"]),
            "--output",
            str(out),
            "train.no_such_option=1",
        ]
    )
    assert code == 1 and "train.no_such_option" in capsys.readouterr().err
    code = main(
        [
            "--dataset",
            "folders:" + str(train_data["folders"]),
            "--output",
            str(out),
            "--places-per-batch",
            "9",
            "--weights",
            "x.safetensors",
        ]
    )
    assert code == 1 and "places per sub-batch" in capsys.readouterr().err


def _train_logged(monkeypatch, stream: io.StringIO, tmp: Path, data, weights: Path) -> str:
    """megaloc-train for 2 iterations (no validation) with its log on ``stream``; the text."""
    conf = yaml.safe_load(_config(tmp, data, weights).read_text())
    del conf["val"]
    (tmp / "noval.yaml").write_text(yaml.safe_dump(conf))
    monkeypatch.setattr(sys, "stderr", stream)
    monkeypatch.setattr(logging.root, "handlers", [])  # the CLI sets its own handler up
    monkeypatch.setattr(logging.root, "level", logging.root.level)
    monkeypatch.setenv("HF_HUB_VERBOSITY", "error")
    from megaloc_sfm.cli.train import main

    out = tmp / f"run_{type(stream).__name__}"
    assert main(["--config", str(tmp / "noval.yaml"), "--output", str(out)]) == 0
    return stream.getvalue()


def test_train_progress_on_a_terminal_and_in_a_log(
    tmp_path, train_data, fill_rule_weights, monkeypatch
):
    from megaloc_sfm import progress

    text = _train_logged(monkeypatch, Terminal(), tmp_path, train_data, fill_rule_weights)
    shown = [s for line in text.split("\n") for s in line.split("\r")]
    saved = [s for s in shown if "saved" in s]
    assert saved and all(LOG_LINE.match(s) for s in saved), text  # not glued to the bar
    assert any(s.startswith("train: 100%") and "loss=" in s for s in shown), text

    real = progress.Progress.__init__

    def every_update(self, *args, **kwargs):  # a heartbeat at each iteration, not every 30 s
        real(self, *args, **{**kwargs, "every_s": 0.0})

    monkeypatch.setattr(progress.Progress, "__init__", every_update)
    text = _train_logged(monkeypatch, io.StringIO(), tmp_path, train_data, fill_rule_weights)
    assert "\r" not in text and "%|" not in text  # no bar in a log file
    beats = [ln for ln in text.splitlines() if "megaloc_sfm.train.loop INFO] train: " in ln]
    assert len(beats) == 2, text
    for n, line in enumerate(beats, 1):
        assert re.search(
            rf"train: {n}/2 it, loss=\d+\.\d{{4}}, mined=\d\.\d\d \(\d+ s, [\d.e+-]+ it/s\)$", line
        ), line
