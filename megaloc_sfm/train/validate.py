"""Periodic validation: recall@K on a place-recognition set in the ``megaloc-eval`` format.

A set is a database folder, a query folder and a ground-truth file whose
lines read ``query_name positive_db_name ...`` (``#`` comments), like
``data/corridor`` (``query/``, ``ref/``, ``ground_truth.txt``).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ..config import ConfigError
from ..errors import UserError
from ..recall import first_positive_rank, recall_from_ranks
from .augment import resize_square

RECALL_NS = (1, 5, 10)  # the recalls computed; val.metric picks one of them

default_conf: dict[str, Any] = {
    "root": None,  # folder holding the three below; None disables validation
    "queries": "query",
    "database": "ref",
    "ground_truth": "ground_truth.txt",
    "image_size": 322,
    "batch_size": 16,
    "every": 1000,  # iterations between validations (and at the end)
    "metric": "R@1",  # the recall that picks the best checkpoint
    # queries without a positive: "miss" counts them as misses, as megaloc-eval does by
    # default (and the evaluation behind the paper's tables); "skip" leaves them out
    "without_positive": "miss",
}


@torch.no_grad()
def describe(
    model: torch.nn.Module, paths: Sequence[Path], size: int, batch: int, device: torch.device
) -> torch.Tensor:
    """Descriptors ``[N, 8448]`` of images resized to ``size x size`` (float32, on ``device``)."""
    from ..io.images import read_image
    from ..models.megaloc import IMAGENET_MEAN, IMAGENET_STD

    mean = torch.tensor(IMAGENET_MEAN, device=device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGENET_STD, device=device).view(1, 3, 1, 1)
    out = []
    for i in range(0, len(paths), batch):
        arr = np.stack([resize_square(read_image(p), size) for p in paths[i : i + batch]])
        x = torch.from_numpy(arr).to(device).permute(0, 3, 1, 2).float() / 255.0
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=device.type == "cuda"):
            d = model((x - mean) / std)
        out.append(d.float())
    return torch.cat(out)


class ValidationSet:
    """Query and database images of a validation set, with each query's positives."""

    def __init__(self, conf: dict[str, Any]) -> None:
        from ..ground_truth import read_ground_truth_file
        from ..io.images import list_images

        root = Path(conf["root"])
        self.query_dir, self.db_dir = root / conf["queries"], root / conf["database"]
        for d in (self.query_dir, self.db_dir):
            if not d.is_dir():
                raise UserError(
                    f"validation folder not found: {d} (see val.queries / val.database)"
                )
        self.queries, self.database = list_images(self.query_dir), list_images(self.db_dir)
        self.positives, _ = read_ground_truth_file(
            root / conf["ground_truth"], self.queries, self.database
        )
        self.conf = conf
        if not any(len(p) for p in self.positives):
            raise UserError(
                f"validation set {root}: no query has a positive in {conf['ground_truth']}"
            )
        # R@N with N >= the database size counts every query (100% whatever the model), as
        # megaloc-eval leaves them out; the metric that picks the best weights must be kept
        self.ns = [n for n in RECALL_NS if n < len(self.database)]
        metric = conf["metric"]
        if metric not in {f"R@{n}" for n in self.ns}:
            kept = ", ".join(f"R@{n}" for n in self.ns) or "none"
            raise ConfigError(
                f"val.metric {metric} cannot pick the best weights: the validation database "
                f"{self.db_dir} has {len(self.database)} image(s), and R@N needs more than N "
                f"(it is 100% whatever the model otherwise); use one of: {kept}, or a larger "
                "database"
            )

    def evaluate(self, model: torch.nn.Module, device: torch.device) -> dict[str, float]:
        """Recall@N of ``model`` for the N of :data:`RECALL_NS` smaller than the database
        (evaluated in eval mode, restored afterwards)."""
        was_training = model.training
        model.eval()
        size, batch = self.conf["image_size"], self.conf["batch_size"]
        q = describe(model, [self.query_dir / n for n in self.queries], size, batch, device)
        d = describe(model, [self.db_dir / n for n in self.database], size, batch, device)
        model.train(was_training)
        k = max(self.ns)
        ranked = torch.topk(q @ d.T, k, dim=1).indices.cpu().numpy()
        first = first_positive_rank(ranked, self.positives)  # -1 for queries without positive
        if self.conf["without_positive"] == "skip":
            first = first[[i for i, p in enumerate(self.positives) if len(p)]]
        recall = recall_from_ranks(first, self.ns)
        return {f"R@{n}": value for n, value in recall.items()}
