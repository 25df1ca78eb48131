"""A killed and resumed CPU run ends bit-identical to an uninterrupted one (augmentation on), with
the run's own saved configuration; a run that fails before its first checkpoint leaves nothing."""

from __future__ import annotations

import json
from pathlib import Path

import pytest
import yaml
from conftest import tiny_train_args
from safetensors.torch import load_file

from megaloc_sfm.train import checkpoint as ckpt
from megaloc_sfm.train import toydata


@pytest.fixture(scope="module")
def folders(tmp_path_factory, data_dir: Path) -> Path:
    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:4])
    return toydata.make_folders(tmp_path_factory.mktemp("resume") / "folders", photos)


def _args(folders: Path, weights: Path) -> list[str]:
    return [*tiny_train_args(folders, weights), "train.log_every=1"]


def _losses(run: Path) -> list[tuple[int, float]]:
    lines = (run / ckpt.METRICS_FILE).read_text().splitlines()
    return [(r["step"], r["loss"]) for r in map(json.loads, lines) if "loss" in r]


def test_killed_and_resumed_run_matches_an_uninterrupted_one(
    tmp_path, folders, fill_rule_weights, monkeypatch, capsys
):
    from megaloc_sfm.cli.train import main

    args = _args(folders, fill_rule_weights)
    straight, killed = tmp_path / "straight", tmp_path / "killed"
    assert main([*args, "--output", str(straight), "train.save_every=2"]) == 0
    conf = yaml.safe_load((straight / ckpt.CONFIG_FILE).read_text())
    assert conf["augment"]["enabled"] and conf["augment"]["ops"] > 0  # RandAugment is on

    real_save = ckpt.save_checkpoint

    def killed_at_2(output, model, state):
        if state["step"] == 2:
            raise KeyboardInterrupt  # killed after logging iteration 2, before saving it
        real_save(output, model, state)

    with monkeypatch.context() as m:
        m.setattr(ckpt, "save_checkpoint", killed_at_2)
        assert main([*args, "--output", str(killed), "train.save_every=1"]) == 130
    assert ckpt.read_state(killed)["step"] == 1
    assert [s for s, _ in _losses(killed)] == [1, 2]
    saved_config = (killed / ckpt.CONFIG_FILE).read_bytes()
    capsys.readouterr()

    # options that differ from the saved run are refused in one line, before any work
    for extra, named in ((["--lr", "0.5"], "train.lr"), (["train.trainable_blocks=2"], "blocks")):
        assert main(["--output", str(killed), "--resume", *extra]) == 1
        err = capsys.readouterr().err
        assert named in err and "config.yaml" in err and err.count("\n") == 1, err

    assert main(["--output", str(killed), "--resume"]) == 0  # the saved config is enough
    a = load_file(str(straight / ckpt.MODEL_FILE))
    b = load_file(str(killed / ckpt.MODEL_FILE))
    changed = [k for k in a if not bool((a[k] == b[k]).all())]
    assert not changed, changed[:5]
    assert _losses(killed) == _losses(straight)  # iteration 2 logged once, with the same loss
    assert (killed / ckpt.CONFIG_FILE).read_bytes() == saved_config
    kept = yaml.safe_load(saved_config)
    assert Path(kept["weights"]) == fill_rule_weights.resolve()  # where the run started


def test_run_failing_before_its_first_checkpoint_leaves_nothing(
    tmp_path, data_dir, fill_rule_weights, capsys
):
    from megaloc_sfm.cli.train import main

    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:2])
    broken = toydata.make_folders(tmp_path / "broken", photos)
    for path in broken.rglob("*.jpg"):
        path.write_bytes(b"not an image")  # found only when the first sub-batch is loaded
    out = tmp_path / "run"
    args = _args(broken, fill_rule_weights)
    assert main([*args, "--output", str(out)]) == 1
    err = capsys.readouterr().err  # the progress bar's line, then the error
    last = err.strip().splitlines()[-1]
    assert last.startswith("megaloc-train: error: folders: 20 draws") and "Traceback" not in err
    assert "unreadable images" in last and str(broken) in last
    assert not out.exists()  # the corrected command is not refused as "not empty"


def test_data_error_mid_run_saves_the_run_first(
    tmp_path, folders, fill_rule_weights, monkeypatch, capsys
):
    from megaloc_sfm.cli.train import main
    from megaloc_sfm.train.data import SubBatches
    from megaloc_sfm.train.datasets import DatasetError

    real_draw = SubBatches.draw

    def draw(self, it, attempt=0):
        if it == 1:
            raise DatasetError("the data went away")
        return real_draw(self, it, attempt)

    monkeypatch.setattr(SubBatches, "draw", draw)
    out = tmp_path / "run"
    args = [*_args(folders, fill_rule_weights), "--iterations", "3", "train.save_every=10"]
    assert main([*args, "--output", str(out)]) == 1
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "the data went away" in last and "the run is saved at iteration 1" in last, last
    assert ckpt.load_checkpoint(out)["step"] == 1  # kept, and resumable
    assert {ckpt.CONFIG_FILE, ckpt.MODEL_FILE, ckpt.METRICS_FILE} <= {p.name for p in out.iterdir()}


def test_a_gsv_cities_run_resumes_with_the_sampling_it_began_with(
    tmp_path, data_dir, fill_rule_weights, capsys
):
    """Dataset entries are saved with their defaults: a resume cannot take same_city (or
    any later default) as missing, which only runs older than same_city may be."""
    from megaloc_sfm.cli.train import main
    from megaloc_sfm.train.resume import resume_conf

    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:6])
    gsv = toydata.make_gsv_cities(tmp_path / "gsv", photos)
    run = tmp_path / "run"
    args = [*tiny_train_args(gsv, fill_rule_weights), "--iterations", "1"]
    args[1] = f"gsv_cities:{gsv}"
    assert main([*args, "--output", str(run)]) == 0
    saved = yaml.safe_load((run / ckpt.CONFIG_FILE).read_text())
    assert saved["datasets"][0]["same_city"] is True  # saved with the default of its day
    assert resume_conf(run, {})[0]["datasets"][0]["same_city"] is True

    # a run older than same_city (its config has no init either) goes on mixing cities
    del saved["init"], saved["datasets"][0]["same_city"]
    (run / ckpt.CONFIG_FILE).write_text(yaml.safe_dump(saved))
    assert resume_conf(run, {})[0]["datasets"][0]["same_city"] is False
    # and the refusal of the command line's dataset names the option that differs
    capsys.readouterr()
    assert main(["--output", str(run), "--resume", "--dataset", f"gsv_cities:{gsv}"]) == 1
    assert "datasets.0.same_city True (run: False)" in capsys.readouterr().err


def test_a_best_score_of_an_older_validation_is_not_compared(tmp_path, caplog):
    """Validation now counts as megaloc-eval: a run's best scored the old way (R@1 100 with
    a query that found itself) would never be beaten, and best/ would stay stale."""
    import torch

    from megaloc_sfm.train.resume import current_best
    from megaloc_sfm.train.validate import VALIDATION_VERSION

    new = {"step": 4, "value": 61.0, "metric": "R@1", "validation": VALIDATION_VERSION}
    ckpt.save_best(torch.nn.Linear(2, 2), tmp_path, new)
    assert ckpt.read_best(tmp_path) == new  # the version travels with best/
    assert current_best(ckpt.read_best(tmp_path), VALIDATION_VERSION) == new
    old = {"step": 2, "value": 100.0, "metric": "R@1"}  # written before the version existed
    with caplog.at_level("WARNING"):
        assert current_best(old, VALIDATION_VERSION) is None
    assert "scored by an older validation" in caplog.text
