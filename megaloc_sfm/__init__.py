"""MegaLoc retrieval for 3D vision pipelines.

``from megaloc_sfm import MegaLoc`` gives the model. Each stage has a ``main``
function: ``extract``, ``merge``, ``pairs``, ``evaluate``, ``colmap.sfm``,
``colmap.localize`` and ``train.loop``.
The named configurations (``--config sfm_global``) ship in ``megaloc_sfm/configs/``;
``megaloc_sfm.config.bundled_configs()`` lists them. MIT licence (see LICENSE).
"""

from __future__ import annotations

from typing import Any

__version__ = "0.1.0"
__all__ = ["MegaLoc", "__version__", "load_megaloc"]


def __getattr__(name: str) -> Any:
    # Lazy so that `import megaloc_sfm` stays cheap and side-effect free.
    if name == "MegaLoc":
        from .models.megaloc import MegaLoc

        return MegaLoc
    if name == "load_megaloc":
        from .weights import load_megaloc

        return load_megaloc
    raise AttributeError(f"module 'megaloc_sfm' has no attribute {name!r}")


def __dir__() -> list[str]:
    # the lazy names too (tab completion in notebooks)
    return sorted(set(__all__) | {n for n in globals() if n.startswith("__")})
