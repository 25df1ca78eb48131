"""Settings of the pairs stage: the default conf, named presets and their checks.

Presets carry their output name (hloc's ``confs``); :func:`get_conf` merges a dict
strictly onto :data:`default_conf` and checks every value, so a typo or a value of
the wrong type is a one-line ConfigError naming ``conf.KEY``.
"""

from __future__ import annotations

import copy
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .config import ConfigError, merge_conf
from .devices import check_device_name
from .errors import UserError

default_conf: dict[str, Any] = {
    "output": "pairs-megaloc",
    "num": 20,
    "min_score": None,
    "unique": None,  # None: when queries and database are the same set
    "sequential": 0,
    "index": "torch",  # torch | faiss
    "faiss_factory": "Flat",  # faiss.index_factory string, e.g. "IVF1024,Flat", "IVF1024,PQ64"
    "nprobe": 32,
    "precision": "fp32",  # fp32 | bf16 (torch index)
    "memory_budget_mb": 512,
    "device": "auto",
}
confs: dict[str, dict[str, Any]] = {
    "megaloc-top20": merge_conf(default_conf, {"num": 20}),
    "megaloc-top50": merge_conf(default_conf, {"num": 50}),
    "megaloc-top10-seq5": merge_conf(default_conf, {"num": 10, "sequential": 5}),
}


class PairsError(UserError, ValueError):
    """A query/database selection or setting that cannot give pairs."""


def get_conf(conf: str | Mapping[str, Any] | None = None) -> dict[str, Any]:
    """A preset by name, or a dict merged strictly onto ``default_conf``."""
    if conf is None:
        return copy.deepcopy(default_conf)
    if isinstance(conf, str):
        if conf not in confs:
            hint = ""
            if Path(conf).suffix.lower() in (".h5", ".hdf5", ".txt") or os.sep in conf:
                hint = (
                    " (it looks like a file: the conf comes first, then the descriptors, as in "
                    "pairs.main(None, 'global-feats-megaloc.h5', 'pairs.txt', num=20))"
                )
            raise ConfigError(f"unknown pairs preset '{conf}'{hint}; known: {', '.join(confs)}")
        return copy.deepcopy(confs[conf])
    out = merge_conf(default_conf, conf)
    if out["index"] not in ("torch", "faiss"):
        raise ConfigError(f"conf.index must be 'torch' or 'faiss', not {out['index']!r}")
    if out["precision"] not in ("fp32", "bf16"):
        raise ConfigError(f"conf.precision must be 'fp32' or 'bf16', not {out['precision']!r}")
    if out["index"] == "faiss" and out["precision"] != "fp32":
        raise ConfigError(
            f"conf.precision {out['precision']} is the torch index's: conf.index faiss computes "
            "in float32; leave conf.precision at fp32 or use conf.index torch"
        )
    check_device_name(out["device"])
    for key, low in (("num", 0), ("sequential", 0), ("nprobe", 1)):
        out[key] = _integer(out[key], key, low)
    out["memory_budget_mb"] = _number(out["memory_budget_mb"], "memory_budget_mb", positive=True)
    if out["min_score"] is not None:
        out["min_score"] = _number(out["min_score"], "min_score")
    if out["unique"] not in (None, True, False):
        raise ConfigError(f"conf.unique must be true, false or null, not {out['unique']!r}")
    if int(out["num"]) == 0 and int(out["sequential"]) == 0:
        raise ConfigError("nothing to do: conf.num and conf.sequential are both 0")
    return out


def _integer(value: Any, key: str, low: int) -> int:
    """``value`` as an int >= ``low`` (``2.0`` is 2; ``2.5``, ``"abc"`` are refused)."""
    try:
        number = float(value)
        ok = not isinstance(value, bool) and number.is_integer() and number >= low
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise ConfigError(f"conf.{key} must be an integer >= {low}, not {value!r}")
    return int(number)


def _number(value: Any, key: str, positive: bool = False) -> float:
    """``value`` as a finite float (> 0 with ``positive``)."""
    try:
        number = float(value)
        ok = not isinstance(value, bool) and np.isfinite(number) and (number > 0 or not positive)
    except (TypeError, ValueError):
        ok = False
    if not ok:
        kind = "a finite number > 0" if positive else "a finite number"
        raise ConfigError(f"conf.{key} must be {kind}, not {value!r}")
    return number


def output_name(conf: Mapping[str, Any]) -> str:
    """The pairs file name, e.g. ``pairs-megaloc-top20.txt`` (``-seq5`` with sequential)."""
    name = f"{conf['output']}-top{int(conf['num'])}"
    if int(conf["sequential"]):
        name += f"-seq{int(conf['sequential'])}"
    return name + ".txt"
