"""Rows and matrix of a pairs file, checked tile by tile on the Lund photos.

The descriptors are 8x6 grey thumbnails of the photos (mean removed, unit length): real
image content, no weights. The pairs come from megaloc-pairs itself (``--num 5
--sequential 3``, ``--unique`` on), as in the report: a query's retrieved image can be
listed only as ``other query`` and its sequential partners are no retrieval.
Each tile of a picture is found by its frame colour and named by comparing its pixels
with every photo.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from conftest import write_h5
from PIL import Image

from megaloc_sfm import viz
from megaloc_sfm.cli.pairs import main as pairs_cli
from megaloc_sfm.cli.viz import main as viz_cli
from megaloc_sfm.io.images import read_image
from megaloc_sfm.io.pairs import read_pairs, write_pairs

LUND = Path(__file__).resolve().parents[1] / "data" / "lund" / "images"
NAMES = sorted(p.name for p in LUND.glob("*.jpg"))
TILE = 60
FRAMES = {  # (getattr: the module is collected, and its tests fail one by one, on older code)
    viz.QUERY_COLOR: "query",
    viz.UNKNOWN_COLOR: "paired",
    getattr(viz, "UNPAIRED_COLOR", (210, 210, 210)): "unpaired",
    getattr(viz, "PAIRS_ONLY_COLOR", (235, 140, 0)): "pairs only",
}


def thumbnails(folder: Path, names: list[str]) -> np.ndarray:
    out = []
    for n in names:
        grey = cv2.cvtColor(read_image(folder / n), cv2.COLOR_RGB2GRAY)
        v = cv2.resize(grey, (8, 6), interpolation=cv2.INTER_AREA).astype(np.float32).ravel()
        v -= v.mean()
        out.append(v / np.linalg.norm(v))
    return np.stack(out)


def tiles(path: Path) -> list[tuple[str, np.ndarray]]:
    """``(frame kind, inner pixels)`` of each framed tile of a row picture, left to right."""
    with Image.open(path) as im:
        img = np.asarray(im.convert("RGB"))
    ys, _ = np.nonzero(np.all(img == viz.QUERY_COLOR, axis=-1))
    y0 = int(ys.min())
    row = img[y0 + 1]
    found, x = [], 0
    while x < img.shape[1]:
        color = tuple(int(c) for c in row[x])
        if color not in FRAMES:
            x += 1
            continue
        x1 = x
        while x1 < img.shape[1] and tuple(int(c) for c in row[x1]) == color:
            x1 += 1
        y1 = y0
        while y1 < img.shape[0] and tuple(int(c) for c in img[y1, x]) == color:
            y1 += 1
        b = max(4, TILE // 30)
        found.append((FRAMES[color], img[y0 + b : y1 - b, x + b : x1 - b]))
        x = x1
    return found


_SHRUNK: dict[tuple[str, int, int], np.ndarray] = {}


def identify(inner: np.ndarray, photos: dict[str, np.ndarray]) -> str:
    h, w = inner.shape[:2]
    diff = {}
    for n, p in photos.items():
        if (n, w, h) not in _SHRUNK:
            _SHRUNK[n, w, h] = cv2.resize(p, (w, h), interpolation=cv2.INTER_AREA)
        diff[n] = float(np.abs(_SHRUNK[n, w, h] - inner).mean())
    best = min(diff, key=diff.get)
    assert diff[best] < 4.0, f"no photo matches a tile ({best}: {diff[best]:.1f})"
    return best


@pytest.fixture(scope="module")
def photos() -> dict[str, np.ndarray]:
    return {n: read_image(LUND / n).astype(np.float32) for n in NAMES}


@pytest.fixture(scope="module")
def lund_pairs(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path, np.ndarray]:
    tmp = tmp_path_factory.mktemp("lund_pairs")
    desc = thumbnails(LUND, NAMES)
    h5 = write_h5(tmp / "feats.h5", dict(zip(NAMES, desc, strict=True)))
    pairs = tmp / "pairs.txt"
    argv = ["--descriptors", str(h5), "--num", "5", "--sequential", "3", "--output", str(pairs)]
    assert pairs_cli(argv) == 0
    return h5, pairs, desc


def partners_both_columns(pairs: list[tuple[str, str]], q: str) -> list[str]:
    out: list[str] = []
    for a, b in pairs:
        other = b if a == q else a if b == q else None
        if other is not None and other not in out:
            out.append(other)
    return out


def test_rows_rank_by_the_descriptors_and_mark_partners_not_retrieved(
    tmp_path: Path, lund_pairs, photos
) -> None:
    h5, pairs_path, desc = lund_pairs
    pairs = read_pairs(pairs_path)
    out = tmp_path / "rows"
    argv = ["rows", "--images", str(LUND), "--pairs", str(pairs_path), "--descriptors", str(h5)]
    argv += ["--output", str(out), "--num-queries", str(len(NAMES)), "--tile-height", str(TILE)]
    assert viz_cli(argv) == 0
    sims = desc @ desc.T
    np.fill_diagonal(sims, -np.inf)
    reverse_only = sequential_drawn = 0
    for qi, q in enumerate(NAMES):  # mapping pairs: every photo is a query
        order = [NAMES[j] for j in np.argsort(-sims[qi], kind="stable")[: len(NAMES) - 1]]
        top5 = order[:5]
        listed = partners_both_columns(pairs, q)
        extra = sorted((p for p in listed if p not in top5), key=order.index)[:5]
        got = [
            (kind, identify(inner, photos)) for kind, inner in tiles(out / viz.picture_name(qi, q))
        ]
        expect = [("query", q)]
        expect += [("paired" if n in listed else "unpaired", n) for n in top5]
        expect += [("pairs only", n) for n in extra]
        assert got == expect, q
        reverse_only += sum((q, n) not in pairs and (n, q) in pairs for n in top5)
        sequential_drawn += len(extra)
    # the report's case is in this data: retrieved images listed the other way round only
    # (dropped by the old rows), and sequential partners, now framed apart
    assert reverse_only > 0 and sequential_drawn > 0


def test_rows_without_descriptors_take_partners_from_both_columns(
    tmp_path: Path, lund_pairs, photos
) -> None:
    _, pairs_path, _ = lund_pairs
    pairs = read_pairs(pairs_path)
    out = tmp_path / "rows"
    argv = ["rows", "--images", str(LUND), "--pairs", str(pairs_path), "--output", str(out)]
    assert viz_cli([*argv, "--num-queries", str(len(NAMES)), "--tile-height", str(TILE)]) == 0
    from_second_column = 0
    for qi, q in enumerate(NAMES):
        listed = partners_both_columns(pairs, q)[:5]
        got = [
            (kind, identify(inner, photos)) for kind, inner in tiles(out / viz.picture_name(qi, q))
        ]
        assert got == [("query", q)] + [("paired", n) for n in listed], q
        from_second_column += sum((q, n) not in pairs for n in listed)
    assert from_second_column > 0


def test_rows_read_queries_from_their_own_folder(tmp_path: Path, photos) -> None:
    """Localization layout: queries in one folder, the reference photos in another."""
    queries = tmp_path / "img"
    queries.mkdir()
    shutil.copy(LUND / "03.jpg", queries / "query_a.jpg")
    shutil.copy(LUND / "11.jpg", queries / "query_b.jpg")
    pairs = write_pairs(
        tmp_path / "pairs.txt",
        [("query_a.jpg", "05.jpg"), ("query_a.jpg", "02.jpg"), ("query_b.jpg", "12.jpg")],
    )
    out = tmp_path / "rows"
    argv = ["rows", "--images", str(LUND), "--pairs", str(pairs), "--output", str(out)]
    assert viz_cli([*argv, "--tile-height", str(TILE)]) == 1  # the queries are not in --images
    assert not out.exists()
    assert viz_cli([*argv, "--query-images", str(queries), "--tile-height", str(TILE)]) == 0
    rows = {
        name: [identify(inner, photos) for _, inner in tiles(out / name)]
        for name in ("0000_query_a.png", "0001_query_b.png")
    }
    assert rows == {"0000_query_a.png": ["03.jpg", "05.jpg", "02.jpg"],
                    "0001_query_b.png": ["11.jpg", "12.jpg"]}  # fmt: skip
    # ranked by descriptors of both folders: among the reference photos only
    desc = {**dict(zip(NAMES, thumbnails(LUND, NAMES), strict=True))}
    desc.update(
        zip(
            ["query_a.jpg", "query_b.jpg"],
            thumbnails(queries, ["query_a.jpg", "query_b.jpg"]),
            strict=True,
        )
    )
    h5 = write_h5(tmp_path / "all.h5", desc)
    ranked = tmp_path / "ranked"
    argv = ["rows", "--images", str(LUND), "--query-images", str(queries), "--pairs", str(pairs)]
    argv += ["--descriptors", str(h5), "--output", str(ranked), "--tile-height", str(TILE)]
    assert viz_cli(argv) == 0
    got = [identify(inner, photos) for _, inner in tiles(ranked / "0000_query_a.png")]
    d = np.stack([desc[n] for n in NAMES])
    best = [NAMES[j] for j in np.argsort(-(d @ desc["query_a.jpg"]), kind="stable")[:5]]
    assert got[0] == "03.jpg" and got[1] == "03.jpg"  # its own copy ranks first
    assert got[1:6] == best


@pytest.fixture
def captured(monkeypatch: pytest.MonkeyPatch) -> list[dict]:
    """What the matrices megaloc-viz saves show: cells, axis labels, tick labels."""
    from megaloc_sfm import viz_pairs

    shown: list[dict] = []
    real = viz_pairs.save_figure

    def keep(fig, path, dpi):
        ax = fig.axes[0]
        shown.append({
            "cells": np.asarray(ax.images[0].get_array()),
            "x": ax.get_xlabel(),
            "y": ax.get_ylabel(),
            "xticks": [t.get_text() for t in ax.get_xticklabels()],
            "yticks": [t.get_text() for t in ax.get_yticklabels()],
        })  # fmt: skip
        return real(fig, path, dpi)

    monkeypatch.setattr(viz_pairs, "save_figure", keep)
    return shown


def test_matrix_of_query_database_pairs_shows_the_whole_database(tmp_path: Path, captured) -> None:
    queries, db = tmp_path / "queries", tmp_path / "db"
    queries.mkdir()
    db.mkdir()
    qnames = [n for i, n in enumerate(NAMES) if i % 4 == 2]
    dbnames = [n for n in NAMES if n not in qnames]
    for n in qnames:
        shutil.copy(LUND / n, queries / f"q_{n}")
    for n in dbnames:
        shutil.copy(LUND / n, db / n)
    # each query with 3 database photos: 15 of the 22 are in a pair, the last 7 in none
    pairs = [(f"q_{q}", d) for i, q in enumerate(qnames) for d in dbnames[2 * i : 2 * i + 3]]
    path = write_pairs(tmp_path / "pairs.txt", pairs)
    out = tmp_path / "m.png"
    argv = ["matrix", "--pairs", str(path), "--output", str(out)]
    assert viz_cli([*argv, "--images", str(db), "--query-images", str(queries)]) == 0
    m = captured[-1]
    assert m["cells"].shape == (7, 22)
    assert "22 of 22 shown" in m["x"] and "7 in no pair" in m["x"]
    assert "7 of 7 shown" in m["y"]
    assert m["xticks"] == dbnames and m["yticks"] == [f"q_{q}" for q in qnames]
    # the diagonal stays straight: query i's partners are columns 2i .. 2i+2 of all 22
    mat = m["cells"]
    assert all(set(np.nonzero(mat[i])[0]) == {2 * i, 2 * i + 1, 2 * i + 2} for i in range(7))
    # without the folders: only the pairs' own images, and the labels say so
    assert viz_cli([*argv, "--overwrite"]) == 0
    m = captured[-1]
    assert m["cells"].shape == (7, 15)
    assert "15 shown" in m["x"] and "total not known" in m["x"]
    # a folder that lacks images of the pairs is refused, naming the option
    assert viz_cli([*argv, "--overwrite", "--images", str(queries)]) == 1


def test_matrix_ticks_name_a_few_images_of_a_large_database(tmp_path: Path, captured) -> None:
    db = [f"db_{i:03d}.jpg" for i in range(111)]
    queries = [f"q_{i:02d}.jpg" for i in range(43)]
    used = db[:86]
    pairs = [(q, used[(2 * i + j) % 86]) for i, q in enumerate(queries) for j in range(4)]
    viz.plot_pair_matrix(pairs, tmp_path / "m.png", names=db, query_names=queries, dpi=40)
    m = captured[-1]
    assert m["cells"].shape == (43, 111)
    assert "111 of 111 shown" in m["x"] and "25 in no pair" in m["x"]
    labels = m["xticks"]
    assert len(labels) == 8 and labels[0] == db[0] and labels[-1] == db[-1]
    assert all(lab in db for lab in labels)
    assert len(m["yticks"]) == 8 and "43 of 43 shown" in m["y"]


def test_rows_num_sets_which_partners_count_as_retrieved(
    tmp_path: Path, lund_pairs, photos
) -> None:
    """--k 3 --num 5: the top 3 drawn; partners ranked 4-5 were retrieved (not orange)."""
    h5, pairs_path, desc = lund_pairs
    pairs = read_pairs(pairs_path)
    out = tmp_path / "rows"
    argv = ["rows", "--images", str(LUND), "--pairs", str(pairs_path), "--descriptors", str(h5)]
    argv += ["--output", str(out), "--k", "3", "--num", "5", "--tile-height", str(TILE)]
    assert viz_cli([*argv, "--num-queries", "4"]) == 0
    sims = desc @ desc.T
    np.fill_diagonal(sims, -np.inf)
    drawn = sorted(out.glob("*.png"))
    assert len(drawn) == 4
    for path in drawn:
        q = path.stem.split("_", 1)[1] + ".jpg"
        order = [NAMES[j] for j in np.argsort(-sims[NAMES.index(q)], kind="stable")[:28]]
        listed = partners_both_columns(pairs, q)
        extra = sorted((p for p in listed if p not in order[:5]), key=order.index)[:3]
        got = [(kind, identify(inner, photos)) for kind, inner in tiles(path)]
        expect = [("query", q)] + [("paired" if n in listed else "unpaired", n) for n in order[:3]]
        assert got == expect + [("pairs only", n) for n in extra], q


def test_pairs_visualize_without_database_descriptors_draws_unranked(
    tmp_path: Path, photos, caplog
) -> None:
    """megaloc-pairs --visualize of query -> database pairs passes the queries' descriptors
    only: the rows are drawn in file order (no rank claimed), with a warning."""
    queries = [n for i, n in enumerate(NAMES) if i % 4 == 2]
    database = [n for n in NAMES if n not in queries]
    pairs = [(q, d) for i, q in enumerate(queries) for d in database[i : i + 3]]
    path = write_pairs(tmp_path / "pairs.txt", pairs)
    h5 = write_h5(tmp_path / "q.h5", dict(zip(queries, thumbnails(LUND, queries), strict=True)))
    written = viz.visualize_pairs(path, LUND, tmp_path / "viz", h5, num_queries=2, tile_height=TILE)
    assert "drawn unranked" in caplog.text
    for p in written[:-1]:
        q = p.stem.split("_", 1)[1] + ".jpg"
        got = [(kind, identify(inner, photos)) for kind, inner in tiles(p)]
        assert got == [("query", q)] + [("paired", d) for a, d in pairs if a == q]
