"""The training stage: the paper's memory-efficient multi-dataset loop.

Each iteration draws one sub-batch per source (``places`` x ``per_place``
images), computes the multi-similarity loss of each sub-batch and calls
``backward`` on it right away, so its activations are freed before the next
sub-batch; the gradients accumulate, and one optimizer step follows. The
gradient equals that of the summed loss ``L = L_1 + ... + L_n``.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from .. import devices
from ..config import merge_conf, save_yaml
from . import checkpoint as ckpt
from . import distributed as dist
from .losses import MultiSimilarity, make_labels
from .validate import default_conf as val_default

logger = logging.getLogger(__name__)

default_conf: dict[str, Any] = {
    "seed": 0,
    "device": "auto",  # auto | cpu | cuda
    "weights": None,  # starting checkpoint; None: $MEGALOC_WEIGHTS or the hub
    "datasets": [],  # list of {type: ..., root: ..., <options>}
    "train": {
        "iterations": 40000,
        "places_per_batch": 32,
        "images_per_place": 4,
        "image_size": 224,
        "trainable_blocks": 4,
        "lr": 1e-5,
        "weight_decay": 1e-4,
        "warmup": 500,
        "schedule": "cosine",  # cosine | linear | constant (after warm-up)
        "min_lr_ratio": 0.1,
        "grad_clip": None,  # max global gradient norm, None: no clipping
        "precision": "bf16",  # bf16 autocast on GPU; fp32 on CPU always
        "num_workers": None,  # None: one per available CPU, at most 4
        "log_every": 10,
        "save_every": 1000,
    },
    "loss": {"alpha": 1.0, "beta": 50.0, "base": 0.0, "epsilon": 0.1},
    "augment": {"enabled": True, "ops": 3, "magnitude": 9.0},
    "val": dict(val_default),
}


def lr_factor(step: int, conf: dict[str, Any]) -> float:
    """Learning-rate multiplier at ``step``: linear warm-up, then the decay schedule."""
    warm, total = conf["warmup"], max(conf["iterations"], 1)
    if warm and step < warm:
        return (step + 1) / warm
    if conf["schedule"] == "constant":
        return 1.0
    progress = min(1.0, (step - warm) / max(total - warm, 1))
    low = conf["min_lr_ratio"]
    if conf["schedule"] == "linear":
        return 1.0 - (1.0 - low) * progress
    if conf["schedule"] == "cosine":
        return low + (1.0 - low) * 0.5 * (1.0 + math.cos(math.pi * progress))
    raise ckpt.RunFolderError(
        f"train.schedule must be cosine, linear or constant: {conf['schedule']}"
    )


def accumulate_step(
    forward: Callable[[torch.Tensor], torch.Tensor],
    batches: Sequence[tuple[torch.Tensor, torch.Tensor]],
    loss_fn: MultiSimilarity,
) -> list[tuple[float, float]]:
    """Backward on each sub-batch in turn, accumulating gradients (no optimizer step).

    ``batches``: ``(images [B, 3, H, W], labels [B])`` per sub-batch.
    Returns ``(loss, mined_fraction)`` per sub-batch.
    """
    stats = []
    for images, labels in batches:
        out = loss_fn(forward(images), labels)
        out.loss.backward()
        stats.append((float(out.loss.detach()), out.mined_fraction))
    return stats


def coerce_numbers(conf: Any, default: Any, where: str = "conf") -> Any:
    """Turn strings such as ``"1e-4"`` (YAML reads them as text) into floats where the default is
    a number; raise ConfigError when that fails."""
    from ..config import ConfigError

    if isinstance(conf, dict) and isinstance(default, dict):
        return {k: coerce_numbers(v, default.get(k), f"{where}.{k}") for k, v in conf.items()}
    if isinstance(default, float) and isinstance(conf, str | int) and not isinstance(conf, bool):
        try:
            return float(conf)
        except ValueError as err:
            raise ConfigError(f"{where} must be a number, got {conf!r}") from err
    if isinstance(default, int) and not isinstance(default, bool) and isinstance(conf, str):
        try:
            return int(conf)
        except ValueError as err:
            raise ConfigError(f"{where} must be an integer, got {conf!r}") from err
    return conf


def check_batch_shape(tc: dict[str, Any]) -> None:
    """Refuse sub-batch shapes that leave the multi-similarity loss nothing to learn from:
    fewer than 2 places has no negatives, fewer than 2 images per place no positives."""
    from ..config import ConfigError

    for key, option, what in (
        ("places_per_batch", "--places-per-batch", "the negatives come from the other places"),
        ("images_per_place", None, "the positives come from the other images of a place"),
    ):
        value = tc[key]
        if isinstance(value, bool) or not isinstance(value, int) or value < 2:
            named = f"{option} / train.{key}" if option else f"train.{key}"
            raise ConfigError(
                f"{named} must be an integer of at least 2, got {value!r}: {what} of a "
                "sub-batch, so with fewer the loss is 0 and nothing is trained"
            )
    workers = tc["num_workers"]
    if workers is not None and (
        isinstance(workers, bool) or not isinstance(workers, int) or workers < 0
    ):
        raise ConfigError(
            f"train.num_workers must be an integer >= 0 or null (one per CPU), got {workers!r}"
        )


def make_optimizer(params: list[torch.nn.Parameter], lr: float, weight_decay: float):
    """AdamW, with the fused kernel where the device has one (about 10x faster on the CPU)."""
    try:
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay, fused=True)
    except (RuntimeError, TypeError):
        return torch.optim.AdamW(params, lr=lr, weight_decay=weight_decay)


def pick_device(name: str, local_rank: int) -> torch.device:
    """The training device: ``cuda`` is this process's GPU (``cuda:LOCAL_RANK``)."""
    device = devices.pick_device(name, local_rank)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return device


def main(
    conf: dict[str, Any], output: str | Path, *, resume: bool = False, overwrite: bool = False
) -> Path:
    """Train MegaLoc per ``conf`` (merged on :data:`default_conf`) into ``output``; return it."""
    from ..weights import load_megaloc
    from .augment import TrainTransform
    from .data import SubBatches, loader, resolve_workers
    from .datasets import build_sources
    from .trainable import forward_train, set_trainable
    from .validate import ValidationSet

    conf = merge_conf(default_conf, conf)
    conf = coerce_numbers(conf, default_conf)
    if isinstance(conf["train"]["grad_clip"], str):
        conf["train"]["grad_clip"] = float(conf["train"]["grad_clip"])
    tc = conf["train"]
    check_batch_shape(tc)
    output = Path(output)
    device = pick_device(conf["device"], 0)
    info = dist.setup(device.type)
    if device.type == "cuda" and info.local_rank:
        device = pick_device("cuda", info.local_rank)
    if info.is_main:
        ckpt.check_run_dir(output, resume, overwrite)

    sources = [
        s for i, spec in enumerate(conf["datasets"]) for s in build_sources(spec, f"datasets[{i}]")
    ]
    if not sources:
        raise ckpt.RunFolderError("no training dataset: set 'datasets' or pass --dataset TYPE:DIR")
    P, K = tc["places_per_batch"], tc["images_per_place"]
    for s in sources:
        s.check(P, K)
        logger.info("source %s: %d places", s.name, s.num_places)

    val = ValidationSet(conf["val"]) if conf["val"]["root"] and info.is_main else None
    state = ckpt.load_state(output) if resume else None
    start_weights = output / ckpt.MODEL_FILE if resume else conf["weights"]
    model, winfo = load_megaloc(start_weights, device=device)
    trained = set_trainable(model, tc["trainable_blocks"])
    params = [p for n, p in model.named_parameters() if p.requires_grad]
    dist.broadcast_parameters(params)
    opt = make_optimizer(params, tc["lr"], tc["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, tc))
    step, best = 0, None
    if state is not None:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
        step, best = state["step"], state.get("best")
        torch.set_rng_state(state["torch_rng"])
    else:
        torch.manual_seed(conf["seed"] * 1000 + info.rank)
    if info.is_main:
        ckpt.prepare_run_dir(output, resume, overwrite)
        conf["weights"] = str(winfo.path) if not resume else conf["weights"]
        save_yaml(conf, output / ckpt.CONFIG_FILE)
    dist.barrier()
    logger.info(
        "training %d tensors (%.1fM values) from %s",
        len(trained),
        sum(p.numel() for p in params) / 1e6,
        winfo.description,
    )

    transform = TrainTransform(**{k: conf["augment"][k] for k in ("ops", "magnitude", "enabled")})
    loss_fn = MultiSimilarity(**conf["loss"])
    labels = make_labels(P, K, device)
    amp = device.type == "cuda" and tc["precision"] == "bf16"
    blocks = tc["trainable_blocks"]

    def forward(images: torch.Tensor) -> torch.Tensor:
        x = transform(images.to(device, non_blocking=True))
        with torch.autocast(device.type, dtype=torch.bfloat16, enabled=amp):
            return forward_train(model, x, blocks)

    datas = [
        SubBatches(s, i, P, K, tc["image_size"], conf["seed"], info.rank, tc["iterations"])
        for i, s in enumerate(sources)
    ]
    workers = resolve_workers(tc["num_workers"])
    logger.debug("%d loader worker(s) per dataset", workers)
    iters = [loader(d, step, workers) for d in datas]
    writer = _tensorboard(output) if info.is_main else None
    model.train()
    transform.train()
    t0 = time.perf_counter()
    from tqdm import tqdm

    bar = tqdm(
        range(step, tc["iterations"]),
        initial=step,
        total=tc["iterations"],
        disable=not info.is_main,
        desc="train",
    )
    for step in bar:
        opt.zero_grad(set_to_none=True)
        stats = accumulate_step(forward, [(next(it), labels) for it in iters], loss_fn)
        dist.average_gradients(params)
        if tc["grad_clip"]:
            torch.nn.utils.clip_grad_norm_(params, tc["grad_clip"])
        opt.step()
        lr = opt.param_groups[0]["lr"]
        sched.step()
        done = step + 1
        loss = dist.reduce_mean(sum(s[0] for s in stats), device)
        mined = dist.reduce_mean(sum(s[1] for s in stats) / len(stats), device)
        if not math.isfinite(loss):
            raise ckpt.RunFolderError(f"loss became {loss} at iteration {done}; lower train.lr")
        if info.is_main:
            bar.set_postfix(loss=f"{loss:.4f}", mined=f"{mined:.2f}")
            if done % tc["log_every"] == 0 or done == tc["iterations"] or done == 1:
                rec = {
                    "step": done,
                    "loss": loss,
                    "mined_fraction": mined,
                    "lr": lr,
                    "sec_per_iter": (time.perf_counter() - t0) / (done - bar.initial),
                    **{f"loss/{s.name}": v[0] for s, v in zip(sources, stats, strict=True)},
                }
                ckpt.log_metrics(output, rec)
                if writer is not None:
                    for k, v in rec.items():
                        if k != "step":
                            writer.add_scalar(k, v, done)
            last = done == tc["iterations"]
            if val is not None and (done % conf["val"]["every"] == 0 or last):
                best = _validate(
                    val, model, device, output, done, best, conf["val"]["metric"], writer
                )
            if done % tc["save_every"] == 0 or last:
                _save(output, model, opt, sched, done, best)
        dist.barrier()
    if writer is not None:
        writer.close()
    dist.teardown()
    return output


def _validate(val, model, device, output: Path, step: int, best, metric: str, writer):
    recalls = val.evaluate(model, device)
    logger.info("validation at %d: %s", step, ", ".join(f"{k} {v:.2f}" for k, v in recalls.items()))
    ckpt.log_metrics(output, {"step": step, "val": recalls})
    if writer is not None:
        for k, v in recalls.items():
            writer.add_scalar(f"val/{k}", v, step)
    if metric not in recalls:
        raise ckpt.RunFolderError(f"val.metric {metric} not among {', '.join(recalls)}")
    if best is None or recalls[metric] > best["value"]:
        best = {"step": step, "value": recalls[metric], "metric": metric}
        ckpt.save_model(model, output / "best" / ckpt.MODEL_FILE)
        ckpt.log_metrics(output, {"step": step, "best": best})
    return best


def _save(output: Path, model, opt, sched, step: int, best) -> None:
    ckpt.save_model(model, output / ckpt.MODEL_FILE)
    ckpt.save_state(
        output,
        {
            "step": step,
            "optimizer": opt.state_dict(),
            "scheduler": sched.state_dict(),
            "best": best,
            "torch_rng": torch.get_rng_state(),
        },
    )
    logger.info("saved %s at iteration %d", output / ckpt.MODEL_FILE, step)


def _tensorboard(output: Path):
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(output / "tb"))
