"""Periodic validation: recall@K on a place-recognition set in the ``megaloc-eval`` format.

A set is a database folder, a query folder and a ground-truth file whose
lines read ``query_name positive_db_name ...`` (``#`` comments), like
``data/corridor`` (``query/``, ``ref/``, ``ground_truth.txt``). Images are read and
preprocessed as ``megaloc-eval --conf megaloc-<val.image_size>`` reads them (the
extraction preset's preprocessing, in float32), so that the recall reported here is
the one megaloc-eval reports on ``val.root``.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from ..config import ConfigError
from ..errors import UserError
from ..evaluate import same_files
from ..recall import first_positive_rank, recall_from_ranks
from ..retrieval import topk

RECALL_NS = (1, 5, 10)  # the recalls computed; val.metric picks one of them
#: how recall is computed here; 2: as megaloc-eval (its preprocessing, fp32, a query's own
#: file left out). A run's best score of another version is not compared with new ones.
VALIDATION_VERSION = 2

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


def eval_preprocessing(size: int) -> dict[str, Any]:
    """The preprocessing of the extraction preset ``megaloc-<size>``, the one megaloc-eval
    uses with ``--conf megaloc-<size>`` (``megaloc``: 322)."""
    from ..extract_conf import get_conf

    return get_conf(f"megaloc-{int(size)}")["preprocessing"]


def model_input(paths: Sequence[Path], size: int) -> torch.Tensor:
    """The network input ``[N, 3, H, W]`` (normalised float32) of ``paths``, as megaloc-eval
    builds it: :func:`megaloc_sfm.io.images.read_image` then
    :func:`megaloc_sfm.extract_conf.preprocess` with :func:`eval_preprocessing`."""
    from ..extract_conf import preprocess
    from ..io.images import read_image

    prep = eval_preprocessing(size)
    orient = bool(prep["exif_orientation"])
    return torch.stack([preprocess(read_image(p, exif_orientation=orient), prep) for p in paths])


@torch.no_grad()
def describe(
    model: torch.nn.Module, paths: Sequence[Path], size: int, batch: int, device: torch.device
) -> torch.Tensor:
    """Descriptors ``[N, 8448]`` of images preprocessed by :func:`model_input` (float32, on
    ``device``; no autocast, as megaloc-eval's default fp32 precision)."""
    out = []
    for i in range(0, len(paths), batch):
        out.append(model(model_input(paths[i : i + batch], size).to(device)).float())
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
        positives, _ = read_ground_truth_file(
            root / conf["ground_truth"], self.queries, self.database
        )
        # a query that is also a database image (one folder as both, a link) is left out of
        # its own ranking and positives, as megaloc-eval does
        self.own = same_files(self.query_dir, self.queries, self.db_dir, self.database)
        self.positives = [p[p != o] for p, o in zip(positives, self.own, strict=True)]
        self.conf = conf
        if not any(len(p) for p in self.positives):
            raise UserError(
                f"validation set {root}: no query has a positive in {conf['ground_truth']}"
            )
        # R@N with N >= the database size counts every query (100% whatever the model), as
        # megaloc-eval leaves them out; the metric that picks the best weights must be kept
        num_db = len(self.database) - (1 if (self.own >= 0).any() else 0)
        self.ns = [n for n in RECALL_NS if n < num_db]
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
        # megaloc-eval's top-k: ties by lower index, a query's own file excluded
        _, top = topk(q, d, k, exclude=torch.from_numpy(self.own), device=device)
        ranked = top.numpy()
        first = first_positive_rank(ranked, self.positives)  # -1 for queries without positive
        if self.conf["without_positive"] == "skip":
            first = first[[i for i, p in enumerate(self.positives) if len(p)]]
        recall = recall_from_ranks(first, self.ns)
        return {f"R@{n}": value for n, value in recall.items()}
