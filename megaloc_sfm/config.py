"""Strict configuration merging, shared by every stage.

Stages describe their settings as a nested ``default_conf`` dict. User values
are merged on top with :func:`merge_conf`, which refuses keys that the defaults
do not have, so a misspelled option fails loudly instead of being ignored.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import yaml

from .errors import UserError


class ConfigError(UserError, ValueError):
    """A configuration value or key that the stage does not accept."""


def merge_conf(
    default: Mapping[str, Any], override: Mapping[str, Any] | None, where: str = "conf"
) -> dict[str, Any]:
    """Return ``default`` updated recursively with ``override``.

    Raises ConfigError naming the full key path of any key not in ``default``.
    A default of ``None`` or an empty dict accepts any value (open slot).
    """
    out = copy.deepcopy(dict(default))
    for key, value in (override or {}).items():
        path = f"{where}.{key}"
        if key not in out:
            known = ", ".join(sorted(map(str, out))) or "(none)"
            raise ConfigError(f"unknown option '{path}'; known options here: {known}")
        base = out[key]
        if isinstance(base, Mapping) and base and isinstance(value, Mapping):
            out[key] = merge_conf(base, value, path)
        else:
            out[key] = copy.deepcopy(value)
    return out


def deep_update(base: Mapping[str, Any], top: Mapping[str, Any]) -> dict[str, Any]:
    """``top`` over ``base``, nested mappings merged key by key (not strict: new keys kept)."""
    out = dict(base)
    for key, value in top.items():
        if isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = deep_update(out[key], value)
        else:
            out[key] = value
    return out


def parse_dotlist(items: list[str]) -> dict[str, Any]:
    """Turn ``["a.b=1", "c=x"]`` into ``{"a": {"b": 1}, "c": "x"}`` (values parsed as YAML)."""
    out: dict[str, Any] = {}
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like key=value (e.g. train.lr=1e-5)")
        key, raw = item.split("=", 1)
        node = out
        parts = key.strip().split(".")
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = yaml.safe_load(raw)
    return out


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping, with an error that names the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text()) or {}
    except yaml.YAMLError as err:
        raise ConfigError(f"config file {path} is not valid YAML: {err}") from err
    if not isinstance(data, dict):
        raise ConfigError(f"config file {path} must hold a mapping at the top level")
    return data


def save_yaml(conf: Mapping[str, Any], path: str | Path) -> Path:
    """Write ``conf`` as YAML (atomically) and return the path."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(yaml.safe_dump(_plain(conf), sort_keys=False))
    tmp.replace(path)
    return path


def _plain(value: Any) -> Any:
    if isinstance(value, Mapping):
        return {str(k): _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Path):
        return str(value)
    return value
