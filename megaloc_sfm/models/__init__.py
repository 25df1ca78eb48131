"""Models: the registry maps a model name to its class (the extract conf's ``model`` checks it)."""

from __future__ import annotations

from .megaloc import MegaLoc

MODELS: dict[str, type] = {"megaloc": MegaLoc}

__all__ = ["MODELS", "MegaLoc"]
