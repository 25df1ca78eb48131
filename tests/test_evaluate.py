"""megaloc-eval: the recall maths and the pipeline on bundled photos (ground truth:
test_ground_truth.py)."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from conftest import utm_name
from PIL import Image

from megaloc_sfm.evaluate import evaluate
from megaloc_sfm.ground_truth import load_ground_truth
from megaloc_sfm.io.h5 import read_descriptors
from megaloc_sfm.recall import (
    EvaluationError,
    drop_self,
    first_positive_rank,
    format_recall_table,
    recall_at_n,
    recall_from_ranks,
    split_recall_ns,
)
from megaloc_sfm.weights import resolve_weights

PRESET = "megaloc-max168"  # corridor (160x120) and Lund (-> 168x126) stay small: fast on a CPU


# ----------------------------------------------------------------------------- recall maths


def test_recall_on_handmade_rankings() -> None:
    ranked = np.array(
        [
            [4, 2, 7, 1, 0, 3],  # positive 4 at rank 1
            [5, 6, 3, 9, 8, 0],  # positive 3 at rank 3
            [1, 2, 3, 4, 5, 6],  # positives 8, 9: never retrieved
            [9, 8, 7, 6, 5, 0],  # positive 0 at rank 6
        ]
    )
    positives = [np.array([4]), np.array([3, 11]), np.array([8, 9]), np.array([0])]
    assert first_positive_rank(ranked, positives).tolist() == [0, 2, -1, 5]
    r = recall_at_n(ranked, positives, (1, 2, 3, 5, 6, 20))
    assert r == {1: 25.0, 2: 25.0, 3: 50.0, 5: 50.0, 6: 75.0, 20: 75.0}
    # -1 fills (a database smaller than k) never count, even if -1 were listed
    padded = np.array([[2, -1, -1], [-1, -1, -1]])
    assert recall_at_n(padded, [np.array([2]), np.array([-1, 0])], (1, 3)) == {1: 50.0, 3: 50.0}
    with pytest.raises(ValueError, match="positive"):
        recall_at_n(ranked, [*positives[:3], np.array([], np.int64)])


def test_recall_counts_queries_without_positive_as_misses_and_drops_self() -> None:
    # VPR-methods-evaluation's recall: hits / all queries, a query without positive a miss
    assert recall_from_ranks(np.array([0, 2, -1, -1]), (1, 3)) == {1: 25.0, 3: 50.0}
    indices = np.array([[3, 0, 1], [1, 2, 0], [2, 0, 1]])
    scores = np.array([[0.9, 0.8, 0.7], [1.0, 0.6, 0.5], [0.4, 0.3, 0.2]])
    got_i, got_s = drop_self(indices, scores, np.array([3, 1, -1]), 2)
    assert got_i.tolist() == [[0, 1], [2, 0], [2, 0]]  # self gone, order kept, cut to k
    assert got_s.tolist() == [[0.8, 0.7], [0.6, 0.5], [0.4, 0.3]]


def test_drop_self_keeps_the_order_of_long_rankings() -> None:
    """21 entries (numpy's default sort is not stable from 17): the 20 kept stay in order."""
    want = [i for i in range(21) if i != 3]
    got_i, got_s = drop_self(np.arange(21)[None], -np.arange(21.0)[None], np.array([3]), 20)
    assert got_i.tolist() == [want]
    assert got_s.tolist() == [[-float(i) for i in want]]
    # the query's own entry last or absent: the first 20 as they are
    got_i, _ = drop_self(np.arange(21)[None], -np.arange(21.0)[None], np.array([20]), 20)
    assert got_i.tolist() == [list(range(20))]
    got_i, _ = drop_self(np.arange(30)[None], -np.arange(30.0)[None], np.array([-1]), 25)
    assert got_i.tolist() == [list(range(25))]


def test_recall_ns_not_smaller_than_the_database_are_left_out() -> None:
    assert split_recall_ns([1, 5, 10, 20], 25) == ([1, 5, 10, 20], {})
    kept, left = split_recall_ns([1, 5, 10, 20], 12)
    assert kept == [1, 5, 10] and left["N"] == [20] and "12 database" in left["reason"]
    # N equal to the database size retrieves every image: always 100%, left out too
    kept, left = split_recall_ns([1, 5, 10, 20], 10)
    assert kept == [1, 5] and left["N"] == [10, 20] and "R@10, R@20" in left["reason"]
    with pytest.raises(EvaluationError, match="nothing to report"):
        split_recall_ns([10, 20], 8)


# ----------------------------------------------------------------------------- pipeline


def test_copied_queries_reach_full_recall(tmp_path: Path, data_dir: Path, fill_rule_model) -> None:
    src = data_dir / "lund" / "images"
    db_dir, q_dir = tmp_path / "db", tmp_path / "q"
    db_dir.mkdir()
    q_dir.mkdir()
    names = sorted(p.name for p in src.glob("*.jpg"))[::3]  # 10 images, ~20 m apart
    for n in names:
        shutil.copy(src / n, db_dir / n)
    lines = []
    for n in names[::2]:
        shutil.copy(src / n, q_dir / f"copy_of_{n}")
        lines.append(f"copy_of_{n} {n}")
    gt = tmp_path / "gt.txt"
    gt.write_text("\n".join(lines) + "\n")
    (db_dir / "broken.jpg").write_bytes(b"not a jpeg")  # unreadable: left out, not fatal
    conf = {"extract": PRESET, "extract_overrides": {"device": "cpu", "num_workers": 0}}
    result = evaluate(
        conf, db_dir, q_dir, ground_truth=gt, cache_dir=tmp_path / "cache", model=fill_rule_model
    )
    assert result["num_evaluated"] == 5 and result["num_database"] == 10
    assert result["recall"]["1"] == 100.0
    # 10 database images: R@10 and R@20 would be 100% whatever the model; not reported
    assert list(result["recall"]) == ["1", "5"]
    assert result["recall_left_out"]["N"] == [10, 20]
    assert result["settings"]["recall_at"] == [1, 5, 10, 20]
    assert "R@10, R@20 left out" in format_recall_table(result)


def _no_model(*args, **kwargs):
    raise AssertionError("the model was loaded")


def test_corridor_end_to_end_cli(
    tmp_path: Path, data_dir: Path, fill_rule_weights: Path, capsys, monkeypatch
) -> None:
    from megaloc_sfm.cli.evaluate import main

    corridor = data_dir / "corridor"
    db_dir, q_dir = tmp_path / "ref", tmp_path / "query"
    db_dir.mkdir()
    q_dir.mkdir()
    for i in range(0, 60, 3):  # 20 database and 20 query images of the first half of the walk
        shutil.copy(corridor / "ref" / f"{i:07d}.jpg", db_dir)
        shutil.copy(corridor / "query" / f"{i + 1:07d}.jpg", q_dir)
    out = tmp_path / "results.json"
    argv = [
        "--database",
        str(db_dir),
        "--queries",
        str(q_dir),
        "--ground-truth",
        str(corridor / "ground_truth.txt"),
        "--conf",
        PRESET,
        "--weights",
        str(fill_rule_weights),
        "--output",
        str(out),
        "--device",
        "cpu",
        "--num-workers",
        "0",
        "--save-predictions",
        "3",
        "--predictions-k",
        "4",
    ]
    assert main(argv) == 0
    res = json.loads(out.read_text())
    # 20 database images: R@20 would count every query, so it is left out, and said so
    assert list(res["recall"]) == ["1", "5", "10"]
    assert res["recall_left_out"]["N"] == [20] and "20 database" in res["recall_left_out"]["reason"]
    assert "R@20 left out" in capsys.readouterr().out
    vals = list(res["recall"].values())
    assert all(0 <= v <= 100 for v in vals) and vals == sorted(vals)
    # each corridor query has a positive among every third reference within +-2 places
    assert res["num_evaluated"] == 20 and res["num_without_positive"] == 0
    pred = tmp_path / "predictions"
    pictures = sorted(pred.glob("*.png"))
    assert len(pictures) == 3
    rows = [ln.split("\t") for ln in (pred / "predictions.tsv").read_text().splitlines()[1:]]
    assert len(rows) == 20 * 20 and {r[4] for r in rows} <= {"0", "1"}
    # recall@1 from the tsv equals the reported one
    top1 = [r for r in rows if r[1] == "1"]
    assert 100 * sum(r[4] == "1" for r in top1) / 20 == pytest.approx(res["recall"]["1"])
    # the existing results file is kept unless --overwrite; the cached descriptors are reused
    cache = sorted((tmp_path / "megaloc_eval_cache").glob("*.h5"))
    assert len(cache) == 2
    assert main(argv) == 1
    mtimes = [c.stat().st_mtime_ns for c in cache]
    # --overwrite with fewer pictures: the earlier run's pictures do not stay behind
    fewer = [
        ("2" if a == "3" and argv[i - 1] == "--save-predictions" else a) for i, a in enumerate(argv)
    ]
    assert main([*fewer, "--overwrite"]) == 0
    assert [c.stat().st_mtime_ns for c in cache] == mtimes
    assert json.loads(out.read_text())["recall"] == res["recall"]
    assert sorted(pred.glob("*.png")) == pictures[:2]
    # the weights are recorded by path and SHA-256; the same file through $MEGALOC_WEIGHTS
    # reuses the same cache (no model is loaded)
    sha = resolve_weights(fill_rule_weights).sha256
    assert res["settings"]["weights_sha256"] == sha
    assert res["settings"]["weights"] == str(fill_rule_weights)
    link = tmp_path / "same.safetensors"
    link.symlink_to(fill_rule_weights)
    no_flag = [a for i, a in enumerate(argv) if "--weights" not in (a, argv[i - 1])]
    monkeypatch.setenv("MEGALOC_WEIGHTS", str(link))
    monkeypatch.setattr("megaloc_sfm.weights.load_megaloc", _no_model)
    assert main([*no_flag, "--overwrite"]) == 0
    assert sorted((tmp_path / "megaloc_eval_cache").glob("*.h5")) == cache
    assert json.loads(out.read_text())["settings"]["weights"] == str(link)
    monkeypatch.undo()
    # a query photo replaced under the same name is described again, not taken from the cache
    qcache = next(c for c in cache if c.name.startswith("query"))
    before = read_descriptors(qcache, ["0000001.jpg"])[1]
    shutil.copy(corridor / "query" / "0000100.jpg", q_dir / "0000001.jpg")
    assert main([*argv, "--overwrite"]) == 0
    after = read_descriptors(qcache, ["0000001.jpg"])[1]
    assert float(before[0] @ after[0]) < 0.9999
    # a folder as --output is refused before any work
    folder = [(str(tmp_path) if a == str(out) else a) for a in argv]
    assert main([*folder, "--overwrite"]) == 1
    assert "--output must be a file path" in capsys.readouterr().err


def test_utm_named_set_end_to_end(tmp_path: Path, data_dir: Path, fill_rule_model) -> None:
    """Positives come from the names and --positive-dist; far queries are left out."""
    src = sorted((data_dir / "lund" / "images").glob("*.jpg"))[::7]  # 5 photos
    db_dir, q_dir = tmp_path / "db", tmp_path / "q"
    db_dir.mkdir()
    q_dir.mkdir()
    e0, n0 = 387000.0, 6173000.0
    for i, p in enumerate(src):
        shutil.copy(p, db_dir / utm_name(e0 + 20.0 * i, n0))
    # queries: copies of db 0 and db 3 placed 6 m north of them, and db 1's copy 500 m away
    shutil.copy(src[0], q_dir / utm_name(e0, n0 + 6.0))
    shutil.copy(src[3], q_dir / utm_name(e0 + 60.0, n0 + 6.0))
    shutil.copy(src[1], q_dir / utm_name(e0 + 20.0, n0 + 500.0))
    conf = {
        "extract": PRESET,
        "extract_overrides": {"device": "cpu", "num_workers": 0},
        "positive_dist": 10.0,
    }
    res = evaluate(conf, db_dir, q_dir, cache_dir=tmp_path / "cache", model=fill_rule_model)
    assert res["ground_truth"] == "utm-names"
    assert res["num_evaluated"] == 3 and res["num_without_positive"] == 1
    assert res["queries_without_positive"] == [utm_name(e0 + 20.0, n0 + 500.0)]
    assert res["recall"]["1"] == pytest.approx(200 / 3, abs=1e-3)  # the far query: a miss
    assert "were counted as misses" in format_recall_table(res)
    conf["without_positive"] = "skip"
    res = evaluate(conf, db_dir, q_dir, cache_dir=tmp_path / "cache", model=fill_rule_model)
    assert res["num_evaluated"] == 2 and res["num_without_positive"] == 1
    assert res["recall"]["1"] == 100.0  # the copies find their originals, the only positives
    assert "were left out" in format_recall_table(res)
    conf["without_positive"] = "drop"
    with pytest.raises(EvaluationError, match="without_positive must be 'miss' or 'skip'"):
        evaluate(conf, db_dir, q_dir, cache_dir=tmp_path / "cache", model=fill_rule_model)
    conf["without_positive"] = "miss"
    # 5 m: no query is within reach of any database image
    conf["positive_dist"] = 5.0
    with pytest.raises(EvaluationError, match="no query has a positive"):
        evaluate(conf, db_dir, q_dir, cache_dir=tmp_path / "cache", model=fill_rule_model)


def test_predictions_folder_inside_the_photos_is_refused(tmp_path: Path, data_dir: Path) -> None:
    """Pictures never go among the photos, and --overwrite deletes only recorded pictures."""
    from megaloc_sfm.io.pictures import PictureFolderError

    db_dir, q_dir = tmp_path / "db", tmp_path / "q"
    for d in (db_dir, q_dir):
        d.mkdir()
        Image.open(data_dir / "corridor" / "ref" / "0000000.jpg").save(d / "0000000.png")
    conf = {"predictions": {"num": 1}}
    for folder in (db_dir, q_dir / "pictures"):
        with pytest.raises(PictureFolderError, match="inside the image folder"):
            evaluate(conf, db_dir, q_dir, predictions_dir=folder, overwrite=True)
    assert (db_dir / "0000000.png").is_file()


def test_one_folder_as_queries_and_database_never_retrieves_itself(
    tmp_path: Path, data_dir: Path, fill_rule_model, monkeypatch
) -> None:
    """Lund as both sets: each photo is ranked against the 28 others (no 100% by self-match)."""
    lund = data_dir / "lund" / "images"
    conf = {
        "extract": PRESET,
        "extract_overrides": {"device": "cpu", "num_workers": 0},
        "predictions": {"num": 2, "k": 3},
    }
    preds = tmp_path / "pred"
    res = evaluate(conf, lund, lund, cache_dir=tmp_path / "cache", model=fill_rule_model,
                   predictions_dir=preds)  # fmt: skip
    assert res["num_self_matches"] == 29 == res["num_queries"]
    assert "left out of its own ranking" in format_recall_table(res)
    rows = [r.split("\t") for r in (preds / "predictions.tsv").read_text().splitlines()[1:]]
    assert rows and all(q != d for q, _, d, _, _ in rows)  # never itself
    assert len(rows) == 29 * 20  # R@20 asked: 20 of the 28 others for each query
    names = sorted(p.name for p in lund.glob("*.jpg"))
    gt = load_ground_truth(lund, names, lund, names, positive_dist=25.0)
    own = {n: i for i, n in enumerate(names)}
    hits = 0
    last: dict[str, float] = {}
    for q, rank, d, score, flag in rows:
        others = set(gt.positives[own[q]].tolist()) - {own[q]}
        is_pos = own[d] in others
        # 1/0 with ground truth, also for a query whose sole positive would have been itself
        # (it has none left: a miss, framed red in the pictures), never "-"
        assert flag == ("1" if is_pos else "0"), (q, d)
        hits += rank == "1" and is_pos
        # best first: a query's scores never increase down its ranking
        assert float(score) <= last.get(q, np.inf), (q, rank)
        last[q] = float(score)
    assert res["recall"]["1"] == pytest.approx(100.0 * hits / 29, abs=1e-3)
    assert res["recall"]["1"] < 100.0
    # within 3 m some photos have no positive: their rows say 0 (a miss), not "-" (no truth)
    near = {**conf, "positive_dist": 3.0}
    res3 = evaluate(near, lund, lund, cache_dir=tmp_path / "cache", model=fill_rule_model,
                    predictions_dir=tmp_path / "pred3")  # fmt: skip
    without = set(res3["queries_without_positive"])
    assert without and res3["ground_truth"] == "exif-gps"
    rows3 = [
        r.split("\t") for r in (tmp_path / "pred3" / "predictions.tsv").read_text().split("\n")
    ]
    flags = [r[4] for r in rows3[1:] if len(r) == 5 and r[0] in without]
    assert flags and set(flags) == {"0"}
    # a complete predictions folder is not replaced without --overwrite ...
    again = {"cache_dir": tmp_path / "cache", "model": fill_rule_model, "predictions_dir": preds}
    with pytest.raises(EvaluationError, match="already exists; pass --overwrite"):
        evaluate(conf, lund, lund, **again)
    # ... but what an interrupted run drew is (Ctrl-C after the first picture)
    import megaloc_sfm.viz as viz_module

    real, calls = viz_module.save_retrieval_row, []

    def interrupted(*args, **kwargs):
        if calls:
            raise KeyboardInterrupt
        calls.append(1)
        return real(*args, **kwargs)

    with monkeypatch.context() as m:
        m.setattr(viz_module, "save_retrieval_row", interrupted)
        with pytest.raises(KeyboardInterrupt):
            evaluate(conf, lund, lund, overwrite=True, **again)
    assert len(list(preds.glob("*.png"))) == 1
    assert evaluate(conf, lund, lund, **again)["predictions"]["pictures"] == 2
    assert len(list(preds.glob("*.png"))) == 2
    (preds / "mine.txt").write_text("a file of the user's")  # not a leftover: refused again
    with monkeypatch.context() as m:
        m.setattr(viz_module, "save_retrieval_row", interrupted)
        calls.clear()
        with pytest.raises(KeyboardInterrupt):
            evaluate(conf, lund, lund, overwrite=True, **again)
    with pytest.raises(EvaluationError, match="already exists"):
        evaluate(conf, lund, lund, **again)
    assert (preds / "mine.txt").read_text() == "a file of the user's"


def test_one_utm_folder_as_both_leaves_out_itself_and_the_n_it_makes_trivial(
    tmp_path: Path, data_dir: Path, fill_rule_model
) -> None:
    """3 UTM-named photos as queries and database: each query ranks the 2 others, so R@2
    would be 100% whatever the model; the photo 500 m from the others has no positive
    once itself (0 m away) is left out."""
    src = sorted((data_dir / "lund" / "images").glob("*.jpg"))[:3]
    folder = tmp_path / "set"
    folder.mkdir()
    e0, n0 = 387000.0, 6173000.0
    names = [utm_name(e0, n0), utm_name(e0 + 10.0, n0), utm_name(e0 + 500.0, n0)]
    for p, n in zip(src, names, strict=True):
        shutil.copy(p, folder / n)
    conf = {
        "extract": PRESET,
        "extract_overrides": {"device": "cpu", "num_workers": 0},
        "recall_at": [1, 2],
    }
    res = evaluate(conf, folder, folder, cache_dir=tmp_path / "cache", model=fill_rule_model)
    assert res["ground_truth"] == "utm-names"
    assert res["num_self_matches"] == 3 and res["num_database"] == 3
    assert res["num_without_positive"] == 1
    assert res["queries_without_positive"] == [names[2]]
    assert list(res["recall"]) == ["1"]
    assert res["recall_left_out"]["N"] == [2]
    assert "not smaller than the 2 database image(s)" in res["recall_left_out"]["reason"]
    # the far photo is a miss; the two 10 m apart count when each is the other's nearest
    # descriptor (from the cached descriptors: one file, the folder being both sets)
    (cached,) = (tmp_path / "cache").glob("*.h5")
    x = read_descriptors(cached, names)[1]
    sims = x @ x.T
    np.fill_diagonal(sims, -np.inf)
    hits = sum(int(np.argmax(sims[i])) == 1 - i for i in (0, 1))
    assert res["recall"]["1"] == pytest.approx(100.0 * hits / 3, abs=1e-3)


def test_every_help_text_reads_as_written() -> None:
    """argparse %-formats option help but not a description: no stray '%%' either way."""
    from megaloc_sfm.cli import evaluate, extract, localize, merge, pairs, sfm, train, viz

    for cli in (evaluate, extract, localize, merge, pairs, sfm, train, viz):
        text = cli.build_parser().format_help()
        assert "%%" not in text and "%(" not in text, cli.__name__
