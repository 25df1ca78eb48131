"""Run folders: a start killed before its first checkpoint is taken over by the same command;
a failed checkpoint write is one line and keeps the previous pair; --resume works from another
working directory and refuses another number of processes."""

from __future__ import annotations

import os
from pathlib import Path

import pytest
import torch
import yaml
from conftest import tiny_model, tiny_state
from safetensors import SafetensorError
from safetensors.torch import load_file

from megaloc_sfm.train import checkpoint as ckpt
from megaloc_sfm.train import toydata

FULL = 'Error while serializing: IoError(Os { code: 28, kind: StorageFull, message: "No space" })'


def _weight(path: Path) -> float:
    return float(load_file(str(path))["weight"][0, 0])


def _start_files(run: Path) -> Path:
    run.mkdir()
    (run / ckpt.CONFIG_FILE).write_text("seed: 0\n")
    (run / ckpt.METRICS_FILE).write_text('{"step": 1, "loss": 0.5}\n')
    (run / ckpt.TB_DIR).mkdir()
    (run / ckpt.TB_DIR / "events.out.tfevents.1.host.2.0").write_bytes(b"x")
    return run


def test_failed_start_is_taken_over(tmp_path, caplog):
    run = _start_files(tmp_path / "run")
    (run / f"{ckpt.STATE_FILE}.tmp").write_bytes(b"cut")  # killed during the first save
    ckpt.check_run_dir(run, resume=False, overwrite=False)  # not refused
    with caplog.at_level("WARNING"):
        assert ckpt.prepare_run_dir(run, resume=False, overwrite=False) is False
    assert "before its first checkpoint" in caplog.text and str(run) in caplog.text
    assert list(run.iterdir()) == []


@pytest.mark.parametrize(
    "extra",
    ["notes.txt", ckpt.MODEL_FILE, ckpt.STATE_FILE, "tb/mine.txt", "best/other.safetensors", "d/"],
)
def test_folder_with_other_files_is_not_taken_over(tmp_path, extra):
    run = _start_files(tmp_path / "run")
    path = run / extra
    path.parent.mkdir(exist_ok=True)
    if extra.endswith("/"):
        path.mkdir()
    else:
        path.write_bytes(b"keep me")
    with pytest.raises(ckpt.RunFolderError, match="is not empty"):
        ckpt.prepare_run_dir(run, resume=False, overwrite=False)
    assert path.exists() and (run / ckpt.CONFIG_FILE).is_file()


def _fail_safetensors(monkeypatch) -> None:
    import safetensors.torch

    def save_file(tensors, filename, metadata=None):
        Path(filename).write_bytes(b"partial")
        raise SafetensorError(FULL)

    monkeypatch.setattr(safetensors.torch, "save_file", save_file)


def _check_one_line_and_kept(err: ckpt.RunFolderError, run: Path, name: str) -> None:
    text = str(err)
    assert "\n" not in text and f"cannot write {run / name}" in text, text
    assert "no space left on the device" in text, text
    assert not list(run.rglob("*.tmp"))
    state = ckpt.load_checkpoint(run)
    assert state["step"] == 1 and _weight(run / ckpt.MODEL_FILE) == 1.0


def test_model_write_failure_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(1))
    with monkeypatch.context() as m:
        _fail_safetensors(m)
        with pytest.raises(ckpt.RunFolderError) as info:
            ckpt.save_checkpoint(tmp_path, tiny_model(2.0), tiny_state(2))
    _check_one_line_and_kept(info.value, tmp_path, ckpt.MODEL_FILE)
    assert "--resume" in str(info.value)


def test_state_write_failure_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(1))

    def torch_save(obj, f, *args, **kwargs):
        Path(f).write_bytes(b"partial")
        raise RuntimeError("[enforce fail at inline_container.cc:603] . unexpected pos 64")

    with monkeypatch.context() as m:
        m.setattr(ckpt.torch, "save", torch_save)
        with pytest.raises(ckpt.RunFolderError) as info:
            ckpt.save_checkpoint(tmp_path, tiny_model(2.0), tiny_state(2))
    text = str(info.value)
    assert "\n" not in text and f"cannot write {tmp_path / ckpt.STATE_FILE}" in text, text
    assert "unexpected pos" in text
    assert not list(tmp_path.rglob("*.tmp"))
    assert ckpt.load_checkpoint(tmp_path)["step"] == 1


def test_best_write_failure_keeps_the_previous_best(tmp_path, monkeypatch):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(1))
    ckpt.save_best(tiny_model(1.0), tmp_path, {"step": 1, "value": 50.0, "metric": "R@1"})
    with monkeypatch.context() as m:
        _fail_safetensors(m)
        with pytest.raises(ckpt.RunFolderError) as info:
            ckpt.save_best(tiny_model(2.0), tmp_path, {"step": 2, "value": 60.0, "metric": "R@1"})
    best = tmp_path / ckpt.BEST_DIR / ckpt.MODEL_FILE
    _check_one_line_and_kept(info.value, tmp_path, f"{ckpt.BEST_DIR}/{ckpt.MODEL_FILE}")
    assert _weight(best) == 1.0 and ckpt.read_best(tmp_path)["step"] == 1


# --- toy runs (each saves a full ~900 MB checkpoint)


@pytest.fixture(scope="module")
def folders(tmp_path_factory, data_dir: Path) -> Path:
    photos = toydata.load_photos(sorted((data_dir / "lund" / "images").glob("*.jpg"))[:4])
    return toydata.make_folders(tmp_path_factory.mktemp("runfolder") / "folders", photos)


def _args(dataset: str, weights: str, iterations: int = 1) -> list[str]:
    return [
        *("--dataset", f"folders:{dataset}", "--iterations", str(iterations)),
        *("--places-per-batch", "2", "--image-size", "126", "--weights", weights),
        *("--device", "cpu", "train.num_workers=0", "train.warmup=0", "train.log_every=1"),
    ]


def test_killed_start_is_rerun_by_the_same_command(
    tmp_path, folders, fill_rule_weights, monkeypatch, capsys, caplog
):
    from megaloc_sfm.cli.train import main

    out = tmp_path / "run"
    args = [*_args(str(folders), str(fill_rule_weights)), "--output", str(out)]

    def killed(*args):
        raise KeyboardInterrupt

    with monkeypatch.context() as m:  # SIGKILL before the first checkpoint: no cleanup runs
        m.setattr(ckpt, "save_checkpoint", killed)
        m.setattr(ckpt, "remove_failed_start", lambda *a: False)
        assert main(args) == 130
    assert (out / ckpt.CONFIG_FILE).is_file() and not (out / ckpt.STATE_FILE).exists()
    capsys.readouterr()
    with caplog.at_level("WARNING"):
        assert main(args) == 0, capsys.readouterr().err
    assert "before its first checkpoint" in caplog.text
    assert ckpt.load_checkpoint(out)["step"] == 1


def test_resume_from_another_directory_and_world_size(
    tmp_path, folders, fill_rule_weights, monkeypatch, capsys, caplog
):
    from megaloc_sfm.cli.train import main

    start, elsewhere = tmp_path / "start", tmp_path / "elsewhere"
    start.mkdir()
    elsewhere.mkdir()
    monkeypatch.chdir(start)
    rel = os.path.relpath(folders, start)
    assert main([*_args(rel, os.path.relpath(fill_rule_weights, start)), "--output", "run"]) == 0
    run = start / "run"
    conf = yaml.safe_load((run / ckpt.CONFIG_FILE).read_text())
    assert conf["datasets"][0]["root"] == str(folders.resolve())  # saved absolute
    state = ckpt.read_state(run)
    assert state["world_size"] == 1

    monkeypatch.chdir(elsewhere)
    capsys.readouterr()
    assert main(["--output", str(run), "--resume"]) == 0, capsys.readouterr().err  # complete

    # another number of processes is refused in one line naming both
    torch.save({**state, "world_size": 2}, run / ckpt.STATE_FILE)
    assert main(["--output", str(run), "--resume", "--iterations", "2"]) == 1
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "with 2 process(es)" in err and "has 1" in err, err

    # a state of an older version (no world size): a warning; the absolute root is the same
    torch.save({k: v for k, v in state.items() if k != "world_size"}, run / ckpt.STATE_FILE)
    resume = ["--output", str(run), "--resume", "--iterations", "2"]
    with monkeypatch.context() as m, caplog.at_level("WARNING"):
        _fail_safetensors(m)  # and a full disk at the save: one line, step 1 kept
        assert main([*resume, "--dataset", f"folders:{folders}"]) == 1
    err = capsys.readouterr().err
    assert "records no world size" in caplog.text
    last = err.strip().splitlines()[-1]
    assert "cannot write" in last and "no space left" in last and "Traceback" not in err, err
    assert ckpt.load_checkpoint(run)["step"] == 1 and not list(run.rglob("*.tmp"))
    assert main(resume) == 0, capsys.readouterr().err
    assert ckpt.read_state(run)["step"] == 2 and ckpt.read_state(run)["world_size"] == 1
