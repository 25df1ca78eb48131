"""Run folders: weights with the published tensor names, optimizer state for --resume, config.

A run folder holds::

    model.safetensors     all 189 MegaLoc tensors, published names (loads in megaloc-extract)
    training_state.pt     step, optimizer, scheduler, best validation score
    config.yaml           the configuration of the run (--resume reads it)
    best/model.safetensors  the weights with the best validation recall (when validating)
    metrics.jsonl         one JSON line per logged step / validation

``model.safetensors`` and ``training_state.pt`` are one pair: a save writes
both to ``.tmp`` files first, then renames the model, then the state. Both
carry the same ``save_id`` (the model in its safetensors metadata), so a kill
between the two renames is detected on resume and finished (the complete
``training_state.pt.tmp`` is the new state), and a model file that belongs to
no state is refused.
"""

from __future__ import annotations

import errno
import json
import logging
import os
import pickle
import shutil
import uuid
from pathlib import Path
from typing import Any

import torch

from ..errors import UserError

logger = logging.getLogger(__name__)

MODEL_FILE = "model.safetensors"
STATE_FILE = "training_state.pt"
CONFIG_FILE = "config.yaml"
METRICS_FILE = "metrics.jsonl"
BEST_DIR = "best"
TB_DIR = "tb"
RUN_FILES = (MODEL_FILE, STATE_FILE, METRICS_FILE, CONFIG_FILE)
# what a start writes before its first checkpoint (a kill there leaves only these)
START_FILES = (CONFIG_FILE, METRICS_FILE, *(f"{n}.tmp" for n in RUN_FILES))
TB_PREFIX = "events.out.tfevents."


class RunFolderError(UserError):
    """A run folder that would be overwritten, or cannot be resumed."""


def check_run_dir(output: Path, resume: bool, overwrite: bool) -> None:
    """Refuse a non-empty ``output`` unless ``resume`` or ``overwrite``; creates nothing."""
    if resume and overwrite:
        raise RunFolderError(
            "--resume continues the run in --output and --overwrite replaces it: pass only one"
        )
    if resume:
        for name in (STATE_FILE, MODEL_FILE, CONFIG_FILE):
            pending = name == STATE_FILE and (output / f"{name}.tmp").is_file()
            if not (output / name).is_file() and not pending:
                raise RunFolderError(
                    f"cannot resume: {output / name} not found (no checkpoint was saved in "
                    f"{output}); start the run again without --resume"
                )
        return
    if output.exists() and not output.is_dir():
        raise RunFolderError(f"output {output} exists and is not a folder")
    if output.is_dir() and any(output.iterdir()) and not overwrite:
        if is_failed_start(output):
            return  # taken over by prepare_run_dir
        raise RunFolderError(
            f"output folder {output} is not empty; pass --resume to continue that run or "
            "--overwrite to replace it"
        )


def prepare_run_dir(output: Path, resume: bool, overwrite: bool) -> bool:
    """Create ``output`` (checked by :func:`check_run_dir`); clear an overwritten run's files.

    Returns whether the folder was created here (so a failed start may remove it).
    """
    check_run_dir(output, resume, overwrite)
    if resume:
        return False
    if not overwrite and output.is_dir() and any(output.iterdir()):
        logger.warning(
            "%s holds only the files of a start that stopped before its first checkpoint "
            "(no %s): starting the run over in it",
            output,
            STATE_FILE,
        )
    created = not output.exists()
    output.mkdir(parents=True, exist_ok=True)
    _remove_run_files(output)
    return created


def is_failed_start(output: Path) -> bool:
    """Whether ``output`` holds only what a fresh start writes before its first checkpoint.

    That is: no ``training_state.pt`` and no ``model.safetensors``, and nothing but
    ``config.yaml``, ``metrics.jsonl``, ``.tmp`` files of a save, ``tb/`` (TensorBoard
    event files only) and ``best/`` (its model file only). A folder holding anything else
    is never taken over.
    """
    if (output / STATE_FILE).exists() or (output / MODEL_FILE).exists():
        return False
    for entry in output.iterdir():
        if entry.is_symlink():
            return False
        if entry.name in START_FILES and entry.is_file():
            continue
        if entry.name == TB_DIR and entry.is_dir():
            allowed = lambda p: p.name.startswith(TB_PREFIX)  # noqa: E731
        elif entry.name == BEST_DIR and entry.is_dir():
            allowed = lambda p: p.name in (MODEL_FILE, f"{MODEL_FILE}.tmp")  # noqa: E731
        else:
            return False
        if not all(p.is_file() and not p.is_symlink() and allowed(p) for p in entry.iterdir()):
            return False
    return True


def _write_error(path: Path, err: BaseException, run: Path, need: int = 0) -> RunFolderError:
    """A one-line error for a file of the run folder ``run`` that could not be written."""
    text = str(err).lower()
    full = isinstance(err, OSError) and err.errno in (errno.ENOSPC, errno.EDQUOT)
    if full or any(s in text for s in ("no space left", "storagefull", "os error 28")):
        why = "no space left on the device"
    else:
        why = " ".join(str(err).split()) or type(err).__name__
        if len(why) > 160:
            why = why[:157] + "..."
        try:
            free = shutil.disk_usage(path.parent).free
        except OSError:
            free = None
        if free is not None and need and free < need:
            why = f"no space left on the device ({free / 2**20:.0f} MiB free) ({why})"
    if (run / STATE_FILE).is_file():
        then = "the checkpoint saved before is kept: free some space and rerun with --resume"
    else:
        then = "free some space and run the command again"
    return RunFolderError(f"cannot write {path}: {why}; {then}")


def _remove_run_files(output: Path) -> None:
    for name in RUN_FILES:
        (output / name).unlink(missing_ok=True)
        (output / f"{name}.tmp").unlink(missing_ok=True)
    for name in (BEST_DIR, TB_DIR):
        shutil.rmtree(output / name, ignore_errors=True)


def remove_failed_start(output: Path, created: bool) -> bool:
    """After a fresh run failed: remove what it wrote, unless it saved a checkpoint.

    A run with ``training_state.pt`` keeps everything (it can be resumed).
    Returns whether anything was removed.
    """
    if (output / STATE_FILE).exists() or not output.is_dir():
        return False
    _remove_run_files(output)
    if created and not any(output.iterdir()):
        output.rmdir()
    return True


def _state_dict(model: torch.nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().float().contiguous().cpu() for k, v in model.state_dict().items()}


def save_model(
    model: torch.nn.Module,
    path: Path,
    metadata: dict[str, Any] | None = None,
    run: Path | None = None,
) -> Path:
    """The full state dict as .safetensors (float32, the model's published names), written
    atomically; ``metadata`` values are stored as text in the file's header.

    A failed write (a full disk) removes the partial ``.tmp`` file, leaves ``path`` as it
    was and raises RunFolderError; ``run`` is the run folder ``path`` belongs to."""
    from safetensors import SafetensorError
    from safetensors.torch import save_file

    tmp = path.with_name(path.name + ".tmp")
    meta = {str(k): str(v) for k, v in (metadata or {}).items()}
    tensors = _state_dict(model)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        save_file(tensors, str(tmp), metadata=meta)
    except (OSError, SafetensorError, RuntimeError) as err:
        tmp.unlink(missing_ok=True)
        need = sum(t.numel() * t.element_size() for t in tensors.values())
        raise _write_error(path, err, run or path.parent, need) from None
    os.replace(tmp, path)
    return path


def model_metadata(path: Path) -> dict[str, str]:
    """The text metadata of a .safetensors header ({} when none or unreadable)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), "pt") as f:
            return dict(f.metadata() or {})
    except Exception:  # safetensors' own error type: a missing or damaged file
        return {}


def save_checkpoint(output: Path, model: torch.nn.Module, state: dict[str, Any]) -> None:
    """Write ``model.safetensors`` and ``training_state.pt`` as one pair (see the module doc)."""
    save_id = uuid.uuid4().hex
    state = {**state, "save_id": save_id}
    state_tmp = output / f"{STATE_FILE}.tmp"
    try:
        torch.save(state, state_tmp)
    except (OSError, RuntimeError, pickle.PicklingError) as err:
        state_tmp.unlink(missing_ok=True)
        raise _write_error(output / STATE_FILE, err, output) from None
    try:
        meta = {"step": state["step"], "save_id": save_id}
        save_model(model, output / MODEL_FILE, meta, output)
    except RunFolderError:
        state_tmp.unlink(missing_ok=True)  # the old pair stays as it was
        raise
    os.replace(state_tmp, output / STATE_FILE)


def _read_state(path: Path) -> dict[str, Any]:
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises many kinds for a damaged pickle
        raise RunFolderError(
            f"cannot read {path}: {err}; the checkpoint is damaged, start a new run"
        ) from err
    if not isinstance(state, dict) or "step" not in state:
        raise RunFolderError(f"{path} is not a megaloc-train state; start a new run")
    return state


def read_state(output: Path) -> dict[str, Any]:
    """``training_state.pt`` as it is (no check against the model; see load_checkpoint)."""
    return _read_state(output / STATE_FILE)


def load_checkpoint(output: Path) -> dict[str, Any]:
    """The training state of ``output``, checked to belong to its ``model.safetensors``.

    Finishes a save that was killed between its two renames; raises RunFolderError when
    the two files are from different saves.
    """
    path, tmp = output / STATE_FILE, output / f"{STATE_FILE}.tmp"
    meta = model_metadata(output / MODEL_FILE)
    state = _read_state(path) if path.is_file() else {"step": None}  # None: first save cut
    model_id = meta.get("save_id")
    if model_id is not None and state.get("save_id") != model_id:
        pending = _read_state(tmp) if tmp.is_file() else None
        if pending is None or pending.get("save_id") != model_id:
            raise RunFolderError(
                f"{output / MODEL_FILE} (iteration {meta.get('step', '?')}) and {path} "
                f"(iteration {state['step'] if path.is_file() else 'missing'}) are not from "
                "one save; put back the pair that was saved together, or start a new run"
            )
        logger.warning(
            "finishing the checkpoint of iteration %s (the run stopped while saving it)",
            pending["step"],
        )
        os.replace(tmp, path)
        state = pending
    elif model_id is None:
        if not path.is_file():
            raise RunFolderError(f"cannot resume: {path} not found; start a new run")
        logger.warning(
            "%s records no save id (an older version wrote it): cannot check that it goes with %s",
            output / MODEL_FILE,
            path,
        )
    tmp.unlink(missing_ok=True)
    (output / f"{MODEL_FILE}.tmp").unlink(missing_ok=True)
    return state


def save_best(model: torch.nn.Module, output: Path, best: dict[str, Any]) -> Path:
    """``best/model.safetensors``, its step, metric and value in its metadata."""
    return save_model(model, output / BEST_DIR / MODEL_FILE, best, output)


def read_best(output: Path) -> dict[str, Any] | None:
    """The record of ``best/model.safetensors`` (step, metric, value) or None."""
    meta = model_metadata(output / BEST_DIR / MODEL_FILE)
    try:
        best = {"step": int(meta["step"]), "value": float(meta["value"]), "metric": meta["metric"]}
        if "validation" in meta:  # the version of the validation that scored it
            best["validation"] = int(meta["validation"])
    except (KeyError, ValueError):
        return None
    return best


def log_metrics(output: Path, record: dict[str, Any]) -> None:
    try:
        with (output / METRICS_FILE).open("a", encoding="utf-8") as f:
            f.write(json.dumps(record) + "\n")
    except OSError as err:
        raise _write_error(output / METRICS_FILE, err, output) from None


def truncate_metrics(output: Path, step: int) -> int:
    """Drop the records of ``metrics.jsonl`` after ``step`` (a resumed run redoes them) and
    any torn last line; returns how many lines were dropped."""
    path = output / METRICS_FILE
    if not path.is_file():
        return 0
    lines = path.read_text(encoding="utf-8-sig").splitlines()
    kept = []
    for line in lines:
        try:
            record = json.loads(line)
        except json.JSONDecodeError:
            continue
        at = record.get("step") if isinstance(record, dict) else None
        if isinstance(at, int | float) and at <= step:
            kept.append(line)
    if len(kept) == len(lines):
        return 0
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text("".join(f"{line}\n" for line in kept), encoding="utf-8")
    os.replace(tmp, path)
    return len(lines) - len(kept)
