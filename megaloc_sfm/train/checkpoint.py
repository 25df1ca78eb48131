"""Run folders: weights with the published tensor names, optimizer state for --resume, config.

A run folder holds::

    model.safetensors     all 189 MegaLoc tensors, published names (loads in megaloc-extract)
    training_state.pt     step, optimizer, scheduler, RNG state, best validation score
    config.yaml           the merged configuration of the run
    best/model.safetensors  the weights with the best validation recall (when validating)
    metrics.jsonl         one JSON line per logged step / validation
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

import torch

from ..errors import UserError

MODEL_FILE = "model.safetensors"
STATE_FILE = "training_state.pt"
CONFIG_FILE = "config.yaml"


class RunFolderError(UserError):
    """A run folder that would be overwritten, or cannot be resumed."""


def check_run_dir(output: Path, resume: bool, overwrite: bool) -> None:
    """Refuse a non-empty ``output`` unless ``resume`` or ``overwrite``; creates nothing."""
    if resume:
        if not (output / STATE_FILE).is_file():
            raise RunFolderError(f"cannot resume: {output / STATE_FILE} not found")
        return
    if output.exists() and not output.is_dir():
        raise RunFolderError(f"output {output} exists and is not a folder")
    if output.is_dir() and any(output.iterdir()) and not overwrite:
        raise RunFolderError(
            f"output folder {output} is not empty; pass --resume to continue that run or "
            "--overwrite to replace it"
        )


def prepare_run_dir(output: Path, resume: bool, overwrite: bool) -> None:
    """Create ``output`` (checked by :func:`check_run_dir`); clear an overwritten run's files."""
    check_run_dir(output, resume, overwrite)
    if resume:
        return
    output.mkdir(parents=True, exist_ok=True)
    import shutil

    for name in (MODEL_FILE, STATE_FILE, "metrics.jsonl", CONFIG_FILE):
        (output / name).unlink(missing_ok=True)
    shutil.rmtree(output / "best", ignore_errors=True)


def save_model(model: torch.nn.Module, path: Path) -> Path:
    """The full state dict as .safetensors, float32, with the model's (published) names."""
    from ..weights import save_weights

    path.parent.mkdir(parents=True, exist_ok=True)
    return save_weights({k: v.float() for k, v in model.state_dict().items()}, path)


def save_state(output: Path, state: dict[str, Any]) -> Path:
    """Write ``training_state.pt`` atomically."""
    path = output / STATE_FILE
    tmp = path.with_name(path.name + ".tmp")
    torch.save(state, tmp)
    os.replace(tmp, path)
    return path


def load_state(output: Path) -> dict[str, Any]:
    path = output / STATE_FILE
    try:
        return torch.load(path, map_location="cpu", weights_only=False)
    except (OSError, RuntimeError, EOFError) as err:
        raise RunFolderError(f"cannot read {path}: {err}; restart without --resume") from err


def log_metrics(output: Path, record: dict[str, Any]) -> None:
    with (output / "metrics.jsonl").open("a") as f:
        f.write(json.dumps(record) + "\n")
