"""All-vs-all top-20 at scale: `megaloc-pairs --descriptors` against the compute floor.

For each size N (default 10k, 20k, 50k, 100k) on synthetic unit-norm 8448-d
descriptors written in hloc's HDF5 layout, every measurement runs in its own
process (so each peak RSS, the process's own ``VmHWM``, belongs to that
measurement alone and includes the Python + torch baseline, about 0.3 GB):

- ``product``: the bare float32 similarity product ``X @ X.T`` in blocks with
  no top-k (the compute floor; descriptors generated in memory, no file I/O);
- ``direct``: hloc's way, the full N x N matrix then ``torch.topk`` (only
  where the matrix takes under ``--direct-max-gb``);
- ``read``: reading the HDF5 file alone (``list_names`` + ``read_descriptors``);
- ``pairs-fp32`` / ``pairs-bf16``: the whole CLI run (read, top-k, write);
  bf16's pairs are compared with fp32's;
- with ``--faiss``: ``--index faiss`` runs (Flat, and an IVF/PQ factory) with
  their recall of the exact top-20.

    python benchmarks/retrieval_scale.py --sizes 10000 20000
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

DIM = 8448
K = 20


def descriptors(n: int, seed: int = 0):
    """Unit-norm float32 ``[n, DIM]`` (generated in blocks to keep the peak low)."""
    import torch

    g = torch.Generator().manual_seed(seed)
    x = torch.empty(n, DIM)
    for s in range(0, n, 4096):
        b = torch.randn(min(4096, n - s), DIM, generator=g)
        x[s : s + len(b)] = b / b.norm(dim=1, keepdim=True)
    return x


def write_h5(path: Path, n: int) -> float:
    import h5py

    x = descriptors(n).numpy()
    t = time.perf_counter()
    with h5py.File(path, "w", libver="latest") as f:
        for i in range(n):
            g = f.create_group(f"img{i:06d}.jpg")
            g.create_dataset("global_descriptor", data=x[i])
            g.create_dataset("image_size", data=[640, 480])
    return time.perf_counter() - t


def child(kind: str, n: int, h5: str, out: str, extra: list[str], device: str = "cpu") -> dict:
    import torch

    from megaloc_sfm.devices import exact_fp32
    from megaloc_sfm.retrieval import block_sizes

    dev = torch.device(device)

    def sync() -> None:
        if dev.type == "cuda":
            torch.cuda.synchronize(dev)

    res: dict = {}
    if kind == "product":  # the floor: float32 products of the descriptors already on the device
        x = descriptors(n).to(dev)
        qb, db = block_sizes(n, n, 512)
        buf = torch.empty(qb * db, device=dev)
        sync()
        t = time.perf_counter()
        with exact_fp32():
            for q0 in range(0, n, qb):
                for d0 in range(0, n, db):
                    a, b = x[q0 : q0 + qb], x[d0 : d0 + db]
                    torch.mm(a, b.T, out=buf[: len(a) * len(b)].view(len(a), len(b)))
            sync()
        res["s"] = time.perf_counter() - t
    elif kind == "direct":
        x = descriptors(n).to(dev)
        sync()
        t = time.perf_counter()
        with exact_fp32():
            S = x @ x.T
            S.fill_diagonal_(-float("inf"))
            torch.topk(S, K, dim=1)
            sync()
        res["s"] = time.perf_counter() - t
    elif kind == "read":
        from megaloc_sfm.io.h5 import list_names, read_descriptors

        t = time.perf_counter()
        read_descriptors(h5, list_names(h5))
        res["s"] = time.perf_counter() - t
    elif kind == "pairs":
        from megaloc_sfm.cli.pairs import main

        t = time.perf_counter()
        argv = ["--descriptors", h5, "--num", str(K), "--output", out, "--overwrite", *extra]
        argv += ["--device", device]
        res["rc"] = main(argv)
        res["s"] = time.perf_counter() - t
    res["peak_gb"] = own_peak_gb()
    if dev.type == "cuda":
        res["gpu_peak_gb"] = torch.cuda.max_memory_allocated(dev) / 2**30
    return res


def own_peak_gb() -> float:
    """This process's peak resident memory (GB), its own only.

    ``ru_maxrss`` would not do: Linux carries the parent's resident size at fork into
    the child's ``ru_maxrss`` across exec, so a child started by a parent that had
    held the descriptors would report the parent's peak. ``VmHWM`` belongs to the
    process's own address space (fallback: ``ru_maxrss``, where /proc is absent).
    """
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 2**20  # kB
    except OSError:
        pass
    import resource  # POSIX only; ru_maxrss is in bytes on macOS, in kB elsewhere

    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    return peak / 2**30 if sys.platform == "darwin" else peak / 2**20


def spawn(
    kind: str, n: int, h5: Path, out: Path, extra: list[str] = (), device: str = "cpu"
) -> dict:
    cmd = [sys.executable, __file__, "--child", kind, "--n", str(n), "--h5", str(h5)]
    cmd += ["--device", device]
    cmd += ["--out", str(out), "--", *extra]
    proc = subprocess.run(cmd, capture_output=True, text=True, env={**os.environ})
    if proc.returncode:
        raise RuntimeError(f"{kind} failed:\n{proc.stderr[-3000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _rows(path: Path) -> dict[str, list[str]]:
    from megaloc_sfm.io.pairs import read_pairs

    out: dict[str, list[str]] = {}
    for q, d in read_pairs(path):
        out.setdefault(q, []).append(d)
    return out


def agreement(a: Path, b: Path, n: int, tol: float = 1e-6) -> dict:
    """How far the bf16 pairs ``b`` agree with the fp32 pairs ``a`` (the files' partner lists).

    ``identical``: fraction of queries with the same partners in the same order.
    ``within_rounding``: fraction whose lists, re-scored exactly (float64), have the same score
    at every rank within ``tol``: where they differ, they differ only in the order of partners
    whose scores tie to float32 rounding (the fp32 order itself then depends on the summation
    order of the product, i.e. on the block sizes). ``max_deficit``: the largest amount by which
    a bf16 list's exact score at some rank falls below the fp32 list's (0 when it never does).
    """
    import torch

    ra, rb = _rows(a), _rows(b)
    differ = [q for q in ra if ra[q] != rb.get(q)]
    res = {
        "identical": 1 - len(differ) / max(1, len(ra)),
        "queries_differing": len(differ),
        "tolerance": tol,
    }
    if not differ:
        return {**res, "within_rounding": 1.0, "max_deviation": 0.0, "max_deficit": 0.0}
    x = descriptors(n)  # the same seeded descriptors the file was written from

    def exact(q: str, partners: list[str]) -> torch.Tensor:
        v = x[[int(p[3:9]) for p in partners]].double()  # names are img000123.jpg
        return v @ x[int(q[3:9])].double()

    deviations, deficits = [], []
    for q in differ:
        sa, sb = exact(q, ra[q]), exact(q, rb.get(q, []))
        if len(sa) != len(sb):
            deviations.append(float("inf"))
            deficits.append(float("inf"))
            continue
        deviations.append(float((sa - sb).abs().max()))
        deficits.append(float((sa - sb).max()))
    within = sum(d <= tol for d in deviations)
    return {
        **res,
        "within_rounding": 1 - (len(differ) - within) / max(1, len(ra)),
        "max_deviation": max(deviations),
        "max_deficit": max(0.0, max(deficits)),
    }


def recall(exact: Path, approx: Path) -> float:
    """Mean fraction of the exact partners (unordered pairs) that the approximate file has."""
    from megaloc_sfm.io.pairs import read_pairs

    e = {frozenset(p) for p in read_pairs(exact)}
    a = {frozenset(p) for p in read_pairs(approx)}
    return len(e & a) / max(1, len(e))


def bench(n: int, work: Path, args: argparse.Namespace) -> dict:
    h5 = work / f"feats{n}.h5"
    row: dict = {"n": n, "desc_gb": n * DIM * 4 / 2**30}
    row["write_h5_s"] = write_h5(h5, n)
    fp32, bf16 = work / f"fp32_{n}.txt", work / f"bf16_{n}.txt"
    runs = {
        "product": ("product", fp32, []),
        "direct": ("direct", fp32, []),
        "read": ("read", fp32, []),
        "pairs-fp32": ("pairs", fp32, []),
        "pairs-bf16": ("pairs", bf16, ["--precision", "bf16"]),
    }
    if n * n * 4 / 2**30 > args.direct_max_gb:
        del runs["direct"]
    # interleaved repeats, fastest kept: the machine is shared, so one slow run
    # says more about the neighbours than about the code
    for _ in range(args.repeat):
        for key, (kind, out, extra) in runs.items():
            r = spawn(kind, n, h5, out, extra, args.device)
            if key not in row or r["s"] < row[key]["s"]:
                row[key] = r
    row["bf16_agreement"] = agreement(fp32, bf16, n)
    if args.faiss:
        for name, fac in (("faiss-flat", "Flat"), ("faiss-ivfpq", args.faiss_factory)):
            out = work / f"{name}_{n}.txt"
            extra = ["--index", "faiss", "--faiss-factory", fac, "--nprobe", str(args.nprobe)]
            row[name] = spawn("pairs", n, h5, out, extra, "cpu")
            row[name]["recall"] = recall(fp32, out)
    h5.unlink()
    return row


def report(row: dict) -> None:
    floor = row["product"]["s"]
    limit = 3 * row["desc_gb"] + 0.5
    print(
        f"\nN={row['n']}: descriptors {row['desc_gb']:.2f} GB float32, memory target {limit:.2f} GB"
    )
    print(f"  writing the h5 (setup, not timed): {row['write_h5_s']:.1f} s")
    for key in (
        "product",
        "direct",
        "read",
        "pairs-fp32",
        "pairs-bf16",
        "faiss-flat",
        "faiss-ivfpq",
    ):
        if key in row:
            r = row[key]
            extra = f", recall {r['recall']:.4f}" if "recall" in r else ""
            if "gpu_peak_gb" in r:
                extra += f", GPU peak {r['gpu_peak_gb']:.2f} GB"
            print(
                f"  {key:12s} {r['s']:8.2f} s  = {r['s'] / floor:5.2f} x product   "
                f"peak RSS {r['peak_gb']:.2f} GB = {r['peak_gb'] / limit:.2f} x target{extra}"
            )
    ag = row["bf16_agreement"]
    print(
        f"  bf16 pairs identical to fp32 for {100 * ag['identical']:.3f}% of queries, equal up to "
        f"the order of float32 ties (exact scores within {ag['tolerance']:g}) for "
        f"{100 * ag['within_rounding']:.3f}%; largest exact-score deficit {ag['max_deficit']:.2e}"
    )


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--sizes", type=int, nargs="+", default=[10_000, 20_000, 50_000, 100_000])
    p.add_argument("--direct-max-gb", type=float, default=4.0)
    p.add_argument("--repeat", type=int, default=2, help="runs per measurement (fastest kept)")
    p.add_argument("--faiss", action="store_true", help="also time --index faiss (needs faiss)")
    p.add_argument("--faiss-factory", default="IVF1024,PQ64")
    p.add_argument("--nprobe", type=int, default=32)
    p.add_argument("--workdir", type=Path, default=None)
    p.add_argument(
        "--device", default="cpu", help="where the product, direct and pairs runs compute (cuda)"
    )
    p.add_argument("--json", type=Path, help="also write the results here")
    p.add_argument("--child", help=argparse.SUPPRESS)
    p.add_argument("--n", type=int, help=argparse.SUPPRESS)
    p.add_argument("--h5", help=argparse.SUPPRESS)
    p.add_argument("--out", help=argparse.SUPPRESS)
    p.add_argument("extra", nargs="*", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.child:
        print(json.dumps(child(args.child, args.n, args.h5, args.out, args.extra, args.device)))
        return
    import torch

    print(f"torch {torch.__version__}, {torch.get_num_threads()} threads, {os.cpu_count()} CPUs")
    rows = []
    if args.workdir is not None:
        args.workdir.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=args.workdir) as tmp:
        for n in args.sizes:
            rows.append(bench(n, Path(tmp), args))
            report(rows[-1])
    if args.json:
        import platform

        meta = {
            "date": time.strftime("%Y-%m-%d %H:%M"),
            "torch": torch.__version__,
            "threads": torch.get_num_threads(),
            "cpus": os.cpu_count(),
            "machine": platform.processor() or platform.machine(),
            "device": args.device,
            "gpu": torch.cuda.get_device_name() if args.device.startswith("cuda") else None,
            "repeat": args.repeat,
        }
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1))


if __name__ == "__main__":
    main()
