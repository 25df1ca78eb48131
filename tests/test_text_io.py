"""Text inputs and outputs: UTF-8 whatever the locale, a byte-order mark and CRLF line ends
read as plain lines, and predictions.tsv's positive column."""

from __future__ import annotations

import os
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from conftest import copy_images
from PIL import Image

import megaloc_sfm

LUND = "lund/images"


def bom_crlf(path: Path, text: str) -> Path:
    """``text`` as Windows Notepad and Excel "CSV UTF-8" save it: BOM, CRLF line ends."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(b"\xef\xbb\xbf" + text.replace("\n", "\r\n").encode("utf-8"))
    return path


@pytest.fixture()
def lund(data_dir: Path) -> list[str]:
    return sorted(p.name for p in (data_dir / LUND).glob("*.jpg"))[:3]


def test_image_and_pairs_lists_with_a_bom(tmp_path: Path, data_dir: Path, lund) -> None:
    from megaloc_sfm.io.images import list_images
    from megaloc_sfm.io.pairs import read_image_list, read_pairs

    root = copy_images(tmp_path / "imgs", {n: f"{LUND}/{n}" for n in lund})
    lst = bom_crlf(tmp_path / "list.txt", "".join(f"{n}\n" for n in lund))
    assert list_images(root, lst) == lund
    assert read_image_list(lst) == lund
    pairs = bom_crlf(tmp_path / "pairs.txt", f"{lund[0]} {lund[1]}\n{lund[1]} {lund[2]}\n")
    assert read_pairs(pairs) == [(lund[0], lund[1]), (lund[1], lund[2])]


def test_ground_truth_query_and_pose_files_with_a_bom(tmp_path: Path, data_dir: Path, lund) -> None:
    from megaloc_sfm.colmap.pose_eval import read_poses
    from megaloc_sfm.colmap.queries import read_query_list
    from megaloc_sfm.ground_truth import read_ground_truth_file

    corridor = data_dir / "corridor"
    text = (corridor / "ground_truth.txt").read_text(encoding="utf-8")
    text = "\n".join(ln for ln in text.splitlines() if not ln.startswith("#")) + "\n"
    gt = bom_crlf(tmp_path / "gt.txt", text)
    names = sorted(p.name for p in (corridor / "query").glob("*.jpg"))
    positives, notes = read_ground_truth_file(gt, names, names)
    assert notes == [] and positives[0].tolist() == [0, 1, 2]
    w, h = Image.open(data_dir / LUND / lund[0]).size
    qlist = bom_crlf(tmp_path / "q.txt", f"{lund[0]} SIMPLE_PINHOLE {w} {h} 900 {w / 2} {h / 2}\n")
    assert list(read_query_list(qlist)) == [lund[0]]
    poses = bom_crlf(tmp_path / "poses.txt", f"{lund[0]} 1 0 0 0 0.5 0 2\n")
    assert list(read_poses(poses)) == [lund[0]]


def test_training_tables_with_a_bom(tmp_path: Path, data_dir: Path, lund) -> None:
    """GSV-Cities dataframes, MSLS csvs and posed poses.txt / ScanNet pose files."""
    from megaloc_sfm.train import toydata
    from megaloc_sfm.train.datasets import build_sources
    from megaloc_sfm.train.datasets.msls import _read_csv
    from megaloc_sfm.train.datasets.posed import read_scannet

    photos = toydata.load_photos(sorted((data_dir / LUND).glob("*.jpg"))[:8])
    gsv = toydata.make_gsv_cities(tmp_path / "gsv", photos)
    for csv in (gsv / "Dataframes").glob("*.csv"):
        bom_crlf(csv, csv.read_text(encoding="utf-8").replace("\r\n", "\n"))
    (src,) = build_sources({"type": "gsv_cities", "root": str(gsv)})
    assert src.num_places == 6
    table = bom_crlf(tmp_path / "raw.csv", "key,lon,lat,pano\nk1,13.19,55.7,False\n")
    assert _read_csv(table) == {"k1": {"key": "k1", "lon": "13.19", "lat": "55.7", "pano": "False"}}
    posed = toydata.make_posed(tmp_path / "posed", photos)
    for poses in posed.glob("*/poses.txt"):
        bom_crlf(poses, poses.read_text(encoding="utf-8"))
    (src,) = build_sources({"type": "posed", "root": str(posed)})
    assert src.num_places > 0
    scene = tmp_path / "scannet"
    copy_images(scene / "color", {"0.jpg": f"{LUND}/{lund[0]}"})
    bom_crlf(scene / "pose" / "0.txt", "1 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1\n")
    paths, centres, _ = read_scannet(scene)
    assert len(paths) == 1 and centres.tolist() == [[1.0, 2.0, 3.0]]


_LOCALE_SCRIPT = textwrap.dedent(
    """
    import locale, sys, traceback
    from pathlib import Path
    import numpy as np

    assert locale.getpreferredencoding(False).lower() in ("ansi_x3.4-1968", "ascii"), (
        locale.getpreferredencoding(False))
    out = Path(sys.argv[1])
    name = "Kraków/東京_0001.jpg"
    failed = []

    def check(what, fn):
        try:
            fn()
        except Exception:
            failed.append(what + ": " + traceback.format_exc().strip().splitlines()[-1])

    def poses():
        from megaloc_sfm.colmap.pose_eval import read_poses, write_poses
        write_poses(out / "poses.txt", {name: (np.array([1.0, 0, 0, 0]), np.zeros(3))})
        assert list(read_poses(out / "poses.txt")) == [name]
        assert (out / "poses.txt").read_bytes().decode("utf-8").startswith(name)

    def localize_outputs():
        from megaloc_sfm.colmap.localize_outputs import write_outputs
        write_outputs(out / "loc.txt", {name: (np.array([1.0, 0, 0, 0]), np.zeros(3))},
                      {"summary": {"conf_key": "k"}, "queries": {name: {}}})
        assert (out / "loc.txt").read_bytes().decode("utf-8").startswith(name)

    def predictions():
        from megaloc_sfm.evaluate import write_predictions
        write_predictions(out / "p.tsv", [name], ["Zürich.jpg"], np.array([[0]]),
                          np.array([[0.5]]), [np.array([0])])
        assert "Zürich.jpg" in (out / "p.tsv").read_bytes().decode("utf-8")

    def pictures():
        from megaloc_sfm.io.pictures import foreign_files, record_pictures
        (out / "pics").mkdir()
        record_pictures(out / "pics", [out / "pics" / "Zürich.png"])
        assert foreign_files(out / "pics") == []

    def ground_truth():
        from megaloc_sfm.ground_truth import read_ground_truth_file
        (out / "gt.txt").write_bytes(f"{name} Zürich.jpg\\n".encode())
        pos, _ = read_ground_truth_file(out / "gt.txt", [name], ["Zürich.jpg"])
        assert pos[0].tolist() == [0]

    def query_list():
        from megaloc_sfm.colmap.queries import read_query_list
        (out / "q.txt").write_bytes(f"{name} SIMPLE_PINHOLE 4 3 5 2 1.5\\n".encode())
        assert list(read_query_list(out / "q.txt")) == [name]

    def pairs():
        from megaloc_sfm.io.pairs import read_image_list, read_pairs
        (out / "pairs.txt").write_bytes(f"{name} Zürich.jpg\\n".encode())
        assert read_pairs(out / "pairs.txt") == [(name, "Zürich.jpg")]
        assert read_image_list(out / "pairs.txt") == [name]

    def image_list():
        from megaloc_sfm.io.images import list_images
        (out / "imgs").mkdir()
        (out / "imgs" / "a.jpg").write_bytes(b"x")
        (out / "list.txt").write_bytes("# photos of Kraków\\na.jpg\\n".encode())
        assert list_images(out / "imgs", out / "list.txt") == ["a.jpg"]

    def state_and_metrics():
        from megaloc_sfm.colmap.state import StageState
        from megaloc_sfm.train.checkpoint import log_metrics, truncate_metrics
        state = StageState(out)
        state.mark("pairs", "key", note=name)
        assert StageState(out).data["pairs"]["note"] == name
        log_metrics(out, {"step": 1, "city": name})
        log_metrics(out, {"step": 2})
        assert truncate_metrics(out, 1) == 1

    for fn in (poses, localize_outputs, predictions, pictures, ground_truth, query_list,
               pairs, image_list, state_and_metrics):
        check(fn.__name__, fn)
    print("\\n".join(failed))
    sys.exit(1 if failed else 0)
    """
)


def test_text_files_are_utf8_in_an_ascii_locale(tmp_path: Path) -> None:
    """Under a non-UTF-8 locale (C here; cp1252 on Windows) names of any script are written
    and read as UTF-8, not refused with UnicodeEncodeError/UnicodeDecodeError."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("LC_", "LANG", "PYTHONUTF"))}
    env.update(LC_ALL="C", PYTHONCOERCECLOCALE="0", PYTHONUTF8="0")
    env["PYTHONPATH"] = str(Path(megaloc_sfm.__file__).resolve().parents[1])
    script = tmp_path / "script.py"  # source files are UTF-8 whatever the locale
    script.write_text(_LOCALE_SCRIPT, encoding="utf-8")
    (tmp_path / "out").mkdir()
    run = subprocess.run(
        [sys.executable, "-X", "utf8=0", str(script), str(tmp_path / "out")],
        env=env,
        capture_output=True,
        text=True,
        encoding="utf-8",
        errors="replace",
        timeout=300,
    )
    assert run.returncode == 0, run.stdout + run.stderr


def test_predictions_mark_a_query_without_positive_as_misses(tmp_path: Path, lund) -> None:
    """With ground truth, every row is 1 or 0, also for a query that has no positive (framed
    red in the pictures); ``-`` only for a query without ground truth (None)."""
    from megaloc_sfm.evaluate import write_predictions

    db = [*lund, "04.jpg"]
    indices = np.array([[0, 1, 2], [1, 0, 3], [2, 3, -1]])
    scores = np.array([[0.9, 0.5, 0.1], [0.8, 0.4, 0.2], [0.7, 0.6, 0.0]])
    positives = [np.array([1]), np.zeros(0, np.int64), None]
    path = write_predictions(tmp_path / "p.tsv", lund, db, indices, scores, positives)
    rows = [ln.split("\t") for ln in path.read_text(encoding="utf-8").splitlines()[1:]]
    flags = {(q, int(r)): f for q, r, _, _, f in rows}
    assert [flags[(lund[0], r)] for r in (1, 2, 3)] == ["0", "1", "0"]
    assert [flags[(lund[1], r)] for r in (1, 2, 3)] == ["0", "0", "0"]
    assert [flags[(lund[2], r)] for r in (1, 2)] == ["-", "-"]
