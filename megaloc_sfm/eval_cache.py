"""The descriptor cache of megaloc-eval: one HDF5 file per image folder and settings.

A file is named after the image folder, the extraction preset, a hash of the
folder, the weights and every setting that changes descriptors (preprocessing,
model, precision, storage dtype: :func:`descriptor_settings`); settings that only
change the speed (:data:`SPEED_ONLY`) share it. A file whose recorded settings
disagree anyway (written by other code) is described anew.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .config import ConfigError, merge_conf

logger = logging.getLogger(__name__)


def weights_record(weights: str | Path | None, model: Any = None) -> dict[str, str]:
    """``{"weights": where from, "weights_sha256": ...}`` of an evaluation, without loading.

    The SHA-256 (of ``weights`` or ``$MEGALOC_WEIGHTS``, of the Hugging Face cache's
    file, or the one a loaded ``model`` records) also keys the descriptor cache, so
    the same weights reached another way reuse it. Empty when unknown.
    """
    from .colmap.weights_id import weights_identity

    info = getattr(model, "weights_info", None)
    if model is not None and info is None:
        return {"weights": "(loaded model)", "weights_sha256": ""}
    sha, _ = weights_identity(weights, model)
    if info is not None:
        where = str(info.description)
    elif weights or os.environ.get("MEGALOC_WEIGHTS"):
        where = str(Path(str(weights or os.environ["MEGALOC_WEIGHTS"])).expanduser().absolute())
    else:
        where = "hf://gberton/MegaLoc/model.safetensors (Hugging Face cache)"
    return {"weights": where, "weights_sha256": sha or ""}


def _weights_key(record: dict[str, str], model: Any) -> str:
    if record["weights_sha256"]:
        return "sha256:" + record["weights_sha256"]
    if model is not None:
        return f"model-object:{id(model)}"  # unidentified weights: never reused by another process
    return "default:" + record["weights"]


#: extract settings that change only how fast descriptors come, never their values
SPEED_ONLY = ("output", "device", "num_workers", "batch_size", "fold_every")


def extract_conf(conf: Mapping[str, Any]) -> dict[str, Any]:
    """The extraction conf of an evaluation: the preset with ``extract_overrides``, checked."""
    from . import extract

    overrides = conf.get("extract_overrides") or {}
    if not isinstance(overrides, Mapping):
        raise ConfigError(
            f"extract_overrides must be a mapping of extract settings, not {overrides!r}"
        )
    merged = merge_conf(extract.get_conf(str(conf["extract"])), overrides, "extract_overrides")
    try:
        return extract.get_conf(merged)
    except ConfigError as err:  # its messages name the key alone
        raise ConfigError(f"extract_overrides: {err}") from None


def descriptor_settings(ext_conf: Mapping[str, Any]) -> dict[str, Any]:
    """The settings of ``ext_conf`` that change descriptors (all but :data:`SPEED_ONLY`),
    the preprocessing as descriptor files record it (``extract_presets.recorded``: the
    caches of earlier versions keep their names)."""
    from .extract_presets import recorded

    out = {k: v for k, v in ext_conf.items() if k not in SPEED_ONLY}
    if isinstance(out.get("preprocessing"), Mapping):
        out["preprocessing"] = recorded(dict(out["preprocessing"]))
    return out


def cache_path(
    cache_dir: Path,
    image_dir: Path,
    preset: str,
    weights_key: str,
    settings: Mapping[str, Any] | None = None,
) -> Path:
    """``cache_dir/<folder>-<preset>-<hash>.h5``; the hash covers the folder, the weights and
    the :func:`descriptor_settings` (so other preprocessing never reuses a file)."""
    described = json.dumps(dict(settings or {}), sort_keys=True)
    key = f"{Path(image_dir).resolve()}|{preset}|{weights_key}|{described}"
    digest = hashlib.sha1(key.encode()).hexdigest()[:10]
    stem = "".join(c if c.isalnum() or c in "-_" else "_" for c in Path(image_dir).resolve().name)
    return cache_dir / f"{stem or 'images'}-{preset}-{digest}.h5"


#: file attributes the extractor records that must match for a cached file to be reused
_CACHED_KEYS = ("model", "preprocessing", "precision", "dtype")


def _stale(h5: Path, ext_conf: Mapping[str, Any]) -> list[str]:
    """The recorded settings of ``h5`` that differ from ``ext_conf`` (none for a new file)."""
    from .extract_env import file_attrs
    from .io.h5 import DescriptorFileError, read_attrs

    if not h5.is_file():
        return []
    try:
        have = read_attrs(h5)
    except DescriptorFileError:
        return ["unreadable"]
    want = file_attrs(ext_conf, None)
    return [k for k in _CACHED_KEYS if k in have and str(have[k]) != str(want[k])]


def describe(
    conf: Mapping[str, Any],
    sets: Sequence[tuple[Path, list[str]]],
    cache_dir: Path,
    *,
    weights: str | Path | None = None,
    model: Any = None,
    record: Mapping[str, str] | None = None,
) -> list[tuple[list[str], np.ndarray]]:
    """Descriptors of each ``(image_dir, names)`` set, extracted once into ``cache_dir``.

    Images whose extraction fails are dropped with a warning. The model is
    loaded only when some descriptor is missing from the cache, or an image
    changed since it was cached (size or modification time); a cached file that
    records other settings than ``conf`` asks for is described anew. ``record``: the
    :func:`weights_record` of ``weights``/``model`` when the caller has it.

    Returns:
        per set ``(names_kept, float32 [N, D])``.
    """
    from . import extract
    from .extract_io import journal_dir
    from .io.h5 import read_descriptors

    preset = str(conf["extract"])
    ext_conf = extract_conf(conf)
    settings = descriptor_settings(ext_conf)
    cache_dir.mkdir(parents=True, exist_ok=True)
    weights_info = getattr(model, "weights_info", None)
    weights_key = _weights_key(dict(record or weights_record(weights, model)), model)
    out = []
    for image_dir, names in sets:
        h5 = cache_path(cache_dir, image_dir, preset, weights_key, settings)
        stale = _stale(h5, ext_conf)
        if stale:  # written by other code under this name: described anew
            logger.warning("%s records other %s: extracting it anew", h5, ", ".join(stale))
        missing = list(names) if stale else extract.pending(h5, image_dir, names)
        failed: dict[str, str] = {}
        if missing:
            if model is None:
                from .weights import load_megaloc

                device = extract.pick_device(ext_conf["device"])
                model, weights_info = load_megaloc(weights, device=device)
            # an interrupted run's journal: its descriptors are kept, so fewer may be left
            upto = "up to " if journal_dir(h5).exists() else ""
            logger.info(
                "extracting %s%d descriptors of %s into %s", upto, len(missing), image_dir, h5
            )
            report = extract.run(
                ext_conf,
                image_dir,
                h5,
                image_list=list(names),
                model=model,
                weights_info=weights_info,
                shard=(0, 1),
                overwrite=bool(stale),
            )
            failed = dict(report.failed)
        else:
            logger.info("reusing the %d cached descriptors of %s (%s)", len(names), image_dir, h5)
        for name, why in failed.items():
            logger.warning("left out %s: %s", name, why)
        kept = [n for n in names if n not in failed]
        out.append(read_descriptors(h5, kept))
    return out
