"""Pictures: retrieval rows (frame colours read back from the PNG), pair matrix, top-down plot."""

from __future__ import annotations

import itertools
import shutil
from pathlib import Path

import numpy as np
import pycolmap
import pytest
from PIL import Image

from megaloc_sfm import viz
from megaloc_sfm.io.images import read_image
from megaloc_sfm.io.pairs import write_pairs


def _png(path: Path) -> np.ndarray:
    with Image.open(path) as im:
        assert im.format == "PNG"
        return np.asarray(im.convert("RGB"))


def _frame_pixels(img: np.ndarray, box: tuple[int, int, int, int], border: int) -> np.ndarray:
    x0, y0, x1, y1 = box
    bands = [
        img[y0 : y0 + border, x0:x1],
        img[y1 - border : y1, x0:x1],
        img[y0:y1, x0 : x0 + border],
        img[y0:y1, x1 - border : x1],
    ]
    return np.concatenate([b.reshape(-1, 3) for b in bands])


def test_retrieval_row_frames_and_size(tmp_path: Path, data_dir: Path) -> None:
    paths = sorted((data_dir / "sacre_coeur").glob("*.jpg"))[:5]
    images = [read_image(p) for p in paths]
    positives = [True, False, None, True]
    scores = [0.91, 0.52, 0.4, 0.3]
    out = viz.save_retrieval_row(
        paths[0], paths[1:], tmp_path / "row.png", scores, positives, tile_height=150
    )
    back = _png(out)
    names = {"query_label": paths[0].name, "labels": [p.name for p in paths[1:]]}
    canvas, boxes_default = viz.compose_retrieval_row(
        images[0], images[1:], scores, positives, tile_height=150, **names
    )
    assert back.shape == canvas.shape  # the saved picture is the composed array (border 5)
    _, boxes = viz.compose_retrieval_row(
        images[0], images[1:], scores, positives, tile_height=150, border=6, **names
    )
    assert [b[3] - b[1] for b in boxes] == [150 + 12] * 5
    expected = [
        viz.QUERY_COLOR,
        viz.POSITIVE_COLOR,
        viz.NEGATIVE_COLOR,
        viz.UNKNOWN_COLOR,
        viz.POSITIVE_COLOR,
    ]
    for box, color in zip(boxes_default, expected, strict=True):
        frame = _frame_pixels(back, box, 5)
        assert np.all(frame == np.array(color, np.uint8)), color
        # every tile is the image at the tile height, framed
        assert box[3] - box[1] == 150 + 2 * 5
    # inside the frame: the photo itself, resized (compare with a plain resize)
    import cv2

    x0, y0, x1, y1 = boxes_default[1]
    inner = back[y0 + 5 : y1 - 5, x0 + 5 : x1 - 5].astype(np.float32)
    ref = cv2.resize(images[1], (inner.shape[1], inner.shape[0]), interpolation=cv2.INTER_AREA)
    assert np.abs(inner - ref).mean() < 3.0
    # boxes run left to right without overlap
    assert all(a[2] < b[0] for a, b in itertools.pairwise(boxes))
    with pytest.raises(ValueError, match="same length"):
        viz.compose_retrieval_row(images[0], images[1:], [0.1], positives)


def test_save_retrieval_rows_selects_queries(tmp_path: Path, data_dir: Path) -> None:
    root = data_dir / "sacre_coeur"
    names = sorted(p.name for p in root.glob("*.jpg"))
    idx = np.array([[1, 2, -1], [0, 2, 3], [3, 0, 1]])
    scores = np.array([[0.9, 0.8, 0.0], [0.7, 0.6, 0.5], [0.4, 0.3, 0.2]], np.float32)
    written = viz.save_retrieval_rows(
        root,
        names[:3],
        root,
        names,
        idx,
        scores,
        tmp_path,
        select=[2, 0],
        positives=[np.array([2]), np.array([]), np.array([0, 1])],
        k=3,
        tile_height=80,
    )
    expect_names = [viz.picture_name(2, names[2]), viz.picture_name(0, names[0])]
    assert [p.name for p in written] == expect_names
    # query 0 has 2 retrieved (the -1 is skipped): query + 2 tiles; query 2: query + 3 tiles
    img0, img2 = _png(written[1]), _png(written[0])
    assert img0.shape[0] == img2.shape[0] and img0.shape[1] < img2.shape[1]
    # query 0: rank 1 (db 1) is not a positive, rank 2 (db 2) is
    _, boxes = viz.compose_retrieval_row(
        read_image(root / names[0]),
        [read_image(root / names[i]) for i in (1, 2)],
        [0.9, 0.8],
        query_label=names[0],
        labels=[names[1], names[2]],
        tile_height=80,
    )
    b = max(4, 80 // 30)
    assert np.all(_frame_pixels(img0, boxes[1], b) == viz.NEGATIVE_COLOR)
    assert np.all(_frame_pixels(img0, boxes[2], b) == viz.POSITIVE_COLOR)


def test_pair_matrix_layout() -> None:
    pairs = [("b.jpg", "a.jpg"), ("a.jpg", "b.jpg"), ("a.jpg", "c.jpg"), ("c.jpg", "d.jpg")]
    mat, rows, cols = viz.pair_matrix(pairs)
    assert rows == cols == ["a.jpg", "b.jpg", "c.jpg", "d.jpg"]
    expect = np.array([[0, 2, 1, 0], [2, 0, 0, 0], [1, 0, 0, 1], [0, 0, 1, 0]])
    assert (mat == expect).all()
    # localisation pairs (queries -> database): a rectangular matrix
    mat, rows, cols = viz.pair_matrix([("q2", "d1"), ("q1", "d1"), ("q1", "d3")])
    assert rows == ["q1", "q2"] and cols == ["d1", "d3"]
    assert mat.tolist() == [[1, 1], [1, 0]]


def test_plot_pair_matrix_png(tmp_path: Path) -> None:
    names = [f"img{i:02d}.jpg" for i in range(12)]
    pairs = [(names[i], names[(i + 1) % 12]) for i in range(12)]
    pairs += [(names[(i + 1) % 12], names[i]) for i in range(0, 12, 2)]
    path = viz.plot_pair_matrix(pairs, tmp_path / "m.png", size_inches=5, dpi=100)
    img = _png(path)
    assert img.shape == (500, 500, 3)
    dark = np.all(np.abs(img.astype(int) - [8, 48, 107]) < 4, axis=-1).sum()
    light = np.all(np.abs(img.astype(int) - [143, 184, 232]) < 4, axis=-1).sum()
    # 12 one-way cells x2 minus the 6 mutual pairs (x2 cells) -> both kinds are drawn
    assert dark > 100 and light > 100


def test_a_failed_picture_write_leaves_nothing(tmp_path: Path, monkeypatch) -> None:
    """A full disk mid-write: no partial PNG at the output (a rerun needs no --overwrite)."""
    import errno

    from matplotlib.figure import Figure

    def full(self, fname, **kwargs):
        Path(fname).write_bytes(b"\x89PNG partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(Figure, "savefig", full)
    pairs = [("a.jpg", "b.jpg")]
    with pytest.raises(OSError, match="No space left"):
        viz.plot_pair_matrix(pairs, tmp_path / "m.png", size_inches=2, dpi=50)
    assert list(tmp_path.iterdir()) == []
    monkeypatch.setattr("PIL.Image.Image.save", lambda self, fp, **kw: full(None, fp))
    with pytest.raises(OSError, match="No space left"):
        viz.save_png(np.zeros((4, 4, 3), np.uint8), tmp_path / "r.png")
    assert list(tmp_path.iterdir()) == []


def test_visualize_pairs(tmp_path: Path, data_dir: Path) -> None:
    root = data_dir / "sacre_coeur"
    names = sorted(p.name for p in root.glob("*.jpg"))
    pairs = [(a, b) for i, a in enumerate(names) for b in names[i + 1 : i + 4]]
    write_pairs(tmp_path / "pairs.txt", pairs)
    out = viz.visualize_pairs(
        tmp_path / "pairs.txt", root, tmp_path / "viz", num_queries=3, k=2, tile_height=60
    )
    assert out[-1].name == "pair_matrix.png" and len(out) == 4
    for p in out[:-1]:
        img = _png(p)
        # a title line, the tiles, two caption lines at least (rank, name)
        assert img.shape[0] >= 12 + 60 + 2 * 4 + 2 * 13 + 8 + 12
        # no ground truth in a pairs file: grey frames
        assert (np.all(img == viz.UNKNOWN_COLOR, axis=-1)).sum() > 2 * 60 * 4


def test_topdown_frame() -> None:
    rng = np.random.default_rng(0)
    up = np.array([0.2, -0.9, 0.3])
    up /= np.linalg.norm(up)
    a = np.cross(up, [1.0, 0, 0])
    a /= np.linalg.norm(a)
    b = np.cross(up, a)
    # cameras along a street (long in a), slightly spread in b, on the plane normal to "up"
    centers = np.outer(rng.uniform(-50, 50, 40), a) + np.outer(rng.uniform(-5, 5, 40), b)
    axes = viz.topdown_frame(centers, None)
    assert np.allclose(axes @ axes.T, np.eye(3), atol=1e-9)
    assert np.linalg.det(axes) == pytest.approx(1.0)
    assert abs(axes[2] @ up) == pytest.approx(1.0, abs=1e-6)
    assert abs(axes[0] @ a) == pytest.approx(1.0, abs=1e-2)  # main direction horizontal
    # cameras that agree on "up" set the sign and direction, even when collinear
    line = np.outer(np.linspace(0, 10, 5), a)
    ups = np.repeat(up[None], 5, 0) + 0.05 * rng.normal(size=(5, 3))
    axes = viz.topdown_frame(line, ups)
    assert axes[2] @ up > 0.99


def test_plot_reconstruction_topdown(tmp_path: Path) -> None:
    opts = pycolmap.SyntheticDatasetOptions()
    opts.num_points3D = 300
    rec = pycolmap.synthesize_dataset(opts)
    path = viz.plot_reconstruction_topdown(rec, tmp_path / "top.png", size_inches=6, dpi=100)
    img = _png(path)
    assert img.shape == (600, 600, 3)
    red = (img[..., 0] > 200) & (img[..., 1] < 40) & (img[..., 2] < 40)
    assert red.sum() > 10 * rec.num_reg_images()  # every camera centre is drawn
    # some cameras marked apart (megaloc-extend's added photos): orange, the others red
    some = sorted(im.name for im in rec.images.values())[:2]
    path = viz.plot_reconstruction_topdown(
        rec, tmp_path / "hl.png", size_inches=6, dpi=100, highlight=some
    )
    marked = _png(path)
    orange = (marked[..., 0] > 230) & (np.abs(marked[..., 1].astype(int) - 159) < 25)
    orange &= marked[..., 2] < 80
    red_now = (marked[..., 0] > 200) & (marked[..., 1] < 40) & (marked[..., 2] < 40)
    assert orange.sum() > 10 * len(some) and red_now.sum() < red.sum()
    # the CLI reads a model folder
    from megaloc_sfm.cli.viz import main

    model = tmp_path / "model"
    model.mkdir()
    rec.write(str(model))
    assert main(["reconstruction", "--model", str(model), "--output", str(tmp_path / "c.png")]) == 0
    assert _png(tmp_path / "c.png").shape[:2] == (960, 960)
    assert main(["reconstruction", "--model", str(model), "--output", str(tmp_path / "c.png")]) == 1
    assert main(["reconstruction", "--model", str(tmp_path / "nope"), "--output", "x.png"]) == 1


def test_viz_modules_split_and_reexported() -> None:
    from megaloc_sfm import viz_pairs

    for name in ("pair_matrix", "plot_pair_matrix", "save_pair_rows", "visualize_pairs"):
        assert getattr(viz, name) is getattr(viz_pairs, name) and name in viz.__all__
    for module in (viz, viz_pairs):
        assert len(Path(module.__file__).read_text().splitlines()) <= 400


def test_viz_cli_every_option_has_help() -> None:
    import argparse

    from megaloc_sfm.cli.viz import build_parser

    parser = build_parser()
    subs = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert set(subs.choices) == {"rows", "matrix", "reconstruction", "localize"}
    assert subs.help
    for what, sub in subs.choices.items():
        for action in sub._actions:
            if isinstance(action, argparse._HelpAction):
                continue
            assert action.help and action.help.strip(), f"{what} {action.option_strings}"


def test_viz_cli_rows_and_matrix(tmp_path: Path, data_dir: Path, capsys) -> None:
    import h5py

    from megaloc_sfm.cli.viz import main

    root = data_dir / "sacre_coeur"
    names = sorted(p.name for p in root.glob("*.jpg"))
    rng = np.random.default_rng(0)
    desc = rng.normal(size=(len(names), 16)).astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True)
    h5 = tmp_path / "d.h5"
    with h5py.File(h5, "w") as f:
        for n, d in zip(names, desc, strict=True):
            f.create_group(n).create_dataset("global_descriptor", data=d)
    out = tmp_path / "rows"
    assert (
        main(
            [
                "rows",
                "--images",
                str(root),
                "--descriptors",
                str(h5),
                "--output",
                str(out),
                "--num-queries",
                "2",
                "--k",
                "3",
                "--tile-height",
                "50",
            ]
        )
        == 0
    )
    assert len(list(out.glob("*.png"))) == 2
    pairs = tmp_path / "pairs.txt"
    write_pairs(pairs, [(names[0], names[1]), (names[1], names[2])])
    assert main(["matrix", "--pairs", str(pairs), "--output", str(tmp_path / "m.png")]) == 0
    # partners of a pairs file, ranked and scored by the descriptors
    both = tmp_path / "both"
    triangle = [(names[0], names[1]), (names[0], names[2]), (names[1], names[2])]
    pairs = write_pairs(tmp_path / "pairs2.txt", triangle)
    assert (
        main(
            [
                "rows",
                "--images",
                str(root),
                "--pairs",
                str(pairs),
                "--descriptors",
                str(h5),
                "--output",
                str(both),
                "--tile-height",
                "50",
            ]
        )
        == 0
    )
    # rows draws rows only (the matrix is `megaloc-viz matrix`), straight into --output;
    # mapping pairs: every image is a query, with its partners from both columns
    assert sorted(p.name for p in both.glob("*.png")) == [
        viz.picture_name(i, names[i]) for i in range(3)
    ]
    assert f"wrote 3 picture(s) to {both}" in capsys.readouterr().out
    assert _png(tmp_path / "m.png").shape == (840, 840, 3)
    assert main(["rows", "--images", str(root), "--output", str(tmp_path / "x")]) == 1
    # k < 1 would draw query-only rows; nothing is written
    for bad in (["--k", "0"], ["--k", "-2"], ["--num-queries", "0"]):
        out_bad = tmp_path / "bad"
        code = main(
            ["rows", "--images", str(root), "--pairs", str(pairs), "--output", str(out_bad), *bad]
        )
        assert code == 1 and f"{bad[0]} must be at least 1" in capsys.readouterr().err
        assert not out_bad.exists()
    # --overwrite of a rows folder leaves no picture of the earlier run; files vs folders
    argv = ["rows", "--images", str(root), "--descriptors", str(h5), "--output", str(out)]
    assert main([*argv, "--num-queries", "1", "--overwrite"]) == 0
    assert len(list(out.glob("*.png"))) == 1
    assert main(["matrix", "--pairs", str(pairs), "--output", str(out), "--overwrite"]) == 1
    assert "must be a PNG file path, not a folder" in capsys.readouterr().err
    assert main([*argv[:-1], str(tmp_path / "m.png"), "--overwrite"]) == 1
    assert "must be a folder for the pictures, not a file" in capsys.readouterr().err
    # --overwrite removes the pictures it recorded only; the photo folder itself is refused
    (out / "mine.png").write_bytes(b"a picture of the user's")
    assert main([*argv, "--num-queries", "2", "--overwrite"]) == 0
    assert (out / "mine.png").is_file() and len(list(out.glob("*.png"))) == 3
    photos = tmp_path / "photos"
    shutil.copytree(root, photos)
    before = sorted(photos.iterdir())
    inside = ["rows", "--images", str(photos), "--descriptors", str(h5), "--overwrite"]
    for target in (photos, photos / "pictures"):
        assert main([*inside, "--output", str(target)]) == 1
        assert "inside the image folder" in capsys.readouterr().err
    assert sorted(photos.iterdir()) == before
