"""Which MegaLoc weights a run would use, as a SHA-256, known without loading or downloading them.

The order is :func:`megaloc_sfm.weights.resolve_weights`'s: ``--weights``, then
``$MEGALOC_WEIGHTS``, then the Hugging Face cache. A local file is hashed once:
the hash is kept with the file's resolved path, size and mtime (``known``), and
reused while they are unchanged. A file in the Hugging Face cache is named by its
SHA-256 there (a git-lfs blob), so it is not read at all. With no weights given
and none in the cache the identity is unknown (None): no download is started
just to learn it.
"""

from __future__ import annotations

import logging
import os
import re
from collections.abc import Mapping
from pathlib import Path
from typing import Any

logger = logging.getLogger(__name__)

_SHA256 = re.compile(r"[0-9a-f]{64}")


def _local_file(weights: str | Path | None) -> Path | None:
    """The local weights file named by ``weights`` or ``$MEGALOC_WEIGHTS`` (None: neither).

    A named file that is missing raises resolve_weights' WeightsError (exit status 2).
    """
    from ..weights import ENV_VAR, resolve_weights

    named = weights or os.environ.get(ENV_VAR)
    if not named:
        return None
    path = Path(named).expanduser()
    if not path.is_file():
        resolve_weights(weights)  # raises the error that says where it looked and what to do
    return path.resolve()


def _hub_file() -> Path | None:
    """The cached hub checkpoint, looked up locally only (no network)."""
    try:
        from huggingface_hub import try_to_load_from_cache

        from ..weights import HUB_FILE, HUB_REPO

        cached = try_to_load_from_cache(HUB_REPO, HUB_FILE)
    except Exception as err:  # an unusable cache is the same as none here
        logger.debug("no Hugging Face cache lookup: %s", err)
        return None
    return Path(cached) if isinstance(cached, str) else None


def _hashed(path: Path, known: Mapping[str, Any]) -> dict[str, Any]:
    """``{"path", "size", "mtime_ns", "sha256"}`` of ``path``, reusing ``known`` if unchanged."""
    from ..weights import file_sha256

    st = path.stat()
    entry: dict[str, Any] = {"path": str(path), "size": st.st_size, "mtime_ns": st.st_mtime_ns}
    if all(known.get(k) == v for k, v in entry.items()) and known.get("sha256"):
        return {**entry, "sha256": known["sha256"]}
    blob = path.resolve().name
    if _SHA256.fullmatch(blob):  # a Hugging Face cache blob is named by its SHA-256
        return {**entry, "sha256": blob}
    return {**entry, "sha256": file_sha256(path)}


def weights_identity(
    weights: str | Path | None, model: Any | None = None, known: Mapping[str, Any] | None = None
) -> tuple[str | None, dict[str, Any] | None]:
    """``(sha256 or None, entry to remember as the next run's known)``.

    ``model``: an already loaded MegaLoc; its ``weights_info`` says what it holds.
    """
    if model is not None:
        info = getattr(model, "weights_info", None)
        if info is None:
            return None, None
        if info.sha256:
            return str(info.sha256), None
        entry = _hashed(Path(info.path), known or {})
        return entry["sha256"], entry
    path = _local_file(weights) or _hub_file()
    if path is None:
        return None, None
    entry = _hashed(path, known or {})
    return entry["sha256"], entry


def recorded_weights(descriptors: Path) -> str:
    """The ``weights_sha256`` a descriptor file records ("" when none, or no readable file)."""
    if not Path(descriptors).is_file():
        return ""
    from ..io.h5 import DescriptorFileError, read_attrs

    try:
        return str(read_attrs(descriptors).get("weights_sha256") or "")
    except (DescriptorFileError, OSError):
        return ""
