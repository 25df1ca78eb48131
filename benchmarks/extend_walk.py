"""A walk extended past its end, camera mode auto (a camera each) against exif (one camera).

    python benchmarks/extend_walk.py [--weights PATH | --fill-rule] [--first 14] [--num 5]
                                     [--sequential 3] [--max-image-size 800] [--threads 2]
                                     [--json FILE]

The bundled Lund walk (29 frames, one phone): its first ``--first`` frames are mapped
(megaloc-sfm, the global mapper, MegaLoc pairs with the ``--sequential`` temporal
neighbours), then megaloc-extend adds the rest, all past the end of the map; and all
frames are mapped from scratch. Each in camera mode ``auto`` and ``exif``.

Printed for each mode: the added frames registered (by the mapper, by the bridge), the
focal lengths (px) of the reference's first and last frames and of the last added one,
how far the added frames lie from the from-scratch model of the same mode (largest and
median camera-centre distance as a share of the spread of the other frames, after the
least-squares similarity between their other frames), and the walk's length from the
end of the map to the last added frame against its GPS length (from EXIF), both as
shares of the map's own length from its first frame to its last.
``--fill-rule`` uses the deterministic test weights.
"""

from __future__ import annotations

import platform
import shutil
import tempfile
from pathlib import Path
from typing import Any

import numpy as np
from extend_speed import (
    IMAGES,
    added_error,
    centres,
    timed,
    walk_args,
    walk_parser,
    write_json,
)

MODES = ("auto", "exif")


def gps_metres(path: Path) -> np.ndarray | None:
    """``[east, north]`` (m, local flat Earth about Lund) of a photo's EXIF GPS, or None."""
    from megaloc_sfm.io.exif import read_gps

    got = read_gps(path)
    if got is None:
        return None
    lat, lon = np.radians(got[0]), np.radians(got[1])
    return np.array([lon * np.cos(np.radians(55.7)), lat]) * 6_371_000.0


def walk_length(points: dict[str, np.ndarray], first: str, end: str, last: str) -> float:
    """The distance from ``end`` to ``last`` as a share of that from ``first`` to ``end``."""
    base = float(np.linalg.norm(points[end] - points[first]))
    return round(float(np.linalg.norm(points[last] - points[end])) / base, 4)


def focals(model: Path) -> dict[str, float]:
    """Image name -> focal length (px) of its camera."""
    import pycolmap

    rec = pycolmap.Reconstruction(str(model))
    return {
        im.name: round(float(rec.cameras[im.camera_id].focal_length), 1)
        for im in rec.images.values()
        if im.has_pose
    }


def run_mode(
    mode: str, names: list[str], first: int, tmp: Path, common: list[str], size: int
) -> dict[str, Any]:
    from megaloc_sfm.cli import extend as extend_cli
    from megaloc_sfm.cli import sfm as sfm_cli

    tmp.mkdir()
    listed = tmp / "first.txt"
    listed.write_text("".join(f"{n}\n" for n in names[:first]))
    ref, ext, scratch = (tmp / n for n in ("ref", "ext", "scratch"))
    sfm = ["--images", str(IMAGES), "--mapper", "global", "--camera-mode", mode, *common]
    sfm += ["--max-image-size", str(size)]
    res: dict[str, Any] = {"mode": mode}
    res["reference"] = timed(
        sfm_cli.main,
        [*sfm, "--outputs", str(ref), "--image-list", str(listed)],
        ref / "summary.json",
    )
    argv = ["--reference", str(ref), "--images", str(IMAGES), "--outputs", str(ext), *common]
    res["extend"] = timed(extend_cli.main, argv, ext / "summary.json")
    res["scratch"] = timed(
        sfm_cli.main, [*sfm, "--outputs", str(scratch)], scratch / "summary.json"
    )
    added = names[first:]
    got = [n for n in added if n in res["extend"]["new_registered"]]
    bridged = res["extend"].get("bridged", [])
    f_ref, f_ext = focals(ref / "sfm"), focals(ext / "sfm")
    gps = {n: p for n in names if (p := gps_metres(IMAGES / n)) is not None}
    out = {
        "added": len(added),
        "registered": len(got),
        "by_mapper": len(got) - len(bridged),
        "bridged": len(bridged),
        "focal_ref_first": f_ref.get(names[0]),  # (None: not registered)
        "focal_ref_last": f_ref.get(names[first - 1]),
        "focal_last_added": f_ext[got[-1]] if got else None,
        "error": added_error(ext / "sfm", scratch / "sfm", added) if got else None,
        "extend_s": res["extend"]["wall"],
    }
    if got and names[first - 1] in f_ref and names[0] in f_ref:
        end, last = names[first - 1], got[-1]
        out["last_added"] = last
        out["length"] = walk_length(centres(ext / "sfm"), names[0], end, last)
        out["length_scratch"] = walk_length(centres(scratch / "sfm"), names[0], end, last)
        out["length_gps"] = walk_length(gps, names[0], end, last)
    shutil.rmtree(tmp, ignore_errors=True)
    return out


def main() -> int:
    p = walk_parser(__doc__, 800)
    p.add_argument("--first", type=int, default=14, help="frames of the reference")
    args = p.parse_args()
    import pycolmap

    names = sorted(q.name for q in IMAGES.glob("*.jpg"))
    with tempfile.TemporaryDirectory() as tmp_name:
        tmp = Path(tmp_name)
        common, weights = walk_args(args, tmp)
        results = {
            m: run_mode(m, names, args.first, tmp / m, common, args.max_image_size) for m in MODES
        }
    machine = platform.processor() or platform.machine()
    print(
        f"\nLund walk: frames 1-{args.first} mapped, {len(names) - args.first} added past the "
        f"end; {machine}, {args.threads} threads, SIFT at {args.max_image_size} px, pycolmap "
        f"{pycolmap.__version__}, weights: {'fill-rule' if args.fill_rule else weights or 'hub'}"
    )
    head = f"{'mode':<6}{'registered':>11}{'mapper':>8}{'bridge':>8}{'focal ref':>16}"
    head += f"{'focal last':>12}{'err max':>9}{'median':>8}{'length':>8}{'scratch':>9}{'GPS':>6}"
    print(head)
    for mode, r in results.items():
        err = r["error"] or {}
        line = f"{mode:<6}{r['registered']:>7}/{r['added']:<3}{r['by_mapper']:>8}{r['bridged']:>8}"
        line += f"{r['focal_ref_first'] or 0:>8.0f}-{r['focal_ref_last'] or 0:<7.0f}"
        line += f"{r['focal_last_added'] or 0:>12.0f}"
        line += f"{err.get('added', 0):>9.1%}{err.get('added_median', 0):>8.1%}"
        line += "".join(f"{r.get(k, 0):>{w}.2f}" for k, w in (("length", 8), ("length_scratch", 9)))
        line += f"{r.get('length_gps', 0):>6.2f}"
        print(line)
    if args.json:
        write_json(args, machine, {"modes": results})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
