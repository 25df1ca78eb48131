"""MegaLoc inference speed and peak memory: fused (ours) versus the naive formulation.

Each configuration runs in its own subprocess so that peak memory is its own:
on the CPU the peak RSS during inference (reset after the weights are built,
through Linux's ``clear_refs``; "infer MB" is the part above the RSS at the
start of inference), on CUDA ``max_memory_allocated``. Prints a table and, with
``--json``, writes the figures; ratios are against the naive float32 variant
measured in the same run.

    python benchmarks/model_speed.py                      # CPU, batch 1, 8, 32 at 322x322
    python benchmarks/model_speed.py --device cuda --precisions fp32 bf16 fp16
"""

from __future__ import annotations

import argparse
import json
import platform
import resource
import subprocess
import sys
import time
from datetime import date

import torch

PRECISIONS = ("fp32", "bf16", "fp16")  # megaloc_sfm.extract_env.PRECISIONS


def measure(device: str, fused: bool, precision: str, batch: int, size: int, iters: int) -> dict:
    """Run one configuration in this process; return images/s, peak memory and descriptors."""
    from megaloc_sfm.extract_env import autocast_for
    from megaloc_sfm.models.megaloc import MegaLoc
    from megaloc_sfm.testing import fill_rule_state_dict

    torch.manual_seed(0)
    with torch.device("meta"):
        model = MegaLoc(fused=fused)
    sd = fill_rule_state_dict({k: v.shape for k, v in model.state_dict().items()})
    model.load_state_dict(sd, assign=True)
    model = model.to(device).eval()
    del sd
    x = torch.randn(batch, 3, size, size, generator=torch.Generator().manual_seed(1)).to(device)

    def step() -> torch.Tensor:
        # as megaloc-extract runs it: autocast, or float32 with TF32 kept off on CUDA
        with torch.inference_mode(), autocast_for(precision, torch.device(device)):
            out = model(x).float()
        if device == "cuda":
            torch.cuda.synchronize()
        return out

    out = step()  # warm-up
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    else:
        base = reset_peak_rss()
    times = []
    for _ in range(iters):
        start = time.perf_counter()
        out = step()
        times.append(time.perf_counter() - start)
    seconds = min(times)  # best of the runs: the least disturbed by other work on the machine
    if device == "cuda":
        peak = torch.cuda.max_memory_allocated() / 2**20
        extra = peak - torch.cuda.memory_allocated() / 2**20
    else:
        peak = peak_rss_mb()
        extra = peak - base
    return {
        "images_per_s": batch / seconds,
        "peak_mb": peak,
        "inference_mb": extra,
        "descriptors": out.cpu().tolist(),
    }


def reset_peak_rss() -> float:
    """Reset this process's peak RSS (Linux ``clear_refs``); return the RSS now, in MB.

    Without it the peak would be that of building the weights, not of inference.
    """
    try:
        with open("/proc/self/clear_refs", "w") as fd:
            fd.write("5")
    except OSError:  # not Linux: fall back to the lifetime peak
        return 0.0
    return _status_mb("VmRSS")


def peak_rss_mb() -> float:
    try:
        return _status_mb("VmHWM")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def _status_mb(key: str) -> float:
    with open("/proc/self/status") as fd:
        for line in fd:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    raise OSError(f"{key} not in /proc/self/status")


def run_child(args: argparse.Namespace, fused: bool, precision: str, batch: int) -> dict:
    cmd = [sys.executable, __file__, "--child", f"{int(fused)},{precision},{batch}"]
    cmd += ["--device", args.device, "--size", str(args.size), "--iters", str(args.iters)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=PRECISIONS)
    parser.add_argument("--size", type=int, default=322)
    parser.add_argument("--iters", type=int, default=3, help="timed runs; the best is kept")
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.child:
        fused, precision, batch = args.child.split(",")
        res = measure(args.device, fused == "1", precision, int(batch), args.size, args.iters)
        print(json.dumps(res))
        return

    rows = []
    for batch in args.batch_sizes:
        naive = run_child(args, False, "fp32", batch)
        ref = torch.tensor(naive["descriptors"])
        for precision in args.precisions:
            res = run_child(args, True, precision, batch)
            d = torch.tensor(res["descriptors"])
            rows.append(
                {
                    "batch": batch,
                    "variant": f"fused {precision}",
                    "images_per_s": res["images_per_s"],
                    "peak_mb": res["peak_mb"],
                    "inference_mb": res["inference_mb"],
                    "speedup_vs_naive_fp32": res["images_per_s"] / naive["images_per_s"],
                    "max_abs_diff": float((d - ref).abs().max()),
                    "min_cosine": float(torch.nn.functional.cosine_similarity(d, ref).min()),
                }
            )
        rows.append(
            {
                "batch": batch,
                "variant": "naive fp32",
                "images_per_s": naive["images_per_s"],
                "peak_mb": naive["peak_mb"],
                "inference_mb": naive["inference_mb"],
                "speedup_vs_naive_fp32": 1.0,
                "max_abs_diff": 0.0,
                "min_cosine": 1.0,
            }
        )
    machine = (
        torch.cuda.get_device_name() if args.device == "cuda" else platform.processor() or "CPU"
    )
    print(
        f"MegaLoc {args.size}x{args.size} on {args.device} ({machine}, "
        f"{torch.get_num_threads()} threads), torch {torch.__version__}, {date.today()}"
    )
    print(
        f"{'batch':>5} {'variant':<12} {'img/s':>8} {'peak MB':>8} {'infer MB':>8} "
        f"{'x naive':>8} {'max|diff|':>10} {'min cos':>9}"
    )
    for r in rows:
        print(
            f"{r['batch']:>5} {r['variant']:<12} {r['images_per_s']:>8.2f} {r['peak_mb']:>8.0f} "
            f"{r['inference_mb']:>8.0f} {r['speedup_vs_naive_fp32']:>8.2f} "
            f"{r['max_abs_diff']:>10.2e} {r['min_cosine']:>9.5f}"
        )
    if args.json:
        meta = {"device": args.device, "machine": machine, "date": str(date.today())}
        with open(args.json, "w") as fd:
            json.dump({"meta": meta, "rows": rows}, fd, indent=1)


if __name__ == "__main__":
    main()
