"""Run-folder checkpoints: the weights and the training state are one pair even when a save is
killed half-way; metrics are cut back to the resumed step; the best record travels with its file."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest
from conftest import tiny_model, tiny_state
from safetensors.torch import load_file

from megaloc_sfm.train import checkpoint as ckpt


def _weight(output: Path) -> float:
    return float(load_file(str(output / ckpt.MODEL_FILE))["weight"][0, 0])


def test_pair_saved_and_loaded(tmp_path):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(5))
    state = ckpt.load_checkpoint(tmp_path)
    assert state["step"] == 5 and _weight(tmp_path) == 1.0
    assert ckpt.model_metadata(tmp_path / ckpt.MODEL_FILE)["step"] == "5"
    assert sorted(p.name for p in tmp_path.iterdir()) == [ckpt.MODEL_FILE, ckpt.STATE_FILE]


def _kill_at_rename(monkeypatch, name: str) -> None:
    """Make the rename onto ``name`` die as a kill would (nothing after it runs)."""
    real = os.replace

    def replace(src, dst):
        if Path(dst).name == name:
            raise KeyboardInterrupt
        real(src, dst)

    monkeypatch.setattr(ckpt.os, "replace", replace)


def _killed_save(monkeypatch, path, at: str, value: float, step: int) -> None:
    """A save of ``tiny_model(value)`` at ``step`` killed (Ctrl-C) as it renames ``at``."""
    with monkeypatch.context() as m:
        _kill_at_rename(m, at)
        with pytest.raises(KeyboardInterrupt):
            ckpt.save_checkpoint(path, tiny_model(value), tiny_state(step))


def test_kill_between_the_two_renames_is_finished_on_resume(tmp_path, monkeypatch):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(5))
    _killed_save(monkeypatch, tmp_path, ckpt.STATE_FILE, 2.0, 10)
    assert _weight(tmp_path) == 2.0  # the new weights are in place, the old state too
    assert ckpt.read_state(tmp_path)["step"] == 5
    state = ckpt.load_checkpoint(tmp_path)
    assert state["step"] == 10 and state["optimizer"] == {"at": 10}
    assert (
        ckpt.read_state(tmp_path)["save_id"]
        == ckpt.model_metadata(tmp_path / ckpt.MODEL_FILE)["save_id"]
    )
    assert not list(tmp_path.glob("*.tmp"))


def test_first_save_killed_between_the_renames_can_be_resumed(tmp_path, monkeypatch):
    _killed_save(monkeypatch, tmp_path, ckpt.STATE_FILE, 2.0, 1)
    (tmp_path / ckpt.CONFIG_FILE).write_text("seed: 0\n")
    assert not (tmp_path / ckpt.STATE_FILE).exists()
    ckpt.check_run_dir(tmp_path, resume=True, overwrite=False)
    assert ckpt.load_checkpoint(tmp_path)["step"] == 1
    assert ckpt.read_state(tmp_path)["step"] == 1


def test_kill_before_the_model_rename_keeps_the_old_pair(tmp_path, monkeypatch):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(5))
    _killed_save(monkeypatch, tmp_path, ckpt.MODEL_FILE, 2.0, 10)
    assert (tmp_path / f"{ckpt.STATE_FILE}.tmp").is_file()
    state = ckpt.load_checkpoint(tmp_path)
    assert state["step"] == 5 and _weight(tmp_path) == 1.0
    assert not list(tmp_path.glob("*.tmp"))


def test_weights_of_another_save_are_refused(tmp_path):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(5))
    other = tmp_path / "other"
    other.mkdir()
    ckpt.save_checkpoint(other, tiny_model(2.0), tiny_state(10))
    os.replace(other / ckpt.MODEL_FILE, tmp_path / ckpt.MODEL_FILE)
    with pytest.raises(ckpt.RunFolderError) as caught:
        ckpt.load_checkpoint(tmp_path)
    message = str(caught.value)
    assert "(iteration 10)" in message and "(iteration 5)" in message
    assert "not from one save" in message and "\n" not in message


def test_damaged_state_is_one_line(tmp_path):
    ckpt.save_checkpoint(tmp_path, tiny_model(1.0), tiny_state(5))
    (tmp_path / ckpt.STATE_FILE).write_bytes(b"\x00garbage")
    with pytest.raises(ckpt.RunFolderError, match="the checkpoint is damaged"):
        ckpt.load_checkpoint(tmp_path)


def test_metrics_cut_back_to_the_resumed_step(tmp_path):
    records = [{"step": s, "loss": 1.0 / s} for s in (1, 2, 3, 4)]
    records.insert(2, {"step": 2, "val": {"R@1": 50.0}})
    text = "".join(json.dumps(r) + "\n" for r in records) + '{"step": 5, "lo'  # torn last line
    (tmp_path / ckpt.METRICS_FILE).write_text(text)
    assert ckpt.truncate_metrics(tmp_path, 2) == 3  # steps 3 and 4, and the torn line
    kept = [json.loads(x) for x in (tmp_path / ckpt.METRICS_FILE).read_text().splitlines()]
    assert kept == records[:3]
    assert ckpt.truncate_metrics(tmp_path, 2) == 0


def test_best_record_is_read_from_the_best_weights(tmp_path):
    assert ckpt.read_best(tmp_path) is None
    best = {"step": 12, "value": 61.5, "metric": "R@5"}
    ckpt.save_best(tiny_model(3.0), tmp_path, best)
    assert ckpt.read_best(tmp_path) == best
    assert float(load_file(str(tmp_path / "best" / ckpt.MODEL_FILE))["weight"][0, 0]) == 3.0


def test_failed_start_removed_only_without_a_checkpoint(tmp_path):
    out = tmp_path / "run"
    created = ckpt.prepare_run_dir(out, resume=False, overwrite=False)
    assert created
    (out / ckpt.CONFIG_FILE).write_text("seed: 0\n")
    ckpt.log_metrics(out, {"step": 1, "loss": 1.0})
    ckpt.save_best(tiny_model(1.0), out, {"step": 1, "value": 1.0, "metric": "R@1"})
    assert ckpt.remove_failed_start(out, created)
    assert not out.exists()  # the corrected command can use the folder again
    # a folder that held a user's file before: only the run's files go
    out.mkdir()
    (out / "notes.txt").write_text("mine")
    created = ckpt.prepare_run_dir(out, resume=False, overwrite=True)
    (out / ckpt.CONFIG_FILE).write_text("seed: 0\n")
    assert not created and ckpt.remove_failed_start(out, created)
    assert [p.name for p in out.iterdir()] == ["notes.txt"]
    # a run that saved a checkpoint keeps everything
    (out / ckpt.CONFIG_FILE).write_text("seed: 0\n")
    ckpt.save_checkpoint(out, tiny_model(1.0), tiny_state(3))
    assert not ckpt.remove_failed_start(out, False)
    assert {ckpt.CONFIG_FILE, ckpt.MODEL_FILE, ckpt.STATE_FILE} <= {p.name for p in out.iterdir()}
