"""pycolmap stages: SIFT database, matching of listed pairs, mapping, localization, extension.

Importing the package checks pycolmap's version first: the stages use pycolmap 4's API
(``FeatureExtractionOptions``, ``GlobalPipelineOptions``, ``match_image_pairs``, ...), and an
older pycolmap would otherwise fail midway with an ``AttributeError``.
"""

from __future__ import annotations

from ..errors import UserError

MIN_PYCOLMAP = (4, 0)


class PycolmapVersionError(UserError, ImportError):
    """The installed pycolmap is older than the stages need."""


def check_pycolmap_version(version: str) -> None:
    """Raise PycolmapVersionError when ``version`` (e.g. ``"3.13.0"``) is below 4.0."""
    try:
        found = tuple(int(part) for part in version.split(".")[:2])
    except ValueError:  # a development build's odd version string: let it run
        return
    if found < MIN_PYCOLMAP:
        need = ".".join(map(str, MIN_PYCOLMAP))
        raise PycolmapVersionError(
            f"megaloc_sfm's COLMAP stages need pycolmap >= {need}, found {version}; "
            "run: pip install -U pycolmap"
        )


def _check() -> None:
    import pycolmap

    check_pycolmap_version(getattr(pycolmap, "__version__", "0"))


_check()
