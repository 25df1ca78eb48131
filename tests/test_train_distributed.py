"""torch.distributed helpers under torchrun with the gloo backend (2 CPU processes)."""

from __future__ import annotations

import json
import subprocess
import sys
import textwrap

import numpy as np
from conftest import free_port, torchrun_env

from megaloc_sfm.train import distributed as dist_helpers

SCRIPT = textwrap.dedent(
    """
    import json, sys
    import torch
    from megaloc_sfm.train import distributed as d

    info = d.setup("cpu")
    torch.manual_seed(info.rank)
    params = [torch.nn.Parameter(torch.randn(5, 3)), torch.nn.Parameter(torch.randn(7)),
              torch.nn.Parameter(torch.randn(2, 2))]
    d.broadcast_parameters(params)
    for p in params:
        p.grad = torch.full_like(p, float(info.rank + 1)) * torch.arange(p.numel()).view_as(p)
    d.average_gradients(params, bucket=10)  # several buckets, one tensor larger than a bucket
    mean = d.reduce_mean(float(info.rank), torch.device("cpu"))
    # the logged loss and per-dataset losses: every value averaged over the ranks
    means = d.reduce_means([float(info.rank), 10.0 * info.rank + 1.0], torch.device("cpu"))
    out = {"rank": info.rank, "world": info.world_size, "mean": mean, "means": means,
           "values": [p.detach().flatten().tolist() for p in params],
           "grads": [p.grad.flatten().tolist() for p in params]}
    json.dump(out, open(sys.argv[1] + f"/rank{info.rank}.json", "w"))
    d.teardown()
    """
)


def test_gloo_two_ranks_average_gradients(tmp_path):
    script = tmp_path / "worker.py"
    script.write_text(SCRIPT)
    env = torchrun_env(tmp_path)
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "torch.distributed.run",
            "--nproc_per_node",
            "2",
            "--master_port",
            str(free_port()),
            str(script),
            str(tmp_path),
        ],
        capture_output=True,
        text=True,
        timeout=300,
        env=env,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0, r1 = (json.loads((tmp_path / f"rank{r}.json").read_text()) for r in (0, 1))
    assert (r0["world"], r1["world"]) == (2, 2)
    assert r0["mean"] == r1["mean"] == 0.5
    assert r0["means"] == r1["means"] == [0.5, 6.0]
    assert r0["values"] == r1["values"]  # rank 0's parameters everywhere
    for g0, g1 in zip(r0["grads"], r1["grads"], strict=True):
        assert g0 == g1
        assert np.allclose(g0, 1.5 * np.arange(len(g0)))  # mean of (1, 2) x index


def test_single_process_helpers_are_no_ops(monkeypatch):
    import torch

    monkeypatch.delenv("WORLD_SIZE", raising=False)
    info = dist_helpers.setup("cpu")
    assert (info.rank, info.world_size, info.is_main) == (0, 1, True)
    p = torch.nn.Parameter(torch.ones(3))
    p.grad = torch.full((3,), 2.0)
    dist_helpers.average_gradients([p])
    assert p.grad.tolist() == [2.0, 2.0, 2.0]
    assert dist_helpers.reduce_mean(3.0, torch.device("cpu")) == 3.0
    assert dist_helpers.reduce_means([3.0, 4.0], torch.device("cpu")) == [3.0, 4.0]


GATHER = textwrap.dedent(
    """
    import json, sys
    import torch
    from megaloc_sfm.train import distributed as d
    from megaloc_sfm.train.mining import gather_shares, share

    info = d.setup("cpu")
    out = {}
    for total in (5, 1):  # uneven shares; with 1 place, rank 1 describes none
        full = torch.arange(total * 3, dtype=torch.float32).view(total, 3)
        local = full[share(total, info.rank, info.world_size)]
        out[total] = gather_shares(local, total).tolist()
    json.dump(out, open(sys.argv[1] + f"/gather{info.rank}.json", "w"))
    d.teardown()
    """
)


def test_gloo_ranks_mine_with_the_same_descriptors(tmp_path):
    """Each rank describes its share of the places of an MSLS refresh; every rank gets all."""
    script = tmp_path / "gather.py"
    script.write_text(GATHER)
    cmd = [sys.executable, "-m", "torch.distributed.run", "--nproc_per_node", "2"]
    cmd += ["--master_port", str(free_port()), str(script), str(tmp_path)]
    proc = subprocess.run(
        cmd, capture_output=True, text=True, timeout=300, env=torchrun_env(tmp_path)
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    r0, r1 = (json.loads((tmp_path / f"gather{r}.json").read_text()) for r in (0, 1))
    assert r0 == r1
    assert r0["5"] == np.arange(15).reshape(5, 3).tolist() and r0["1"] == [[0.0, 1.0, 2.0]]
