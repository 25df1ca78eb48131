"""Image reading + preprocessing speed: the exact path against the ``-fast`` presets.

What bounds megaloc-extract on a GPU is the image loader (decoding and resizing in the
DataLoader workers), not the model. For each variant of the 322x322 preset:

- ``exact`` (``megaloc``): the whole image decoded, converted to float, resized (bilinear,
  antialiased);
- ``uint8`` (``preprocessing.resize_uint8``): the same resize run on the 8-bit pixels;
- ``fast`` (``megaloc-fast``): ``resize_uint8`` and a JPEG decoded at 1/2, 1/4 or 1/8 scale
  while at least twice the network input (``preprocessing.jpeg_draft``),

it measures, in one process with the variants interleaved (so a neighbour's load falls on all
of them alike):

- ``ms/image``: one thread, ``megaloc_sfm.extract.load_image`` (what a worker runs per image),
  the best of ``--repeats`` rounds, on the bundled photos (about 1 Mpx) and on phone-size
  copies (4032x3024: one bundled photo enlarged and saved as a quality-90 JPEG, a stand-in
  for timing only);
- ``loader images/s``: ``extract.ImageDataset`` through a DataLoader with ``--workers``
  processes over ``--copies`` phone-size files (no model: what a GPU would be fed at most),
  the best of ``--loader-rounds`` rounds, the variants alternating.

How much the network input moves is measured on the real photos only (the enlarged copy has
no fine detail): PSNR and the largest difference, in 8-bit levels, from the exact input, for
the 322 / 224 / 168 presets (at 168 these photos are decoded at 1/2 scale, at 322 and 224
whole), next to the same measure for each photo saved again as a quality-90 JPEG (the size of
the change a photo's JPEG compression makes anyway). With ``--weights``, also the cosine
between the exact and the fast descriptors of each photo, and with ``--extract N`` the wall
time of a whole ``extract.run`` (bf16, as megaloc-extract runs it) over N phone-size copies,
``megaloc`` against ``megaloc-fast``: the model and the reading processes then share the
machine's cores, as they do for a user of a CPU-only machine.

    python benchmarks/preprocess_speed.py [--weights W [--extract 32]] \
        [--json benchmarks/results/preprocess_speed_cpu.json]
"""

from __future__ import annotations

import argparse
import json
import platform
import tempfile
import time
from datetime import date
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parents[1]
PHOTOS = ROOT / "data" / "sacre_coeur"
PHONE = (4032, 3024)
VARIANTS = {"exact": {}, "uint8": {"resize_uint8": True}, "fast": None}


def confs(preset: str) -> dict[str, dict]:
    from megaloc_sfm.config import merge_conf
    from megaloc_sfm.extract import get_conf

    base = get_conf(preset)
    out = {}
    for name, change in VARIANTS.items():
        out[name] = (
            get_conf(f"{preset}-fast")
            if change is None
            else merge_conf(base, {"preprocessing": change})
        )
    return out


def phone_copies(folder: Path, n: int) -> list[Path]:
    from PIL import Image

    src = sorted(PHOTOS.glob("*.jpg"))[0]
    big = Image.open(src).convert("RGB").resize(PHONE, Image.LANCZOS)
    paths = []
    for i in range(n):
        path = folder / f"phone{i:03d}.jpg"
        big.save(path, quality=90)
        paths.append(path)
    return paths


def per_image_ms(files: list[Path], variants: dict[str, dict], repeats: int) -> dict[str, float]:
    from megaloc_sfm.extract import load_image

    best = dict.fromkeys(variants, float("inf"))
    for conf in variants.values():  # warm-up
        load_image(files[0], conf)
    for _ in range(repeats):
        for name, conf in variants.items():
            t0 = time.perf_counter()
            for f in files:
                load_image(f, conf)
            best[name] = min(best[name], (time.perf_counter() - t0) / len(files) * 1e3)
    return best


def loader_rate(files: list[Path], conf: dict, workers: int) -> float:
    from megaloc_sfm.extract import ImageDataset

    data = ImageDataset(files[0].parent, [f.name for f in files], conf)
    dl = torch.utils.data.DataLoader(data, batch_size=8, num_workers=workers, collate_fn=list)
    t0 = time.perf_counter()
    n = sum(len(batch) for batch in dl)
    return n / (time.perf_counter() - t0)


def _compare(exact: torch.Tensor, other: torch.Tensor) -> tuple[float, float, float]:
    """PSNR (dB), the largest difference and the largest one off the last row and column
    (8-bit levels) of two network inputs."""
    from megaloc_sfm.models.megaloc import IMAGENET_STD

    d = (other - exact) * torch.tensor(IMAGENET_STD).view(3, 1, 1)  # in [0, 1] pixel units
    psnr = float(10 * torch.log10(1 / d.pow(2).mean().clamp_min(1e-12)))
    return psnr, float(d.abs().max()) * 255, float(d[:, :-1, :-1].abs().max()) * 255


def input_differences(preset: str, folder: Path) -> dict[str, dict]:
    """Per variant: PSNR (min, mean) and max |difference| in 8-bit levels from exact, and the
    same for the exact input of each photo saved again as a quality-90 JPEG (for scale)."""
    from PIL import Image

    from megaloc_sfm.extract import load_image
    from megaloc_sfm.io.pixels import read_image_reduced

    variants = confs(preset)
    out = {}
    files = sorted(PHOTOS.glob("*.jpg"))
    for name in ("uint8", "fast", "jpeg_q90_resave"):
        psnr, worst, inner, reduced = [], 0.0, 0.0, 0
        for f in files:
            exact, _ = load_image(f, variants["exact"])
            if name == "jpeg_q90_resave":
                again = folder / f"q90-{f.name}"
                Image.open(f).save(again, quality=90, exif=Image.open(f).getexif())
                other, _ = load_image(again, variants["exact"])
            else:
                other, _ = load_image(f, variants[name])
            p, w, w_in = _compare(exact, other)
            psnr.append(p)
            worst, inner = max(worst, w), max(inner, w_in)
            if name == "fast":
                shape = tuple(exact.shape[-2:])
                small, size, _ = read_image_reduced(f, min_hw=lambda h, w, s=shape: s)
                reduced += small.shape[1] < size[0]
        out[name] = {
            "psnr_min_db": round(min(psnr), 1),
            "psnr_mean_db": round(float(np.mean(psnr)), 1),
            "max_abs_levels": round(worst, 1),
            "max_abs_levels_inner": round(inner, 1),  # the last row and column aside
            **({"photos_decoded_smaller": reduced} if name == "fast" else {}),
        }
    return out


def descriptor_cosines(weights: str, preset: str) -> dict[str, float]:
    from megaloc_sfm.extract import load_image
    from megaloc_sfm.weights import load_megaloc

    model, _ = load_megaloc(weights, "cpu")
    model.eval()
    variants = confs(preset)
    files = sorted(PHOTOS.glob("*.jpg"))
    out = {}
    with torch.no_grad():
        desc = {
            name: torch.cat([model(load_image(f, c)[0][None]) for f in files])
            for name, c in variants.items()
        }
    for name in ("uint8", "fast"):
        out[name] = round(float((desc[name] * desc["exact"]).sum(1).min()), 5)
    out["different_photos_max"] = round(
        float((desc["exact"] @ desc["exact"].T).fill_diagonal_(-1).max()), 4
    )
    return out


def extraction_seconds(
    weights: str, files: list[Path], names: tuple[str, ...], rounds: int, workers: int
) -> dict[str, float]:
    """Wall seconds of a whole ``extract.run`` over ``files`` (bf16, batch 8, ``workers``
    reading processes, the model loaded once) per preset variant, the best of ``rounds``
    alternating rounds, each into a new file."""
    from megaloc_sfm.extract import get_conf, run
    from megaloc_sfm.weights import load_megaloc

    model, info = load_megaloc(weights, "cpu")
    best = dict.fromkeys(names, float("inf"))
    with tempfile.TemporaryDirectory() as out:
        for r in range(rounds):
            for name in names:
                conf = get_conf(name)
                conf.update(precision="bf16", batch_size=8, num_workers=workers)
                t0 = time.perf_counter()
                report = run(
                    conf,
                    files[0].parent,
                    Path(out) / f"{name}-{r}.h5",
                    image_list=[f.name for f in files],
                    model=model,
                    weights_info=info,
                )
                assert report.ok and len(report.extracted) == len(files)
                best[name] = min(best[name], time.perf_counter() - t0)
    return {k: round(v, 1) for k, v in best.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--copies", type=int, default=16, help="phone-size files for the loader")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--loader-rounds", type=int, default=3)
    parser.add_argument("--weights", default=None, help="also compare descriptors (slow on CPU)")
    parser.add_argument(
        "--extract", type=int, default=0, help="with --weights: time megaloc-extract on N copies"
    )
    parser.add_argument("--json", default=None)
    args = parser.parse_args()
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    variants = confs("megaloc")
    rows: dict = {"ms_per_image": {}, "loader_images_per_s": {}}
    with tempfile.TemporaryDirectory() as tmp:
        phones = phone_copies(Path(tmp), args.copies)
        photos = sorted(PHOTOS.glob("*.jpg"))
        rows["ms_per_image"]["photos_1mpx"] = per_image_ms(photos, variants, args.repeats)
        rows["ms_per_image"]["phone_12mpx"] = per_image_ms(phones[:4], variants, args.repeats)
        rates: dict[str, float] = dict.fromkeys(variants, 0.0)
        for _ in range(args.loader_rounds):  # the variants alternate; the best round is kept
            for name, conf in variants.items():
                rates[name] = max(rates[name], loader_rate(phones, conf, args.workers))
        rows["loader_images_per_s"] = {k: round(v, 1) for k, v in rates.items()}
        presets = ("megaloc", "megaloc-224", "megaloc-168")
        rows["input_vs_exact"] = {p: input_differences(p, Path(tmp)) for p in presets}
        if args.weights and args.extract:
            torch.set_num_threads(threads)  # as megaloc-extract runs: every core
            files = phones if args.extract <= len(phones) else phone_copies(Path(tmp), args.extract)
            rows["extract_seconds"] = extraction_seconds(
                args.weights, files[: args.extract], ("megaloc", "megaloc-fast"), 2, args.workers
            )
            rows["extract_seconds"]["images"] = args.extract
            torch.set_num_threads(1)
    for key in rows["ms_per_image"]:
        rows["ms_per_image"][key] = {k: round(v, 1) for k, v in rows["ms_per_image"][key].items()}
    if args.weights:
        torch.set_num_threads(threads)  # the model's forwards: every core
        rows["descriptor_cosine_vs_exact"] = {
            p: descriptor_cosines(args.weights, p) for p in ("megaloc", "megaloc-168")
        }
    for key, ms in rows["ms_per_image"].items():
        ratios = ", ".join(f"{k} {ms['exact'] / v:.1f}x" for k, v in ms.items() if k != "exact")
        print(f"{key}: " + ", ".join(f"{k} {v} ms" for k, v in ms.items()) + f" ({ratios})")
    rate = rows["loader_images_per_s"]
    print(
        f"loader, {args.workers} workers, {PHONE[0]}x{PHONE[1]}: "
        + ", ".join(f"{k} {v} img/s" for k, v in rate.items())
        + f" (fast {rate['fast'] / rate['exact']:.1f}x exact)"
    )
    print(
        json.dumps(
            {k: rows[k] for k in rows if k not in ("ms_per_image", "loader_images_per_s")}, indent=1
        )
    )
    if "extract_seconds" in rows:
        sec = rows["extract_seconds"]
        print(
            f"megaloc-extract (bf16) of {sec['images']} phone-size JPEGs: megaloc "
            f"{sec['megaloc']} s, megaloc-fast {sec['megaloc-fast']} s "
            f"({sec['megaloc'] / sec['megaloc-fast']:.2f}x)"
        )
    if args.json:
        meta = {
            "date": date.today().isoformat(),
            "machine": platform.processor() or platform.machine(),
            "torch": torch.__version__,
            "threads": 1,  # but the model's forwards (descriptors, extract): every core
            "workers": args.workers,
            "weights": args.weights or "",
        }
        Path(args.json).write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
