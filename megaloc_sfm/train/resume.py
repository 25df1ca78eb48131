"""``--resume``: the run's saved ``config.yaml`` is its configuration.

``megaloc-train --output RUN --resume`` alone continues a run. Options given
with it (a ``--config`` file, quick options, ``key=value``) must agree with
the saved configuration, except :data:`SAFE_ON_RESUME`, which leave the images
drawn unchanged:

- ``train.iterations``: extends (or shortens) the run; the learning-rate
  schedule is then that of a run of the new length, from the resumed step on;
- ``train.num_workers``, ``train.log_every``, ``train.save_every``,
  ``val.every``, ``val.batch_size``: speed, logging, checkpoints;
- ``device``: continue on another machine (GPU arithmetic, bf16 autocast,
  is not bit-identical to the CPU's).

Anything else that differs is refused in one line listing the differences.
"""

from __future__ import annotations

import importlib
import logging
from pathlib import Path
from typing import Any

from ..config import ConfigError, load_yaml, merge_conf
from . import checkpoint as ckpt
from .options import normalise

logger = logging.getLogger(__name__)

SAFE_ON_RESUME = (
    "train.iterations",
    "train.num_workers",
    "train.log_every",
    "train.save_every",
    "val.every",
    "val.batch_size",
    "device",
)


def given_keys(conf: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted paths of the values set in ``conf`` (lists, such as ``datasets``, are values)."""
    out = []
    for key, value in conf.items():
        path = f"{prefix}{key}"
        if isinstance(value, dict) and value:
            out += given_keys(value, f"{path}.")
        elif not isinstance(value, dict):
            out.append(path)
    return out


def lookup(conf: dict[str, Any], key: str) -> Any:
    node: Any = conf
    for part in key.split("."):
        node = node[part]
    return node


def _assign(conf: dict[str, Any], key: str, value: Any) -> None:
    *parents, last = key.split(".")
    node = conf
    for part in parents:
        node = node[part]
    node[last] = value


def full_dataset(spec: Any) -> Any:
    """A dataset entry with its module's defaults filled in (saved so, and compared so)."""
    if not isinstance(spec, dict) or not isinstance(spec.get("type"), str):
        return spec
    try:
        module = importlib.import_module(f"{__package__}.datasets.{spec['type']}")
        rest = {k: v for k, v in spec.items() if k != "type"}
        return {"type": spec["type"], **merge_conf(module.default_conf, rest)}
    except (ImportError, ConfigError):
        return spec


def same(a: Any, b: Any) -> bool:
    """Equal values; strings naming one path (``runs/x`` and ``/abs/runs/x/``) are equal."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(same(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple) and isinstance(b, list | tuple):
        return len(a) == len(b) and all(same(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, bool) or isinstance(b, bool):
        return a is b
    if isinstance(a, str) and isinstance(b, str) and a != b:
        return Path(a).expanduser().resolve() == Path(b).expanduser().resolve()
    return bool(a == b)


def _show(value: Any) -> str:
    text = repr(value) if isinstance(value, str) else str(value)
    return text if len(text) <= 80 else text[:77] + "..."


def _differences(key: str, new: Any, old: Any) -> list[str]:
    """``key NEW (run: OLD)`` for each differing leaf, down into dicts and equal-length lists."""
    if isinstance(new, dict) and isinstance(old, dict):
        keys = list(dict.fromkeys([*old, *new]))
        pairs = [(f"{key}.{k}", new.get(k, "(unset)"), old.get(k, "(unset)")) for k in keys]
    elif isinstance(new, list) and isinstance(old, list) and len(new) == len(old):
        pairs = [(f"{key}.{i}", a, b) for i, (a, b) in enumerate(zip(new, old, strict=True))]
    else:
        return [f"{key} {_show(new)} (run: {_show(old)})"]
    return [d for k, a, b in pairs if not same(a, b) for d in _differences(k, a, b)]


#: options added since runs were first written, with the behaviour of the runs without them
LEGACY: dict[str, Any] = {
    "init": "megaloc",  # runs always started from a MegaLoc checkpoint
    "train.dropout": 0.0,  # SALAD's dropout was an Identity
    "val.without_positive": "skip",  # validation left those queries out
}
LEGACY_DATASET: dict[str, dict[str, Any]] = {"gsv_cities": {"same_city": False}}


def fill_legacy(raw: dict[str, Any], path: Path) -> dict[str, Any]:
    """A saved configuration with the options it predates set to what the run did then (in
    place), so that a resume goes on as the run began; logs what it filled in."""
    filled = []
    # dataset entries were saved without their defaults until same_city came (with init):
    # a file with init took the defaults of its day, which are today's
    predates_same_city = "init" not in raw
    for key, value in LEGACY.items():
        *groups, name = key.split(".")
        node: Any = raw
        for part in groups:
            node = node.get(part) if isinstance(node, dict) else None
        if isinstance(node, dict) and name not in node:
            node[name] = value
            filled.append(f"{key}={value}")
    datasets = raw.get("datasets") if predates_same_city else None
    for i, entry in enumerate(datasets if isinstance(datasets, list) else []):
        kind = entry.get("type") if isinstance(entry, dict) else None
        for key, value in (LEGACY_DATASET.get(kind, {}) if isinstance(kind, str) else {}).items():
            if key not in entry:
                entry[key] = value
                filled.append(f"datasets.{i}.{key}={value}")
    if filled:
        logger.info("%s predates %s: the run goes on as it began", path, ", ".join(filled))
    return raw


def resume_conf(output: Path, user: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The configuration of the run in ``output``, with the safe changes of ``user`` applied.

    Returns ``(conf, changes)``; ``changes`` maps each changed key to its new value
    (empty when the saved config.yaml stays as it is). Raises ConfigError listing the
    options of ``user`` that differ from the saved configuration.
    """
    path = output / ckpt.CONFIG_FILE
    raw = load_yaml(path)
    saved_keys = _dataset_keys(raw)  # as written, before the legacy values are filled in
    if isinstance(raw, dict):
        fill_legacy(raw, path)
    try:
        saved = normalise(raw, where="conf")
    except ConfigError as err:
        raise ConfigError(f"{path}: {err}; fix that file to resume the run") from None
    mine = normalise(user)
    changes: dict[str, Any] = {}
    refused = []
    for key in given_keys(user):
        new, old = lookup(mine, key), lookup(saved, key)
        if key == "datasets":
            new, old = [full_dataset(d) for d in new], [full_dataset(d) for d in old]
        if same(new, old):
            continue
        if key in SAFE_ON_RESUME:
            changes[key] = lookup(mine, key)
        else:
            refused += _differences(key, new, old)
    if refused:
        newer = [k for k in (r.split(" ", 1)[0] for r in refused) if _predates(saved_keys, k)]
        why = (
            f" The run's {path.name} predates {', '.join(newer)} (the run goes on without "
            "it): a --config file that sets it, such as a newer bundled one, differs from it;"
            f" resume with --output {output} --resume alone."
            if newer
            else ""
        )
        raise ConfigError(
            f"--resume continues {output} with its saved {path.name}, and the command line "
            f"differs from it in: {'; '.join(refused)}. Drop those options (on resume only "
            f"{', '.join(SAFE_ON_RESUME)} may change), or start a new run in another --output."
            + why
        )
    for key, value in changes.items():
        logger.info("resuming with %s = %s (the run had %s)", key, value, lookup(saved, key))
        _assign(saved, key, value)
    return saved, changes


def _dataset_keys(raw: Any) -> list[set[str]]:
    """The option names each dataset entry of a saved config.yaml holds, as written."""
    datasets = raw.get("datasets") if isinstance(raw, dict) else None
    if not isinstance(datasets, list):
        return []
    return [set(d) if isinstance(d, dict) else set() for d in datasets]


def _predates(saved_keys: list[set[str]], key: str) -> bool:
    """Whether ``key`` (``datasets.I.NAME``) is a dataset option that entry I of the saved
    config.yaml (its :func:`_dataset_keys`) does not hold."""
    parts = key.split(".")
    if len(parts) != 3 or parts[0] != "datasets" or not parts[1].isdigit():
        return False
    i = int(parts[1])
    return i < len(saved_keys) and parts[2] not in saved_keys[i]


def current_best(best: dict[str, Any] | None, version: int) -> dict[str, Any] | None:
    """A resumed run's best validation score, or None when an older validation (another
    ``version``: other preprocessing, a query counted in its own ranking) scored it."""
    if best is None or best.get("validation") == version:
        return best
    logger.warning(
        "the run's best %s (%.2f at iteration %s) was scored by an older validation: the "
        "next validation scores best/ anew", best.get("metric"), best.get("value", float("nan")),
        best.get("step"),
    )  # fmt: skip
    return None


def check_world_size(state: dict[str, Any], world_size: int, output: Path) -> None:
    """Refuse resuming with another number of processes (it changes the images drawn)."""
    saved = state.get("world_size")
    if saved is None:
        logger.warning(
            "%s records no world size (an older version wrote it): cannot check that the run "
            "resumes with the %d process(es) it was trained with",
            output / ckpt.STATE_FILE,
            world_size,
        )
    elif saved != world_size:
        raise ckpt.RunFolderError(
            f"the run in {output} was trained with {saved} process(es) (world size) and this "
            f"resume has {world_size}: resume it with {saved} process(es), or start a new run"
        )
