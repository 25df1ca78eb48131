"""megaloc-sfm's descriptors stage: MegaLoc descriptors, keyed on settings, weights and images.

The stage is keyed on the SHA-256 of the weights a run would use (known without
loading them, see :mod:`.weights_id`); when that is unknown (no local weights and
none in the Hugging Face cache), the weights the descriptor file records stand in.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .retrieval_stages import megaloc_descriptors
from .runner import Runner
from .state import fingerprint
from .weights_id import recorded_weights, weights_identity

logger = logging.getLogger(__name__)

#: descriptor (megaloc_sfm.extract) settings that change the speed, not the descriptors
_DESC_SPEED_ONLY = ("batch_size", "num_workers", "device", "fold_every")


def _desc_settings(desc: Mapping[str, Any]) -> dict[str, Any]:
    """The descriptor settings that the stage is keyed on (``_DESC_SPEED_ONLY`` left out)."""
    extract = {k: v for k, v in (desc.get("conf") or {}).items() if k not in _DESC_SPEED_ONLY}
    return {**desc, "conf": extract}


def _desc_key(desc: Mapping[str, Any], weights_sha: str | None, img_key: list[Any]) -> str:
    """The descriptors stage's key: its settings, the weights' SHA-256 and the images."""
    return fingerprint({"d": _desc_settings(desc), "w": weights_sha or "", "img": img_key})


def _settings_before(run: Runner) -> str | None:
    """The descriptor settings key the last descriptors stage recorded (None: none ran)."""
    return run.state.data.get("descriptors", {}).get("info", {}).get("settings_key")


def needs_model(
    run: Runner,
    desc: Mapping[str, Any],
    desc_path: Path,
    images: Path,
    names: Sequence[str],
    img_key: list[Any],
    replaced: bool,
) -> bool:
    """Whether the descriptors stage, its weights unknown, would load the model.

    Not when the stage is up to date, or when the file already describes every
    image as it is now (with the same settings).
    """
    from ..extract import pending

    key = _desc_key(desc, recorded_weights(desc_path), img_key)
    if not replaced and run.state.is_done("descriptors", key, [desc_path]):
        return False
    before = _settings_before(run)
    if replaced or (before is not None and before != fingerprint({"d": _desc_settings(desc)})):
        return True
    return bool(pending(desc_path, images, names))


def stage_weights(
    run: Runner,
    desc: Mapping[str, Any],
    desc_path: Path,
    images: Path,
    names: Sequence[str],
    img_key: list[Any],
    replaced: bool,
    weights: str | Path | None,
    model: Any | None,
) -> tuple[str | None, dict[str, Any] | None]:
    """The SHA-256 of the weights the descriptors stage would use and the note to record.

    When the stage would load a model whose weights are not known here, they are found
    first (the hub download the stage would start), so that missing weights stop the run
    (WeightsError, exit status 2) before anything is written.
    """
    ident, known = weights_identity(weights, model, run.state.note("weights"))
    if (
        model is None
        and ident is None
        and needs_model(run, desc, desc_path, images, names, img_key, replaced)
    ):
        from ..weights import resolve_weights

        resolve_weights(weights)
        ident, known = weights_identity(weights, None, run.state.note("weights"))
    return ident, known


def descriptors_stage(
    run: Runner,
    desc: Mapping[str, Any],
    images: Path,
    names: Sequence[str],
    desc_path: Path,
    img_key: list[Any],
    ident: str | None,
    replaced: bool,
    *,
    weights: str | Path | None,
    model: Any | None,
    seed: Path | None = None,
) -> None:
    """MegaLoc descriptors into ``desc_path``, skipped when settings, images and weights agree.

    ``ident``: the SHA-256 of the weights this run would use (None: unknown without
    a download; then the weights the file records are taken as still current).
    ``seed``: a descriptor file (e.g. a reference model's) that a missing ``desc_path``
    starts as a copy of, when it records the same weights, so that only the images it
    lacks are described.
    """
    recorded = "" if replaced else recorded_weights(desc_path)
    settings_key = fingerprint({"d": _desc_settings(desc)})
    before = _settings_before(run)
    other_weights = bool(ident and recorded and ident != recorded)
    if other_weights:
        logger.info(
            "%s holds descriptors of other weights (sha256 %s..., now %s...): they are redone",
            desc_path.name,
            recorded[:12],
            str(ident)[:12],
        )

    def key(w: str | None) -> str:
        return _desc_key(desc, w, img_key)

    def make_descriptors() -> dict[str, Any]:
        # same settings and weights: complete the file (new or changed images, or those an
        # interrupted run did not reach); otherwise, or a foreign file replaced: start anew
        fresh = replaced or other_weights or (before is not None and before != settings_key)
        if seed is not None and not fresh and not desc_path.exists():
            _seed_from(seed, desc_path, ident)
        info = megaloc_descriptors(
            desc, images, names, desc_path, weights=weights, model=model, overwrite=fresh, own=True
        )
        return {**info, "settings_key": settings_key}

    run.stage(
        "descriptors",
        key(ident or recorded),
        [desc_path],
        make_descriptors,
        final_key=lambda: key(recorded_weights(desc_path) or ident),
    )


def _seed_from(seed: Path, desc_path: Path, ident: str | None) -> None:
    """``desc_path`` as a copy of ``seed`` (written under a temporary name, then renamed),
    when ``seed`` is a descriptor file of the weights ``ident`` (any, when unknown)."""
    import shutil

    if not seed.is_file():
        return
    theirs = recorded_weights(seed)
    if ident and theirs != ident:
        logger.info(
            "%s was made with other weights (sha256 %s..., now %s...): describing every image",
            seed,
            (theirs or "unknown")[:12],
            ident[:12],
        )
        return
    tmp = desc_path.with_name(desc_path.name + ".copying")
    try:
        shutil.copyfile(seed, tmp)
        tmp.replace(desc_path)
    finally:
        tmp.unlink(missing_ok=True)
    logger.info("%s: starting from the descriptors of %s", desc_path.name, seed)
