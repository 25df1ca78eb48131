"""megaloc-extend against rebuilding: new frames added to a model of the bundled Lund walk.

    python benchmarks/extend_speed.py [--weights PATH | --fill-rule] [--added 5] [--num 5]
                                      [--sequential 3] [--max-image-size 1024] [--threads 2]
                                      [--camera-mode auto] [--json FILE]

Two cases, each with ``--added`` frames held out of a reference and then added:
``inside`` (every 5th frame: photos between mapped ones) and ``end`` (the walk's last
frames: the map grown past its edge). The reference is mapped from the other frames
(megaloc-sfm, MegaLoc pairs with the ``--sequential`` temporal neighbours of each frame,
the global mapper: walks defeat the incremental one); then the frames are added four
ways, in one run:

- ``megaloc-extend`` (the reference only read; its poses kept);
- ``megaloc-extend --no-bridge`` (the photos the continued mapping leaves out stay out);
- ``megaloc-sfm`` run again on a copy of the reference's folder with every frame (what
  a megaloc-sfm user would do: the descriptors are reused, SIFT, matching and mapping
  are redone for all);
- ``megaloc-sfm`` from scratch on every frame.

Printed: seconds of each stage, the frames registered, and how far the added frames lie
from where the from-scratch model puts them (camera centres, after the least-squares
similarity transform between the two models' other frames, as a share of their spread;
"near": aligned on the other frames within 6 places of an added one instead).
``--fill-rule`` uses the deterministic test weights (only the timings and the pipeline
are meaningful then).
"""

from __future__ import annotations

import argparse
import json
import platform
import shutil
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
IMAGES = ROOT / "data" / "lund" / "images"
STAGES = ["descriptors", "pairs", "features", "matching", "mapping"]


def timed(main: Any, argv: list[str], summary: Path) -> dict[str, Any]:
    tic = time.perf_counter()
    rc = main(argv)
    wall = time.perf_counter() - tic
    return {"rc": rc, "wall": round(wall, 2), **json.loads(summary.read_text())}


def centres(model: Path) -> dict[str, np.ndarray]:
    import pycolmap

    rec = pycolmap.Reconstruction(str(model))
    return {im.name: im.projection_center() for im in rec.images.values() if im.has_pose}


def added_error(model: Path, scratch: Path, added: list[str]) -> dict[str, float] | None:
    """How far the frames of ``model`` lie from ``scratch``'s, the two aligned (least-squares
    similarity) on the frames other than ``added``: the largest and median distance of an
    added frame (``added``, ``added_median``) and the largest of another frame (``others``:
    how far the two models differ anyway), as shares of the other frames' spread."""
    import pycolmap

    a, b = centres(model), centres(scratch)
    shared = [n for n in a if n in b and n not in added]
    got = [n for n in added if n in a and n in b]
    if len(shared) < 3 or not got:
        return None
    src, tgt = np.stack([a[n] for n in shared]), np.stack([b[n] for n in shared])
    sim = pycolmap.estimate_sim3d(src, tgt)
    m = np.asarray(sim.matrix())
    spread = float(np.sqrt(((tgt - tgt.mean(0)) ** 2).sum(1).mean()))

    def apart(frames: list[str]) -> np.ndarray:
        return np.array([np.linalg.norm(m[:, :3] @ a[n] + m[:, 3] - b[n]) for n in frames]) / spread

    far, others = apart(got), apart(shared)
    return {
        "added": round(float(far.max()), 5),
        "added_median": round(float(np.median(far)), 5),
        "others": round(float(others.max()), 5),
    }


def near_error(
    model: Path, scratch: Path, added: list[str], names: list[str], window: int = 6
) -> float | None:
    """The same for the added frames alone, the models aligned on the other frames within
    ``window`` places (name order) of an added one: how well the added frames sit among
    their neighbours, whatever the rest of the walk does."""
    import pycolmap

    a, b = centres(model), centres(scratch)
    place = {n: i for i, n in enumerate(names)}
    near = [
        n
        for n in names
        if n not in added
        and n in a
        and n in b
        and min(abs(place[n] - place[m]) for m in added) <= window
    ]
    got = [n for n in added if n in a and n in b]
    if len(near) < 3 or not got:
        return None
    m = np.asarray(
        pycolmap.estimate_sim3d(
            np.stack([a[n] for n in near]), np.stack([b[n] for n in near])
        ).matrix()
    )
    tgt = np.stack([b[n] for n in near + got])
    spread = float(np.sqrt(((tgt - tgt.mean(0)) ** 2).sum(1).mean()))
    moved = [np.linalg.norm(m[:, :3] @ a[n] + m[:, 3] - b[n]) for n in got]
    return round(float(max(moved)) / spread, 5)


def run_case(
    held: list[str],
    names: list[str],
    tmp: Path,
    common: list[str],
    size: int,
    camera_mode: str = "auto",
) -> dict[str, Any]:
    """The reference without ``held``, then ``held`` added four ways (see the docstring)."""
    from megaloc_sfm.cli import extend as extend_cli
    from megaloc_sfm.cli import sfm as sfm_cli

    tmp.mkdir()
    first = tmp / "first.txt"
    first.write_text("".join(f"{n}\n" for n in names if n not in held))
    ref, again, scratch, ext, plain = (
        tmp / n for n in ("ref", "again", "scratch", "ext", "no-bridge")
    )
    sfm = ["--images", str(IMAGES), "--mapper", "global", *common]
    sfm += ["--max-image-size", str(size), "--camera-mode", camera_mode]
    res = {}
    res["reference"] = timed(
        sfm_cli.main,
        [*sfm, "--outputs", str(ref), "--image-list", str(first)],
        ref / "summary.json",
    )
    shutil.copytree(ref, again)
    argv = ["--reference", str(ref), "--images", str(IMAGES), "--outputs", str(ext)]
    res["megaloc-extend"] = timed(extend_cli.main, [*argv, *common], ext / "summary.json")
    argv[argv.index(str(ext))] = str(plain)
    res["megaloc-extend --no-bridge"] = timed(
        extend_cli.main, [*argv, *common, "--no-bridge"], plain / "summary.json"
    )
    res["megaloc-sfm again"] = timed(
        sfm_cli.main, [*sfm, "--outputs", str(again)], again / "summary.json"
    )
    res["megaloc-sfm from scratch"] = timed(
        sfm_cli.main, [*sfm, "--outputs", str(scratch)], scratch / "summary.json"
    )
    runs = (("megaloc-extend", ext), ("megaloc-extend --no-bridge", plain))
    for key, out in (*runs, ("megaloc-sfm again", again)):
        if not (out / "sfm" / "images.bin").is_file():  # no added frame registered
            res[key]["added_registered"] = 0
            continue
        res[key]["added_error"] = added_error(out / "sfm", scratch / "sfm", held)
        res[key]["near_error"] = near_error(out / "sfm", scratch / "sfm", held, names)
        res[key]["added_registered"] = len(set(held) & set(centres(out / "sfm")))
    return res


def walk_parser(doc: str, max_image_size: int) -> argparse.ArgumentParser:
    """The options of the Lund walk benchmarks (this one and extend_walk.py)."""
    p = argparse.ArgumentParser(description=doc.split("\n\n")[0])
    p.add_argument("--weights", default=None)
    p.add_argument("--fill-rule", action="store_true", help="use the fill-rule test weights")
    p.add_argument("--num", type=int, default=5)
    p.add_argument("--sequential", type=int, default=3, help="temporal neighbours, as pairs too")
    p.add_argument("--max-image-size", type=int, default=max_image_size)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None, help="write the figures there")
    return p


def walk_args(args: argparse.Namespace, tmp: Path) -> tuple[list[str], str | None]:
    """``(the options every run takes: pairs, threads, weights; the weights)``, the
    fill-rule checkpoint written into ``tmp`` with ``--fill-rule``. The same pairs for
    every run (megaloc-extend takes its SIFT settings from the reference)."""
    common = ["--num", str(args.num), "--threads", str(args.threads)]
    common += ["--set", f"pairs.sequential={args.sequential}"]
    weights = args.weights
    if args.fill_rule:
        from megaloc_sfm.testing import write_fill_rule_checkpoint

        weights = str(write_fill_rule_checkpoint(tmp / "fill.safetensors"))
    return common + (["--weights", weights] if weights else []), weights


def write_json(args: argparse.Namespace, machine: str, figures: dict[str, Any]) -> None:
    """``figures`` into ``args.json``, with the machine, pycolmap's version and the options."""
    import pycolmap

    meta = {
        "machine": machine,
        "pycolmap": pycolmap.__version__,
        "args": {k: str(v) for k, v in vars(args).items()},
    }
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps({**meta, **figures}, indent=2))


def main() -> int:
    p = walk_parser(__doc__, 1024)
    p.add_argument("--added", type=int, default=5, help="frames held out, then added")
    p.add_argument("--camera-mode", default="auto", help="megaloc-sfm's (extend follows it)")
    args = p.parse_args()
    import pycolmap

    names = sorted(q.name for q in IMAGES.glob("*.jpg"))
    cases = {"inside": names[4::5][: args.added], "end": names[-args.added :]}
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        common, weights = walk_args(args, tmp)
        results = {
            case: run_case(held, names, tmp / case, common, args.max_image_size, args.camera_mode)
            for case, held in cases.items()
        }
    machine = platform.processor() or platform.machine()
    print(
        f"\nLund walk ({len(names)} frames), {args.added} held out and added; {machine}, "
        f"{args.threads} threads, SIFT at {args.max_image_size} px, camera mode "
        f"{args.camera_mode}, pycolmap "
        f"{pycolmap.__version__}, weights: {'fill-rule' if args.fill_rule else weights or 'hub'}"
    )
    for case, res in results.items():
        print(f"\n{case}: {', '.join(cases[case])}")
        print(
            f"{'run':<26}{'registered':>11}{'added':>7}"
            + "".join(f"{s:>13}" for s in STAGES)
            + f"{'total s':>9}{'added err':>11}{'others err':>12}{'near err':>10}"
        )
        for name, r in res.items():
            secs, err = r["seconds"], r.get("added_error") or {}
            print(
                f"{name:<26}{r['registered']:>8}/{r['images']:<3}{r.get('added_registered', ''):>7}"
                + "".join(f"{secs.get(s, 0.0):>13.2f}" for s in STAGES)
                + f"{r['wall']:>9.1f}"
                + "".join(
                    f"{f'{err[k]:.2%}' if k in err else '':>{w}}"
                    for k, w in (("added", 11), ("others", 12))
                )
                + (f"{r['near_error']:>10.2%}" if r.get("near_error") is not None else "")
            )
        e, a, s = (
            res[k]["wall"]
            for k in ("megaloc-extend", "megaloc-sfm again", "megaloc-sfm from scratch")
        )
        print(
            f"megaloc-extend: {e / a:.2f}x the time of megaloc-sfm again, {e / s:.2f}x from scratch"
        )
    if args.json:
        keep = ("rc", "wall", "registered", "images", "seconds", "bridged")
        keep += ("added_error", "near_error", "added_registered")
        figures = {
            case: {
                "added": cases[case],
                "runs": {k: {f: v for f, v in r.items() if f in keep} for k, r in res.items()},
            }
            for case, res in results.items()
        }
        write_json(args, machine, {"cases": figures})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
