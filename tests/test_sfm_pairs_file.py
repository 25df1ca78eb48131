"""megaloc-sfm on a pairs file made elsewhere (megaloc-pairs, hloc, COLMAP): ``--pairs-file``
(retrieval ``file``) matches exactly those pairs; bad files are refused before any work."""

from __future__ import annotations

import json
from itertools import combinations
from pathlib import Path

import pytest
from conftest import SMALL_SFM_NAMES
from conftest import run_small_sfm as _run


def _summary(out: Path) -> dict:
    return json.loads((out / "summary.json").read_text())


def test_a_users_pairs_file_is_matched_as_given(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    pairs = list(combinations(SMALL_SFM_NAMES, 2))
    # as hloc writes them: both directions, and a self pair that COLMAP would refuse
    lines = [f"{a} {b}" for a, b in pairs] + [f"{b} {a}" for a, b in pairs[:2]]
    lines.append(f"{SMALL_SFM_NAMES[0]} {SMALL_SFM_NAMES[0]}")
    user = tmp_path / "pairs-netvlad.txt"
    user.write_text("# from hloc\n" + "\n".join(lines) + "\n")
    out = tmp_path / "out"
    given = ("--retrieval", "file", "--pairs-file", str(user))  # after the helper's exhaustive
    assert _run(small_images, out, *given) == 0
    s = _summary(out)
    assert s["retrieval"] == "file" and s["pairs_file"] == str(user)
    assert s["pairs"]["listed"] == 6 and s["registered"] == 4
    written = (out / "pairs-file.txt").read_text().split("\n")
    assert [tuple(x.split()) for x in written if x] == pairs  # unique, in the file's order
    assert not (out / "global-feats-megaloc.h5").exists()  # no weights, no descriptors
    # the same file again: nothing to redo; fewer pairs: matching and mapping are redone
    assert _run(small_images, out, *given) == 0
    assert _summary(out)["skipped"] == ["pairs", "features", "matching", "mapping"]
    user.write_text("\n".join(f"{a} {b}" for a, b in pairs[1:]) + "\n")
    assert _run(small_images, out, *given) == 0
    s = _summary(out)
    assert s["skipped"] == ["features"] and s["pairs"]["listed"] == 5
    capsys.readouterr()


@pytest.mark.parametrize(
    ("content", "extra", "message"),
    [
        ("02928139_3448003521.jpg other/missing.jpg\n", [], "1 image(s) not among the images"),
        ("# only a comment\n", [], "holds no pair of two different images"),
        (None, [], "option 'pairs_file': file not found"),
        ("a.jpg b.jpg\n", ["--retrieval", "megaloc"], "is read by retrieval file only"),
    ],
    ids=["unknown-name", "no-pair", "missing-file", "other-retrieval"],
)
def test_bad_pairs_files_are_refused_before_any_work(
    small_images: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str], content, extra, message
) -> None:
    user = tmp_path / "pairs.txt"
    if content is not None:
        user.write_text(content)
    out = tmp_path / "out"
    assert _run(small_images, out, "--retrieval", "file", "--pairs-file", str(user), *extra) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists()


def test_pairs_file_is_saved_absolute_and_never_the_runs_own_copy(
    small_images: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    """A relative pairs_file (config or --set) is recorded absolute, so the saved config.yaml
    reruns from any folder; the pipeline's own pairs-file.txt is not an input (it would
    rerun three stages on every run)."""
    import yaml

    monkeypatch.chdir(tmp_path)
    Path("pf.txt").write_text("\n".join(" ".join(p) for p in combinations(SMALL_SFM_NAMES, 2)))
    out = tmp_path / "out"
    assert _run(small_images, out, "--retrieval", "file", "--set", "pairs_file=pf.txt") == 0
    saved = yaml.safe_load((out / "config.yaml").read_text())
    assert saved["pairs_file"] == str(tmp_path / "pf.txt")
    own = ("--retrieval", "file", "--pairs-file", str(out / "pairs-file.txt"))
    assert _run(small_images, out, *own) == 1
    assert "the copy this pipeline writes" in capsys.readouterr().err
