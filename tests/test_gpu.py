"""The CUDA paths: top-k, the model, megaloc-extract (torchrun too), megaloc-pairs, training.

Skipped without a GPU (CI has none); `bash benchmarks/gpu/run.sh` runs them on a lent one, with
the benchmarks. Each compares the GPU with the CPU or with exact references on the same inputs;
the measured differences are printed (pytest -rP shows them).
"""

from __future__ import annotations

import copy
import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
import yaml
from conftest import copy_images, write_h5

from megaloc_sfm.extract import get_conf, run
from megaloc_sfm.io.h5 import read_attrs, read_descriptors
from megaloc_sfm.io.pairs import read_pairs
from megaloc_sfm.retrieval import TopkStats, topk
from megaloc_sfm.weights import resolve_weights

pytestmark = [
    pytest.mark.gpu,
    pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA GPU"),
]
ROOT = Path(__file__).resolve().parents[1]
CONF = "megaloc-max224"
SOURCES = {
    "a/sacre.jpg": "sacre_coeur/02928139_3448003521.jpg",
    "b/sacre2.jpg": "sacre_coeur/03903474_1471484089.jpg",
    "lund01.jpg": "lund/images/01.jpg",
    "lund02.jpg": "lund/images/02.jpg",
    "q.jpg": "corridor/query/0000000.jpg",
}


def lattice(n: int, dim: int, seed: int) -> torch.Tensor:
    """Vectors of -1/0/1 with repeated rows: every score is an exact integer, with many ties."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randint(-1, 2, (n, dim), generator=g).float()
    x[n // 2 : n // 2 + n // 8] = x[: n // 8]  # duplicates tie exactly
    return x


def exact_topk(q: torch.Tensor, db: torch.Tensor, k: int, exclude: torch.Tensor) -> np.ndarray:
    """Reference: float64 scores, then score descending and index ascending, self excluded."""
    S = (q.double() @ db.double().T).numpy()
    out = []
    for r in range(len(q)):
        order = np.lexsort((np.arange(S.shape[1]), -S[r]))
        out.append([j for j in order if j != exclude[r]][:k])
    return np.array(out)


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
@pytest.mark.parametrize("budget", [1.0, 512.0])
def test_topk_on_cuda_is_exact_with_ties(precision: str, budget: float) -> None:
    x = lattice(3000, 64, seed=1)
    exclude = torch.arange(len(x))
    expected = exact_topk(x, x, 20, exclude)
    stats = TopkStats()
    v, i = topk(x, x, 20, exclude=exclude, device="cuda", precision=precision,
                memory_budget_mb=budget, stats=stats)  # fmt: skip
    print(f"{precision}, budget {budget} MB: {stats}")
    assert stats.blocks > (1 if budget < 10 else 0)
    np.testing.assert_array_equal(i.numpy(), expected)
    ref = (x.double() @ x.double().T).gather(1, torch.from_numpy(expected)).float()
    assert torch.equal(v, ref)


def test_topk_on_cuda_matches_the_cpu_on_real_dimensions() -> None:
    g = torch.Generator().manual_seed(2)
    x = torch.nn.functional.normalize(torch.randn(6000, 8448, generator=g), dim=1)
    ex = torch.arange(len(x))
    v_cpu, i_cpu = topk(x, x, 20, exclude=ex, device="cpu", min_score=0.0)
    for precision in ("fp32", "bf16"):
        v, i = topk(x, x, 20, exclude=ex, device="cuda", precision=precision, min_score=0.0)
        same = (i == i_cpu).all(dim=1).float().mean().item()
        # rows that differ may only swap partners whose exact scores tie to float32 rounding
        exact = (x[i.clamp(min=0)].double() @ x.double()[:, :, None])[..., 0]
        exact_cpu = (x[i_cpu.clamp(min=0)].double() @ x.double()[:, :, None])[..., 0]
        dev = (exact - exact_cpu).abs().max().item()
        print(f"{precision}: identical rows {same:.5f}, largest exact-score deviation {dev:.2e}")
        assert same > 0.999 and dev < 1e-6
        assert (v - v_cpu).abs().max().item() < 1e-5


@pytest.mark.parametrize(
    ("free", "precision", "message"),
    [
        (1000, "fp32", "streamed from host memory"),
        (1000, "bf16", "streamed from host memory"),
        # room for the 0.25 MB bfloat16 copy beside 4 MB of score blocks, not the float32 one
        ((4 * 2**20 + 500_000) / 0.9, "bf16", "float32 copy for re-ranking kept in host memory"),
    ],
)
def test_topk_streams_a_database_that_does_not_fit(monkeypatch, caplog, free, precision, message):
    x = lattice(2000, 64, seed=3)
    ex = torch.arange(len(x))
    expected = exact_topk(x, x, 10, ex)
    total = torch.cuda.mem_get_info()[1]
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda *a: (int(free), total))
    with caplog.at_level("INFO", logger="megaloc_sfm.retrieval"):
        _, i = topk(x, x, 10, exclude=ex, device="cuda", precision=precision, memory_budget_mb=1)
    assert message in caplog.text
    np.testing.assert_array_equal(i.numpy(), expected)


def test_topk_memory_stays_within_the_budget() -> None:
    n, budget = 20000, 64.0
    x = torch.nn.functional.normalize(torch.randn(n, 8448), dim=1)
    torch.cuda.empty_cache()
    torch.cuda.reset_peak_memory_stats()
    base = torch.cuda.memory_allocated()
    topk(x, x, 20, exclude=torch.arange(n), device="cuda", memory_budget_mb=budget)
    peak = torch.cuda.max_memory_allocated() - base
    db = x.numel() * 4
    mib = 2**20
    print(f"peak {peak / mib:.0f} MiB = database {db / mib:.0f} MiB + {(peak - db) / mib:.0f} MiB;"
          f" the full matrix would take {n * n * 4 / mib:.0f} MiB")  # fmt: skip
    assert peak < db + 4 * budget * 2**20


@pytest.fixture(scope="module")
def cuda_model(fill_rule_model):
    return copy.deepcopy(fill_rule_model).cuda()


def test_reference_descriptors_on_cuda(cuda_model, data_dir: Path) -> None:
    from megaloc_sfm.extract_env import autocast_for

    ref = np.load(data_dir / "reference" / "megaloc_reference_public.npz")
    for case in ("real_322x322_b2", "real_308x224_b1", "real_300x400_b1"):
        x = torch.from_numpy(ref[f"{case}__input"]).cuda()
        expected = torch.from_numpy(ref[f"{case}__descriptor"])
        torch.set_float32_matmul_precision("high")  # what a caller may have set: TF32 allowed
        try:
            with torch.inference_mode(), autocast_for("fp32", x.device):
                got = cuda_model(x).cpu()
        finally:
            torch.set_float32_matmul_precision("highest")
        err = (got - expected).abs().max().item()
        print(f"{case}: fp32 on CUDA within {err:.2e} of the reference")
        assert err < 1e-4  # the CPU gives 1.5e-7; TF32 would give about 1e-3
        for precision in ("bf16", "fp16"):
            with torch.inference_mode(), autocast_for(precision, x.device):
                low = torch.nn.functional.normalize(cuda_model(x).float(), dim=-1).cpu()
            cos = torch.nn.functional.cosine_similarity(low, expected, dim=-1).min().item()
            print(f"{case}: {precision} cosine to the reference {cos:.5f}")
            assert cos > 0.99


@pytest.fixture(scope="module")
def images(tmp_path_factory) -> Path:
    return copy_images(tmp_path_factory.mktemp("gpu_images"), SOURCES)


@pytest.fixture(scope="module")
def cpu_reference(tmp_path_factory, images: Path, fill_rule_model, fill_rule_weights) -> Path:
    out = tmp_path_factory.mktemp("gpu_ref") / "cpu.h5"
    conf = get_conf(CONF)
    conf["num_workers"] = 0
    info = resolve_weights(fill_rule_weights)
    run(conf, images, out, model=fill_rule_model, weights_info=info, shard=(0, 1))
    return out


def _extract_cli(images: Path, out: Path, weights: Path, *extra: str, torchrun: int = 0):
    cmd = [sys.executable, "-m"]
    if torchrun:
        cmd += ["torch.distributed.run", "--standalone", "--nproc-per-node", str(torchrun), "-m"]
    cmd += ["megaloc_sfm.cli.extract", "--images", str(images), "--output", str(out)]
    cmd += ["--weights", str(weights), "--conf", CONF, *extra]
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    assert proc.returncode == 0, proc.stderr[-4000:]
    return proc.stdout + proc.stderr


@pytest.mark.parametrize("precision", ["fp32", "bf16", "fp16"])
def test_extract_cli_on_cuda(tmp_path, images, cpu_reference, fill_rule_weights, precision) -> None:
    out = tmp_path / "gpu.h5"
    log = _extract_cli(images, out, fill_rule_weights, "--device", "cuda", "--precision", precision)
    assert "on cuda:0" in log
    names, got = read_descriptors(out)
    ref_names, ref = read_descriptors(cpu_reference)
    assert names == ref_names == sorted(SOURCES)
    assert read_attrs(out)["precision"] == precision
    err = np.abs(got - ref).max()
    cos = (got * ref).sum(axis=1).min()
    print(f"{precision}: max |gpu - cpu| {err:.2e}, min cosine {cos:.6f}")
    assert err < 1e-4 if precision == "fp32" else cos > 0.99


def test_torchrun_two_processes_share_the_gpu(tmp_path, images, cpu_reference, fill_rule_weights):
    out = tmp_path / "feats.h5"
    log = _extract_cli(images, out, fill_rule_weights, "--device", "auto", torchrun=2)
    assert log.count("on cuda:0") == 2, log[-3000:]
    shards = sorted(tmp_path.glob("feats.rank*-of-2.h5"))
    assert [p.name for p in shards] == ["feats.rank0-of-2.h5", "feats.rank1-of-2.h5"]
    proc = subprocess.run([sys.executable, "-m", "megaloc_sfm.cli.merge", "--output", str(out)],
                          cwd=ROOT, capture_output=True, text=True, timeout=300)  # fmt: skip
    assert proc.returncode == 0, proc.stderr[-3000:]
    names, got = read_descriptors(out)
    ref_names, ref = read_descriptors(cpu_reference)
    assert names == ref_names
    assert np.abs(got - ref).max() < 1e-4


@pytest.mark.parametrize("precision", ["fp32", "bf16"])
def test_pairs_cli_on_cuda_equals_the_cpu(tmp_path: Path, precision: str) -> None:
    from megaloc_sfm.cli.pairs import main as pairs_cli

    g = torch.Generator().manual_seed(4)
    x = torch.nn.functional.normalize(torch.randn(3000, 8448, generator=g), dim=1).numpy()
    x[2000:2100] = x[:100]  # exact duplicates retrieve each other first
    names = [f"img{i:05d}.jpg" for i in range(len(x))]
    h5 = write_h5(tmp_path / "feats.h5", dict(zip(names, x, strict=True)))
    runs = {}
    for device in ("cpu", "cuda"):
        out = tmp_path / f"{device}.txt"
        argv = ["--descriptors", str(h5), "--num", "10", "--output", str(out), "--no-unique"]
        prec = precision if device == "cuda" else "fp32"
        assert pairs_cli([*argv, "--device", device, "--precision", prec]) == 0
        rows: dict[str, list[str]] = {}
        for a, b in read_pairs(out):
            rows.setdefault(a, []).append(b)
        runs[device] = rows
    cpu, gpu = runs["cpu"], runs["cuda"]
    assert sorted(gpu) == sorted(cpu) == names
    assert all(gpu[names[i]][0] == names[i + 2000] for i in range(100))
    differ = [q for q in names if gpu[q] != cpu[q]]
    print(f"{precision}: {len(differ)} of {len(names)} partner lists differ from the CPU's")
    assert len(differ) <= 3
    pos = {n: i for i, n in enumerate(names)}
    for q in differ:  # only partners whose exact scores tie to float32 rounding may swap
        xd = x.astype(np.float64)
        sa = xd[[pos[n] for n in cpu[q]]] @ xd[pos[q]]
        sb = xd[[pos[n] for n in gpu[q]]] @ xd[pos[q]]
        assert np.abs(sa - sb).max() < 1e-6


def test_train_on_cuda(tmp_path: Path, data_dir: Path, fill_rule_weights: Path) -> None:
    from safetensors.torch import load_file

    from megaloc_sfm.train import toydata

    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:4])
    folders = toydata.make_folders(tmp_path / "data", photos)
    conf = {
        "seed": 1,
        "device": "cuda",
        "weights": str(fill_rule_weights),
        "datasets": [{"type": "folders", "root": str(folders)}],
        "train": {"iterations": 2, "places_per_batch": 2, "image_size": 126, "warmup": 0,
                  "lr": 1e-4, "num_workers": 0, "log_every": 1, "precision": "bf16"},
    }  # fmt: skip
    cfg = tmp_path / "gpu.yaml"
    cfg.write_text(yaml.safe_dump(conf))
    out = tmp_path / "run"
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "1"]
    cmd += ["-m", "megaloc_sfm.cli.train", "--config", str(cfg), "--output", str(out)]
    env = {**os.environ, "OMP_NUM_THREADS": "2"}
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900, env=env)
    assert proc.returncode == 0, proc.stderr[-4000:]
    assert "(nccl)" in proc.stderr
    records = [json.loads(r) for r in (out / "metrics.jsonl").read_text().splitlines()]
    losses = [r["loss"] for r in records if "loss" in r]
    print(f"losses on CUDA: {losses}")
    assert len(losses) == 2 and np.isfinite(losses).all()
    start, trained = load_file(str(fill_rule_weights)), load_file(str(out / "model.safetensors"))
    key, frozen = "aggregator.linear.weight", "backbone.blocks.0.attn.qkv.weight"
    assert not torch.equal(start[key], trained[key])
    assert torch.equal(start[frozen], trained[frozen])
