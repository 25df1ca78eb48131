"""``folders``: one sub-folder per place, for any data without metadata.

Layout::

    root/
      place_a/ img1.jpg img2.jpg img3.jpg img4.jpg ...
      place_b/ ...

Every folder (at any depth) that directly holds at least ``min_images``
images is a place; nested folders are separate places. Hidden files and
folders (a name starting with ``.``: ``.ipynb_checkpoints/``, ``._x.jpg``) are
no images and no places. Images of two different folders must not show the same
place.
"""

from __future__ import annotations

from collections import defaultdict
from pathlib import Path
from typing import Any

from .base import DatasetError, GroupSource, ImageRef, TrainSource, need_int, require_dir

default_conf: dict[str, Any] = {"root": None, "min_images": 4}


class FoldersSource(GroupSource):
    """Places = folders of images."""

    name = "folders"

    def __init__(self, root: str | Path, min_images: int = 4) -> None:
        from ...io.images import list_images

        self.root = require_dir(root, "folders dataset")
        per_dir: dict[str, list[ImageRef]] = defaultdict(list)
        for name in list_images(self.root):
            parent = name.rsplit("/", 1)[0] if "/" in name else ""
            if parent:
                per_dir[parent].append(ImageRef(self.root / name))
        self.places = {k: v for k, v in sorted(per_dir.items()) if len(v) >= min_images}
        if not self.places:
            raise DatasetError(
                f"no sub-folder of {self.root} holds {min_images} images or more; the folders "
                "dataset needs one folder per place (root/place_name/*.jpg)"
            )
        self.groups = list(self.places.values())


def check_conf(conf: dict[str, Any], where: str) -> None:
    """Raise DatasetError naming ``where.key`` for an unusable option (before any scan)."""
    need_int(conf, "min_images", where)


def build(conf: dict[str, Any]) -> list[TrainSource]:
    return [FoldersSource(conf["root"], conf["min_images"])]
