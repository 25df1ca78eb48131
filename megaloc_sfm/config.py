"""Strict configuration merging, shared by every stage.

Stages describe their settings as a nested ``default_conf`` dict. User values
are merged on top with :func:`merge_conf`, which refuses keys that the defaults
do not have, so a misspelled option fails loudly instead of being ignored.

Named configurations ship inside the package (``megaloc_sfm/configs/*.yaml``, the
repository's ``configs/`` links there): :func:`config_path` turns ``--config sfm_global``
(or ``sfm_global.yaml``) into the bundled file when no such file exists in the
working directory; a path that exists always wins.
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
    """Turn ``["a.b=1", "c=x"]`` into ``{"a": {"b": 1}, "c": "x"}`` (values parsed as YAML).

    Raises ConfigError naming the override for a value that is not YAML, an empty key, and
    a key given both a value and keys inside it (``num=2 num.x=1``). A key given twice
    keeps the last value.
    """
    out: dict[str, Any] = {}
    valued: dict[tuple[str, ...], str] = {}  # key path -> the override that gave it a value
    grouped: dict[tuple[str, ...], str] = {}  # key path -> an override that set a key inside
    for item in items:
        if "=" not in item:
            raise ConfigError(f"override '{item}' must look like key=value (e.g. train.lr=1e-5)")
        key, raw = item.split("=", 1)
        parts = tuple(key.strip().split("."))
        if not all(parts):
            raise ConfigError(
                f"override '{item}' has an empty key name (before '=' or between dots); "
                "give key=value (e.g. train.lr=1e-5)"
            )
        value = _override_value(item, raw)
        for i in range(1, len(parts)):
            if parts[:i] in valued:
                raise _both(valued[parts[:i]], item, parts[:i])
            grouped.setdefault(parts[:i], item)
        if parts in grouped:
            raise _both(item, grouped[parts], parts)
        valued[parts] = item
        node = out
        for part in parts[:-1]:
            node = node.setdefault(part, {})
        node[parts[-1]] = value
    return out


def _override_value(item: str, raw: str) -> Any:
    """The YAML value of the override ``item``; ConfigError naming it when it is not YAML."""
    try:
        return yaml.safe_load(raw)
    except yaml.YAMLError as err:
        raise ConfigError(
            f"override '{item}': the value is not valid YAML ({yaml_problem(err)}); close the "
            "bracket or quote, or quote the whole value (e.g. 'key=\"[text\"')"
        ) from None


def _both(value_item: str, group_item: str, parts: tuple[str, ...]) -> ConfigError:
    key = ".".join(parts)
    return ConfigError(
        f"override '{group_item}' sets an option inside '{key}', but '{value_item}' gives "
        f"'{key}' a value; '{key}' is either a value or a group of options: keep one of them"
    )


def yaml_problem(err: yaml.YAMLError) -> str:
    """A YAML error on one line: the problem and where it is (``at line 2, column 1``)."""
    mark = getattr(err, "problem_mark", None)
    problem = getattr(err, "problem", None)
    if problem is None or mark is None:
        return " ".join(str(err).split())
    text = f"at line {mark.line + 1}, column {mark.column + 1}: {problem}"
    context, start = getattr(err, "context", None), getattr(err, "context_mark", None)
    if context and start is not None and start.line != mark.line:
        text += f" ({context} started at line {start.line + 1})"
    elif context:
        text += f" ({context})"
    return text


BUNDLED_DIR = Path(__file__).with_name("configs")  # shipped as package data


def bundled_configs() -> list[str]:
    """The names of the bundled configurations (``sfm``, ``sfm_global``, ``train``, ...)."""
    return sorted(p.stem for p in BUNDLED_DIR.glob("*.yaml"))


def config_path(name: str | Path) -> Path:
    """The YAML file that ``--config name`` means.

    An existing file wins; otherwise a bare name (``sfm_global`` or ``sfm_global.yaml``,
    no folder) is looked up among the bundled configurations. Raises ConfigError,
    listing the bundled names, when neither exists.
    """
    path = Path(name)
    if path.is_file():
        return path
    if path.parent == Path(".") and path.suffix in ("", ".yaml", ".yml"):
        bundled_path = BUNDLED_DIR / f"{path.stem}.yaml"
        if bundled_path.is_file():
            return bundled_path
    bundled = bundled_configs()
    hint = f" (--config {path.stem} is the bundled one)" if path.stem in bundled else ""
    names = ", ".join(bundled) or "(none installed)"
    raise ConfigError(
        f"config file not found: {path}{hint}; bundled configs (--config NAME): {names}"
    )


def load_config(name: str | Path) -> dict[str, Any]:
    """:func:`load_yaml` of :func:`config_path` ``(name)``: a file, or a bundled name."""
    return load_yaml(config_path(name))


def load_yaml(path: str | Path) -> dict[str, Any]:
    """Read a YAML mapping, with an error that names the file."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"config file not found: {path}")
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8")) or {}
    except UnicodeDecodeError:
        raise ConfigError(
            f"config file {path} is not a UTF-8 text file; give a YAML file (saved as UTF-8)"
        ) from None
    except yaml.YAMLError as err:
        raise ConfigError(
            f"config file {path} is not valid YAML {yaml_problem(err)}; fix the file"
        ) from None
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
