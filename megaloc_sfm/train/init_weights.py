"""The weights a training run starts from (``init``).

- ``megaloc`` (default): the published MegaLoc checkpoint (or one megaloc-train
  wrote), fine-tuned: ``weights``, ``$MEGALOC_WEIGHTS`` or the hub, as every command.
- ``dinov2``: the paper's starting point, a DINOv2 ViT-B/14 backbone
  (``dinov2_vitb14_pretrain.pth`` of facebookresearch/dinov2) with SALAD and
  the final linear layer freshly initialised (seeded by ``seed``). ``weights``
  is then that file; without it, it is downloaded once into torch hub's cache.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import torch

from ..models.megaloc import MegaLoc
from ..weights import WeightsError, WeightsInfo, check_state_dict, file_sha256, load_state_dict

logger = logging.getLogger(__name__)

INITS = ("megaloc", "dinov2")
DINOV2_URL = "https://dl.fbaipublicfiles.com/dinov2/dinov2_vitb14/dinov2_vitb14_pretrain.pth"
DINOV2_UNUSED = ("mask_token",)  # in DINOv2's checkpoint (masked pre-training), not in MegaLoc
DINOV2_HOW_TO = (
    f"download {DINOV2_URL} on a machine with internet and give it as weights "
    "(--weights PATH with init=dinov2)"
)


def dinov2_weights(weights: str | Path | None) -> WeightsInfo:
    """The DINOv2 ViT-B/14 checkpoint: ``weights`` if given, else torch hub's cached copy of
    :data:`DINOV2_URL` (downloaded when missing)."""
    if weights is not None and str(weights).strip():
        p = Path(weights).expanduser()
        if not p.is_file():
            raise WeightsError(f"DINOv2 weights file not found: {p}; {DINOV2_HOW_TO}")
        p = p.absolute()
        return WeightsInfo(p, "argument", str(p), sha256=file_sha256(p))
    path = Path(torch.hub.get_dir()) / "checkpoints" / Path(DINOV2_URL).name
    if not path.is_file():
        logger.info("downloading %s into %s", DINOV2_URL, path.parent)
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(path.name + ".partial")
        try:
            torch.hub.download_url_to_file(DINOV2_URL, str(tmp), progress=True)
        except Exception as err:  # URLError, HTTPError, timeouts, a full disk
            tmp.unlink(missing_ok=True)
            raise WeightsError(
                f"could not download the DINOv2 ViT-B/14 weights ({type(err).__name__}: {err}); "
                f"{DINOV2_HOW_TO}"
            ) from err
        os.replace(tmp, path)
    return WeightsInfo(path, "hub", DINOV2_URL, sha256=file_sha256(path))


def backbone_state_dict(sd: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    """DINOv2 tensor names as MegaLoc's backbone names them (``backbone.`` prefix dropped, the
    unused ``mask_token`` left out)."""
    out = {k.removeprefix("backbone."): v for k, v in sd.items()}
    return {k: v for k, v in out.items() if k not in DINOV2_UNUSED}


def load_dinov2_init(
    weights: str | Path | None, device: str | torch.device, seed: int
) -> tuple[MegaLoc, WeightsInfo]:
    """MegaLoc with a DINOv2 ViT-B/14 backbone and a fresh aggregator, in eval mode.

    The aggregator's initialisation depends on ``seed`` only, so every rank of a
    distributed run starts the same.
    Raises:
        WeightsError: no file, a failed download, or tensors that are not DINOv2 ViT-B/14's.
    """
    info = dinov2_weights(weights)
    sd = backbone_state_dict(load_state_dict(info.path))
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(seed)
        model = MegaLoc()
    expected = {k: v.shape for k, v in model.backbone.state_dict().items()}
    check_state_dict(
        sd,
        expected,
        info.path,
        what="a DINOv2 ViT-B/14 checkpoint",
        advice=f"Give {Path(DINOV2_URL).name} ({DINOV2_URL}), or init=megaloc for a MegaLoc one",
    )
    model.backbone.load_state_dict({k: v.float() for k, v in sd.items()}, strict=True)
    logger.info("DINOv2 backbone from %s; SALAD and the linear layer start anew", info.description)
    model.weights_info = info
    return model.to(device).eval(), info
