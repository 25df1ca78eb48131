"""Rows and matrix of query -> database pairs whose two folders repeat each other's names
(data/corridor: query/0000000.jpg and ref/0000000.jpg are different photos)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from conftest import unit, write_h5

from megaloc_sfm import viz
from megaloc_sfm.cli.viz import main as viz_cli

NAMES = [f"{i:07d}.jpg" for i in range(6)]


@pytest.fixture
def corridor(tmp_path: Path, data_dir: Path):
    """Query and database descriptors (same names, other vectors) and q -> db pairs."""
    q, d = unit(6, 16, seed=7), unit(6, 16, seed=8)
    qh5 = write_h5(tmp_path / "q.h5", dict(zip(NAMES, q, strict=True)))
    dh5 = write_h5(tmp_path / "d.h5", dict(zip(NAMES, d, strict=True)))
    order = np.argsort(-(q @ d.T), axis=1, kind="stable")[:, :2]  # each query's true top 2
    pairs = tmp_path / "pairs.txt"
    pairs.write_text("".join(f"{NAMES[i]} {NAMES[j]}\n" for i in range(6) for j in order[i]))
    return data_dir / "corridor", qh5, dh5, pairs, order


def _drawn(monkeypatch) -> list[tuple[Path, list[Path]]]:
    calls: list[tuple[Path, list[Path]]] = []
    monkeypatch.setattr(
        viz, "save_retrieval_row", lambda q, p, out, *a, **k: calls.append((q, p)) or out
    )
    return calls


def test_rows_of_two_folders_show_each_querys_own_partners(corridor, tmp_path, monkeypatch):
    root, qh5, dh5, pairs, order = corridor
    calls = _drawn(monkeypatch)
    viz.save_pair_rows(pairs, root / "ref", tmp_path / "r", query_dir=root / "query",
                       num_queries=0, k=2)  # fmt: skip
    assert [q.name for q, _ in calls] == NAMES
    for i, (q, partners) in enumerate(calls):
        assert q.parent.name == "query" and {p.parent.name for p in partners} == {"ref"}
        assert [p.name for p in partners] == [NAMES[j] for j in order[i]]  # not the reverse
    calls.clear()
    viz.save_pair_rows(pairs, root / "ref", tmp_path / "r2", descriptors=qh5, db_descriptors=dh5,
                       query_dir=root / "query", num_queries=0, k=2)  # fmt: skip
    assert [[p.name for p in ps] for _, ps in calls] == [[NAMES[j] for j in o] for o in order]


def test_the_cli_ranks_and_counts_two_folders(corridor, tmp_path):
    root, qh5, dh5, pairs, _ = corridor
    argv = ["rows", "--images", str(root / "ref"), "--query-images", str(root / "query"),
            "--pairs", str(pairs), "--descriptors", str(qh5), "--db-descriptors", str(dh5),
            "--output", str(tmp_path / "rows"), "--k", "2"]  # fmt: skip
    assert viz_cli(argv) == 0 and len(list((tmp_path / "rows").glob("*.png"))) == 6
    out = tmp_path / "m.png"
    argv = ["matrix", "--pairs", str(pairs), "--images", str(root / "ref"),
            "--query-images", str(root / "query"), "--output", str(out)]  # fmt: skip
    assert viz_cli(argv) == 0 and out.is_file()


def test_rows_arguments_are_checked_before_old_pictures_go(tmp_path, data_dir, capsys):
    images = data_dir / "corridor" / "ref"
    out = tmp_path / "rows"
    h5 = write_h5(tmp_path / "d.h5", dict(zip(NAMES, unit(6, 16, seed=1), strict=True)))
    assert viz_cli(["rows", "--images", str(images), "--descriptors", str(h5), "--output",
                    str(out), "--k", "1", "--num-queries", "2"]) == 0  # fmt: skip
    before = sorted(out.iterdir())
    for extra in ([], ["--descriptors", str(h5), "--num", "3"]):
        assert viz_cli(["rows", "--images", str(images), "--output", str(out), "--overwrite",
                        *extra]) == 1  # fmt: skip
        assert "megaloc-viz" in capsys.readouterr().err
        assert sorted(out.iterdir()) == before  # nothing removed by a refused command
