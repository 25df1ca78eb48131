"""Memory and speed of the paper's per-sub-batch backward versus one summed backward.

Trains MegaLoc (last 4 blocks + SALAD + linear, the rest frozen) on random
images: ``--subbatches`` sub-batches of ``--batch`` images (``--places``
places x 4) at ``--size`` px per iteration, bf16 autocast on GPU. Reports
seconds per iteration and peak GPU memory for both ways of backpropagating:

- per-sub-batch: ``loss_i.backward()`` after each sub-batch (activations
  freed before the next sub-batch), one optimizer step;
- summed: ``(loss_1 + ... + loss_n).backward()``, one optimizer step.

Paper setting (GPU): ``python benchmarks/train_memory.py`` (6 x 128 images at 224).
CPU exercise: ``python benchmarks/train_memory.py --device cpu --subbatches 2 --places 2
--size 126 --iterations 1 --warmup 0``.
"""

from __future__ import annotations

import argparse
import json
import time

import torch


def run_mode(model, opt, mode: str, args, device: torch.device) -> dict[str, float]:
    from megaloc_sfm.train.loop import accumulate_step
    from megaloc_sfm.train.losses import MultiSimilarity, make_labels
    from megaloc_sfm.train.trainable import forward_train

    loss_fn = MultiSimilarity()
    labels = make_labels(args.places, 4, device)
    amp = device.type == "cuda"
    g = torch.Generator(device="cpu").manual_seed(0)
    batches = [
        torch.randn(args.places * 4, 3, args.size, args.size, generator=g)
        for _ in range(args.subbatches)
    ]

    def forward(x):
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            return forward_train(model, x.to(device, non_blocking=True))

    def step():
        opt.zero_grad(set_to_none=True)
        if mode == "per-sub-batch":
            accumulate_step(forward, [(x, labels) for x in batches], loss_fn)
        else:
            total = sum(loss_fn(forward(x), labels).loss for x in batches)
            total.backward()
        opt.step()

    for _ in range(args.warmup):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
    t0 = time.perf_counter()
    for _ in range(args.iterations):
        step()
    if device.type == "cuda":
        torch.cuda.synchronize()
    sec = (time.perf_counter() - t0) / args.iterations
    peak = torch.cuda.max_memory_allocated() / 2**30 if device.type == "cuda" else float("nan")
    return {"sec_per_iter": sec, "peak_gib": peak}


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    p.add_argument("--weights", default=None, help="checkpoint (default: fill-rule weights)")
    p.add_argument("--subbatches", type=int, default=6)
    p.add_argument("--places", type=int, default=32, help="places per sub-batch (x4 images)")
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--iterations", type=int, default=5)
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--modes", default="per-sub-batch,summed")
    p.add_argument("--json", help="also write the results here")
    args = p.parse_args(argv)

    from megaloc_sfm.models.megaloc import MegaLoc
    from megaloc_sfm.testing import fill_rule_state_dict
    from megaloc_sfm.train.loop import make_optimizer
    from megaloc_sfm.train.trainable import set_trainable

    device = torch.device(args.device)
    results = {
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "subbatches": args.subbatches,
        "images_per_subbatch": args.places * 4,
        "size": args.size,
    }
    for mode in args.modes.split(","):
        model = MegaLoc()
        if args.weights:
            from megaloc_sfm.weights import load_state_dict

            model.load_state_dict(load_state_dict(args.weights))
        else:
            model.load_state_dict(fill_rule_state_dict())
        model.to(device).train()
        params = [model.get_parameter(n) for n in set_trainable(model)]
        opt = make_optimizer(params, 1e-5, 1e-4)
        if device.type == "cuda":
            torch.cuda.empty_cache()
        try:
            results[mode] = run_mode(model, opt, mode, args, device)
        except torch.OutOfMemoryError:
            results[mode] = {"sec_per_iter": float("nan"), "peak_gib": float("inf"), "oom": True}
        print(
            f"{mode:>14}: {results[mode]['sec_per_iter']:.3f} s/iter, "
            f"peak {results[mode]['peak_gib']:.2f} GiB",
            flush=True,
        )
        del model, opt, params
    a, b = results.get("per-sub-batch"), results.get("summed")
    if a and b:
        mem = results["memory_ratio_summed_over_per_sub_batch"] = b["peak_gib"] / a["peak_gib"]
        tim = results["time_ratio_summed_over_per_sub_batch"] = (
            b["sec_per_iter"] / a["sec_per_iter"]
        )
        print(f"summed / per-sub-batch: memory x{mem:.2f}, time x{tim:.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
