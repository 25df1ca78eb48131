"""megaloc-train refuses unusable settings in one line, before any file is written or any model
is loaded; the warm-up fits short runs; --resume takes the run's saved configuration."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
import yaml
from conftest import train_cli_args

from megaloc_sfm.config import ConfigError
from megaloc_sfm.train import toydata


@pytest.fixture(scope="module")
def folders(tmp_path_factory, data_dir: Path) -> Path:
    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:3])
    return toydata.make_folders(tmp_path_factory.mktemp("opts") / "folders", photos)


@pytest.fixture(scope="module")
def val_set(tmp_path_factory, data_dir: Path) -> Path:
    """A validation set with 5 database images (megaloc-eval layout)."""
    root = tmp_path_factory.mktemp("val")
    corridor = data_dir / "corridor"
    for sub, names in (("query", [0, 12]), ("ref", [0, 6, 12, 18, 24])):
        (root / sub).mkdir()
        for n in names:
            name = f"{n:07d}.jpg"
            (root / sub / name).write_bytes((corridor / sub / name).read_bytes())
    (root / "ground_truth.txt").write_text("0000000.jpg 0000000.jpg\n0000012.jpg 0000012.jpg\n")
    return root


def _base(folders: Path, out: Path) -> list[str]:
    return [*train_cli_args(folders, out), "--places-per-batch", "2"]


BAD = [
    (["train.schedule=cosin"], "train.schedule must be one of cosine, linear, constant"),
    (["train.save_every=0"], "train.save_every must be an integer of at least 1"),
    (["train.log_every=0"], "train.log_every must be an integer of at least 1"),
    (["--iterations", "0"], "--iterations / train.iterations must be an integer of at least 1"),
    (["--iterations", "-3"], "--iterations / train.iterations must be an integer of at least 1"),
    (["train.iterations=2.5"], "--iterations / train.iterations must be an integer"),
    (["--image-size", "112"], "--image-size / train.image_size must be an integer of at least 126"),
    (["--image-size", "0"], "--image-size / train.image_size must be an integer of at least 126"),
    (["train.trainable_blocks=13"], "train.trainable_blocks must be an integer from 0 to 12"),
    (["train.trainable_blocks=-1"], "train.trainable_blocks must be an integer from 0 to 12"),
    (["--lr", "0"], "--lr / train.lr must be a positive number"),
    (["--lr=-1e-5"], "--lr / train.lr must be a positive number"),
    (["train.lr=.nan"], "--lr / train.lr must be a positive number"),
    (["train.precision=fp16"], "train.precision must be one of bf16, fp32"),
    (["train.warmup=-1"], "train.warmup must be an integer of at least 0"),
    (["train.dropout=1"], "train.dropout must be a number from 0 to below 1"),
    (["augment.ops=15"], "augment.ops must be an integer from 0 to 14"),
    (["augment.magnitude=0"], "augment.magnitude must be a number above 0 and below 30"),
    (["train.grad_clip=0"], "train.grad_clip must be a positive number or null"),
    (["seed=-1"], "seed must be an integer >= 0"),
]


@pytest.mark.parametrize(("extra", "message"), BAD, ids=[" ".join(b[0]) for b in BAD])
def test_bad_settings_refused_before_any_work(tmp_path, folders, capsys, extra, message):
    from megaloc_sfm.cli.train import main

    out = tmp_path / "run"
    assert main(_base(folders, out) + extra) == 1
    err = capsys.readouterr().err
    assert message in err, err
    assert err.count("\n") == 1  # one line, no traceback
    assert not out.exists()


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["val.every=0"], "val.every must be an integer of at least 1"),
        (["val.batch_size=0"], "val.batch_size must be an integer of at least 1"),
        (["val.metric=R@3"], "val.metric must be one of R@1, R@5, R@10"),
        (["val.without_positive=drop"], "val.without_positive must be one of miss, skip"),
        (["val.image_size=100"], "val.image_size must be an integer of at least 126"),
        # 5 database images: R@5 would be 100% whatever the weights, it cannot pick the best
        (["val.metric=R@5"], "val.metric R@5 cannot pick the best weights"),
    ],
)
def test_bad_validation_settings_refused_before_any_work(
    tmp_path, folders, val_set, capsys, extra, message
):
    from megaloc_sfm.cli.train import main

    out = tmp_path / "run"
    assert main([*_base(folders, out), "--val", str(val_set), *extra]) == 1
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1, err
    assert not out.exists()


class _MeanColour(torch.nn.Module):
    """A stand-in retrieval model: the unit mean colours of the top and bottom halves."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = x.shape[2] // 2
        halves = [x[:, :, :h].mean((2, 3)), x[:, :, h:].mean((2, 3))]
        return torch.nn.functional.normalize(torch.cat(halves, dim=1), dim=1)


def test_validation_leaves_out_recalls_the_database_cannot_tell_apart(val_set):
    from megaloc_sfm.train.options import normalise
    from megaloc_sfm.train.validate import ValidationSet

    conf = normalise({"val": {"root": str(val_set), "image_size": 126}})["val"]
    val = ValidationSet(conf)
    assert val.ns == [1]  # R@5 and R@10 need more than 5 database images
    recalls = val.evaluate(_MeanColour(), torch.device("cpu"))
    assert list(recalls) == ["R@1"] and 0 <= recalls["R@1"] <= 100


@pytest.mark.parametrize(("policy", "expected"), [("miss", 50.0), ("skip", 100.0)])
def test_validation_counts_queries_without_positive_as_megaloc_eval_does(
    tmp_path, val_set, policy, expected
):
    """Two queries, copies of database photos; one has no positive. megaloc-eval's default
    counts it as a miss (R@1 50%, not the 100% that leaving it out gives)."""
    from megaloc_sfm.train.options import normalise
    from megaloc_sfm.train.validate import ValidationSet

    root = tmp_path / "val"
    (root / "query").mkdir(parents=True)
    (root / "ref").mkdir()
    for path in sorted((val_set / "ref").iterdir()):
        (root / "ref" / path.name).write_bytes(path.read_bytes())
    for name, source in (("a.jpg", "0000000.jpg"), ("b.jpg", "0000012.jpg")):
        (root / "query" / name).write_bytes((val_set / "ref" / source).read_bytes())
    (root / "ground_truth.txt").write_text("a.jpg 0000000.jpg\n")  # b.jpg: no positive
    conf = normalise({"val": {"root": str(root), "image_size": 126, "without_positive": policy}})
    recalls = ValidationSet(conf["val"]).evaluate(_MeanColour(), torch.device("cpu"))
    assert recalls == {"R@1": expected}


def test_warmup_is_capped_for_runs_shorter_than_it():
    from megaloc_sfm.train.options import default_conf, effective_warmup, lr_factor

    tc = dict(default_conf["train"], iterations=40, warmup=500, schedule="constant")
    assert effective_warmup(tc) == 4  # a tenth of the run
    factors = [lr_factor(s, tc) for s in range(40)]
    assert factors[3] == 1.0 and max(factors) == 1.0  # the run reaches train.lr
    assert factors[0] == pytest.approx(0.25)
    long = dict(tc, iterations=2000)
    assert effective_warmup(long) == 500  # a warm-up shorter than the run is kept
    assert lr_factor(499, long) == 1.0 and lr_factor(0, long) == pytest.approx(1 / 500)


def _saved_run(tmp_path: Path, folders: Path) -> Path:
    from megaloc_sfm.config import save_yaml
    from megaloc_sfm.train.options import normalise

    run = tmp_path / "run"
    run.mkdir()
    conf = normalise(
        {
            "datasets": [{"type": "folders", "root": str(folders)}],
            "weights": "/w/start.safetensors",
            "train": {"iterations": 10, "lr": 2e-5, "places_per_batch": 3},
        }
    )
    save_yaml(conf, run / "config.yaml")
    return run


def test_resume_takes_the_saved_config(tmp_path, folders, monkeypatch):
    from megaloc_sfm.train.resume import resume_conf

    run = _saved_run(tmp_path, folders)
    conf, changes = resume_conf(run, {})
    assert changes == {} and conf["train"]["lr"] == 2e-5 and conf["train"]["places_per_batch"] == 3
    assert conf["weights"] == "/w/start.safetensors"  # the starting weights record is kept
    # the original command again: same values, the dataset root written another way
    monkeypatch.chdir(folders.parent)
    same = {
        "datasets": [{"type": "folders", "root": f"./{folders.name}/", "min_images": 4}],
        "train": {"lr": "2e-5", "places_per_batch": 3, "iterations": 25, "num_workers": 0},
        "device": "auto",
    }
    conf, changes = resume_conf(run, same)
    assert changes == {"train.iterations": 25, "train.num_workers": 0}
    assert conf["train"]["iterations"] == 25 and conf["train"]["lr"] == 2e-5


def test_resume_refuses_other_settings_in_one_line(tmp_path, folders):
    from megaloc_sfm.train.resume import resume_conf

    run = _saved_run(tmp_path, folders)
    before = (run / "config.yaml").read_text()
    user = {
        "train": {"lr": 1e-4, "trainable_blocks": 2, "iterations": 30},
        "datasets": [{"type": "folders", "root": str(tmp_path)}],
        "weights": "/w/other.safetensors",
    }
    with pytest.raises(ConfigError) as caught:
        resume_conf(run, user)
    message = str(caught.value)
    assert "\n" not in message
    for part in (
        "train.lr 0.0001 (run: 2e-05)",
        "train.trainable_blocks 2 (run: 4)",
        "datasets",
        "weights '/w/other.safetensors' (run: '/w/start.safetensors')",
    ):
        assert part in message, message
    assert "train.iterations" not in message.split("Drop those")[0]  # a safe change
    assert (run / "config.yaml").read_text() == before
    # a hand-broken saved config names the file
    (run / "config.yaml").write_text(yaml.safe_dump({"train": {"lr": -1.0}}))
    with pytest.raises(ConfigError) as caught:
        resume_conf(run, {})
    assert "config.yaml: --lr / train.lr must be a positive number" in str(caught.value)


def test_resume_names_options_the_saved_run_predates(tmp_path):
    """A run saved before msls.refresh_every existed, resumed with a --config file that sets it
    (today's bundled train.yaml does): refused, saying why and how to resume."""
    from megaloc_sfm.config import save_yaml
    from megaloc_sfm.train.datasets.msls import default_conf as msls_defaults
    from megaloc_sfm.train.options import normalise
    from megaloc_sfm.train.resume import resume_conf

    run = tmp_path / "run"
    run.mkdir()
    old_entry = {"type": "msls", **msls_defaults, "root": str(tmp_path)}
    for key in ("refresh_every", "refresh_places", "refresh_images"):
        del old_entry[key]  # the entry as an earlier version saved it
    saved = normalise({"datasets": [{"type": "msls", "root": str(tmp_path)}]})
    saved["datasets"] = [old_entry]
    save_yaml(saved, run / "config.yaml")
    resume_conf(run, {})  # alone: goes on as it began
    bundled = {"datasets": [{"type": "msls", "root": str(tmp_path), "refresh_every": 1000}]}
    with pytest.raises(ConfigError) as caught:
        resume_conf(run, bundled)
    message = str(caught.value)
    assert "datasets.0.refresh_every 1000 (run: None)" in message
    assert "config.yaml predates datasets.0.refresh_every (the run goes on without it)" in message
    assert message.endswith(f"resume with --output {run} --resume alone.") and "\n" not in message
    # an option the saved entry holds is refused without that explanation
    with pytest.raises(ConfigError) as caught:
        resume_conf(run, {"datasets": [{"type": "msls", "root": str(tmp_path), "radius": 5}]})
    assert "datasets.0.radius 5" in str(caught.value) and "predates" not in str(caught.value)


@pytest.mark.parametrize(
    "datasets",
    [5, [{"type": ["gsv_cities"], "root": "/d"}], ["gsv_cities"]],
    ids=["a number", "a type that is a list", "an entry that is a string"],
)
def test_resume_of_a_hand_broken_older_config_is_one_line(tmp_path, datasets):
    """An older run's config.yaml (no ``init``: its defaults are filled in) whose datasets
    were edited into something else is refused in one line, not with a TypeError."""
    from megaloc_sfm.errors import UserError
    from megaloc_sfm.train.resume import resume_conf

    (tmp_path / "config.yaml").write_text(yaml.safe_dump({"datasets": datasets}))
    with pytest.raises(UserError) as caught:
        resume_conf(tmp_path, {})
    assert "\n" not in str(caught.value) and "datasets" in str(caught.value)


def test_resume_and_overwrite_together_refused(tmp_path, folders, capsys):
    from megaloc_sfm.cli.train import main

    assert main([*_base(folders, tmp_path), "--resume", "--overwrite"]) == 1
    err = capsys.readouterr().err
    assert "pass only one" in err and err.count("\n") == 1
    assert main(["--output", str(tmp_path / "none"), "--resume"]) == 1
    err = capsys.readouterr().err
    assert "cannot resume" in err and "training_state.pt not found" in err
    assert not (tmp_path / "none").exists()
