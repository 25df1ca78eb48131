"""MegaLoc inference speed and memory: ours against the reference code, in one run.

Variants (the same weights, 322x322 by default):

- ``naive fp32``: explicit attention matrix and SALAD's repeat-based aggregation
  (the reference with an older DINOv2 hub revision);
- ``reference fp32``: ``scaled_dot_product_attention`` (what the current DINOv2
  hub code that gberton/MegaLoc loads runs) and SALAD's repeat-based aggregation,
  i.e. the reference code as it runs today: **the baseline of every ratio**;
- ``ours fp32``: ``scaled_dot_product_attention`` and one einsum for SALAD;
- ``ours bf16`` / ``ours fp16``: ours under autocast with the Linear / Conv2d
  weights cast once, as megaloc-extract runs it (``extract_env.cast_for_autocast``).

Speed: every variant lives in one process and the timed runs alternate between
them (one forward of each variant per round, after a warm-up of each), so a
neighbour's load on a shared machine falls on all of them alike; the best of
``--iters`` rounds is kept, in wall-clock seconds and in process CPU seconds
(the latter is the steadier on a loaded machine; on CUDA only wall clock).
Memory: each variant in its own child process (the reduced-precision ones cast
the model in place, as megaloc-extract does), its first forward measured from
the RSS before it (CPU: Linux ``clear_refs`` / ``VmHWM``; CUDA:
``max_memory_allocated``), so allocator caches of a warm-up do not hide any of it.

    python benchmarks/model_speed.py                      # CPU, batch 1, 8, 32
    python benchmarks/model_speed.py --device cuda --precisions fp32 bf16 fp16
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import subprocess
import sys
import time
from datetime import date

import torch

PRECISIONS = ("fp32", "bf16", "fp16")  # megaloc_sfm.extract_env.PRECISIONS
BASELINE = "reference fp32"
#: the baselines: variant -> (fused attention, fused aggregation); "ours *" fuse both
FIXED = {"naive fp32": (False, False), "reference fp32": (True, False)}


def build(device: str):
    """The fill-rule MegaLoc (fused flags switched per variant) on ``device``, eval mode."""
    from megaloc_sfm.models.megaloc import MegaLoc
    from megaloc_sfm.testing import fill_rule_state_dict

    with torch.device("meta"):
        model = MegaLoc(fused=True)
    sd = fill_rule_state_dict({k: v.shape for k, v in model.state_dict().items()})
    model.load_state_dict(sd, assign=True)
    return model.to(device).eval()


def set_fused(model, attention: bool, aggregation: bool) -> None:
    for block in model.backbone.blocks:
        block.attn.fused = attention
    model.aggregator.agg.fused = aggregation


def variants(precisions: list[str]) -> list[str]:
    return [*FIXED, *(f"ours {p}" for p in precisions)]


def runner(name: str, base, device: str, copy_weights: bool = True):
    """A function that runs ``name``'s forward on its input, synchronised. A reduced-precision
    variant casts a copy of ``base`` (``copy_weights``, for the timings that share ``base``) or
    ``base`` itself, as megaloc-extract casts the model it loaded."""
    from megaloc_sfm.extract_env import autocast_for, cast_for_autocast

    precision = name.split()[-1]
    if name in FIXED:
        attention, aggregation = FIXED[name]
        model = base
    else:
        attention, aggregation = True, True
        model = copy.deepcopy(base) if copy_weights and precision != "fp32" else base
        model = cast_for_autocast(model, precision)
    dev = torch.device(device)

    def step(x: torch.Tensor) -> torch.Tensor:
        set_fused(model, attention, aggregation)
        with torch.inference_mode(), autocast_for(precision, dev):
            out = torch.nn.functional.normalize(model(x).float(), dim=-1)
        if device == "cuda":
            torch.cuda.synchronize()
        return out

    return step


def timings(args: argparse.Namespace, batch: int) -> dict[str, dict]:
    """Interleaved rounds of every variant in this process: best wall / CPU seconds, outputs."""
    base = build(args.device)
    x = torch.randn(batch, 3, args.size, args.size, generator=torch.Generator().manual_seed(1))
    x = x.to(args.device)
    names = variants(args.precisions)
    steps = {n: runner(n, base, args.device) for n in names}
    out = {n: {"wall": [], "cpu": [], "descriptors": steps[n](x)} for n in names}  # warm-up
    for _ in range(args.iters):
        for n in names:
            wall, cpu = time.perf_counter(), time.process_time()
            steps[n](x)
            out[n]["wall"].append(time.perf_counter() - wall)
            out[n]["cpu"].append(time.process_time() - cpu)
    return {
        n: {"wall_s": min(r["wall"]), "cpu_s": min(r["cpu"]), "descriptors": r["descriptors"]}
        for n, r in out.items()
    }


def memory(device: str, name: str, batch: int, size: int) -> dict:
    """Peak memory of ``name``'s first forward at ``batch``, in this (child) process, in MB."""
    base = build(device)
    x = torch.randn(batch, 3, size, size, generator=torch.Generator().manual_seed(1)).to(device)
    step = runner(name, base, device, copy_weights=False)
    if device == "cuda":
        torch.cuda.synchronize()
        torch.cuda.reset_peak_memory_stats()
        before = torch.cuda.memory_allocated() / 2**20
    else:
        before = reset_peak_rss()
    step(x)
    peak = torch.cuda.max_memory_allocated() / 2**20 if device == "cuda" else peak_rss_mb()
    return {"peak_mb": peak, "inference_mb": peak - before}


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
        import resource  # POSIX only; ru_maxrss is in bytes on macOS, in kB elsewhere

        peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
        return peak / 2**20 if sys.platform == "darwin" else peak / 1024


def _status_mb(key: str) -> float:
    with open("/proc/self/status") as fd:
        for line in fd:
            if line.startswith(key + ":"):
                return int(line.split()[1]) / 1024
    raise OSError(f"{key} not in /proc/self/status")


def child_memory(args: argparse.Namespace, name: str, batch: int) -> dict:
    cmd = [sys.executable, __file__, "--child", f"{name},{batch}"]
    cmd += ["--device", args.device, "--size", str(args.size)]
    out = subprocess.run(cmd, capture_output=True, text=True, check=True)
    return json.loads(out.stdout.strip().splitlines()[-1])


def rows_for(args: argparse.Namespace, batch: int) -> list[dict]:
    times = timings(args, batch)
    base, naive = times[BASELINE], times["naive fp32"]
    ref = base["descriptors"].cpu()
    ours32 = times["ours fp32"]["descriptors"].cpu()
    rows = []
    for name, t in times.items():
        d = t["descriptors"].cpu()
        mem = child_memory(args, name, batch)
        rows.append(
            {
                "batch": batch,
                "variant": name,
                "images_per_s": batch / t["wall_s"],
                "cpu_s_per_image": t["cpu_s"] / batch,
                "speedup_vs_reference": base["wall_s"] / t["wall_s"],
                "cpu_speedup_vs_reference": base["cpu_s"] / t["cpu_s"],
                "speedup_vs_naive": naive["wall_s"] / t["wall_s"],
                "peak_mb": mem["peak_mb"],
                "inference_mb": mem["inference_mb"],
                "max_abs_diff_to_reference": float((d - ref).abs().max()),
                "min_cosine_to_ours_fp32": float(
                    torch.nn.functional.cosine_similarity(d, ours32).min()
                ),
            }
        )
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 8, 32])
    parser.add_argument("--precisions", nargs="+", default=["fp32", "bf16"], choices=PRECISIONS)
    parser.add_argument("--size", type=int, default=322)
    parser.add_argument("--iters", type=int, default=3, help="timed rounds; the best is kept")
    parser.add_argument("--json", default=None, help="write the figures here")
    parser.add_argument("--child", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if "fp32" not in args.precisions:
        args.precisions = ["fp32", *args.precisions]  # the reference for the cosines
    if args.child:
        name, batch = args.child.rsplit(",", 1)
        print(json.dumps(memory(args.device, name, int(batch), args.size)))
        return
    rows = [row for batch in args.batch_sizes for row in rows_for(args, batch)]
    machine = (
        torch.cuda.get_device_name() if args.device == "cuda" else platform.processor() or "CPU"
    )
    print(
        f"MegaLoc {args.size}x{args.size} on {args.device} ({machine}, "
        f"{torch.get_num_threads()} threads), torch {torch.__version__}, {date.today()}; "
        f"ratios to '{BASELINE}' (the reference code as it runs today)"
    )
    print(
        f"{'batch':>5} {'variant':<15} {'img/s':>7} {'x ref':>6} {'x ref cpu':>9} "
        f"{'peak MB':>8} {'infer MB':>8} {'max|diff|':>10} {'min cos':>9}"
    )
    for r in rows:
        print(
            f"{r['batch']:>5} {r['variant']:<15} {r['images_per_s']:>7.2f} "
            f"{r['speedup_vs_reference']:>6.2f} {r['cpu_speedup_vs_reference']:>9.2f} "
            f"{r['peak_mb']:>8.0f} {r['inference_mb']:>8.0f} "
            f"{r['max_abs_diff_to_reference']:>10.2e} {r['min_cosine_to_ours_fp32']:>9.5f}"
        )
    if args.json:
        meta = {
            "device": args.device,
            "machine": machine,
            "date": str(date.today()),
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "baseline": BASELINE,
            "iters": args.iters,
        }
        with open(args.json, "w") as fd:
            json.dump({"meta": meta, "rows": rows}, fd, indent=1)


if __name__ == "__main__":
    main()
