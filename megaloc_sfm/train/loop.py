"""The training stage: the paper's memory-efficient multi-dataset loop.

Each iteration draws one sub-batch per source (``places`` x ``per_place``
images), computes the multi-similarity loss of each sub-batch and calls
``backward`` on it right away, so its activations are freed before the next
sub-batch; the gradients accumulate, and one optimizer step follows. The
gradient equals that of the summed loss ``L = L_1 + ... + L_n``.

Reproducibility: the images of an iteration are a pure function of ``(seed,
iteration, source, rank)`` and the mining descriptors in force (:mod:`.data`,
:mod:`.mining`), and torch's random generators (RandAugment) are seeded from
``(seed, iteration, rank)`` at the start of each iteration, so a resumed run
is bit-identical to an uninterrupted one on the CPU.
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch

from .. import devices
from ..config import save_yaml
from . import checkpoint as ckpt
from . import distributed as dist
from .datasets.base import DatasetError
from .losses import MultiSimilarity, make_labels
from .options import (  # noqa: F401 - re-exported: the stage's options live in options.py
    absolute_paths,
    check_batch_shape,
    coerce_numbers,
    default_conf,
    effective_warmup,
    lr_factor,
    normalise,
)
from .resume import check_world_size, current_best, full_dataset

logger = logging.getLogger(__name__)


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


def iteration_seed(seed: int, step: int, rank: int) -> int:
    """The seed of torch's generators for iteration ``step`` (0-based) of ``rank``."""
    return int(np.random.SeedSequence([seed, step, rank]).generate_state(1, np.uint64)[0])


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


TRAIN_EXTRAS = ("scipy", "pytorch_metric_learning")  # the [train] extra's modules in use


def require_train_extras() -> None:
    """UserError naming the ``[train]`` extra's missing modules (before any work)."""
    import importlib.util

    from ..errors import UserError

    missing = [m for m in TRAIN_EXTRAS if importlib.util.find_spec(m) is None]
    if missing:
        raise UserError(
            f"megaloc-train needs {', '.join(missing)}: pip install 'megaloc_sfm[train]'"
        )


def main(
    conf: dict[str, Any], output: str | Path, *, resume: bool = False, overwrite: bool = False
) -> Path:
    """Train MegaLoc per ``conf`` (merged on :data:`default_conf`) into ``output``; return it.

    With ``resume``, the run's saved ``config.yaml`` is the configuration and ``conf``
    may only change the options of :data:`.resume.SAFE_ON_RESUME`. Every option, dataset,
    the validation set and the weights are checked before anything is written; a fresh
    run that fails before its first checkpoint removes what it wrote.
    """
    from ..weights import load_megaloc
    from .augment import TrainTransform
    from .datasets import build_sources
    from .init_weights import load_dinov2_init
    from .resume import resume_conf
    from .trainable import set_dropout, set_trainable
    from .validate import VALIDATION_VERSION, ValidationSet

    require_train_extras()
    output = Path(output)
    if resume:
        ckpt.check_run_dir(output, resume, overwrite)  # reads only
    conf, changes = resume_conf(output, conf) if resume else (normalise(conf), {})
    tc = conf["train"]
    device = pick_device(conf["device"], 0)
    info = dist.setup(device.type)
    if device.type == "cuda" and info.local_rank:
        device = pick_device("cuda", info.local_rank)
    if info.is_main and not resume:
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

    state, step, best = None, 0, None
    if resume:
        state = ckpt.load_checkpoint(output) if info.is_main else None
        dist.barrier()  # rank 0 may finish a save that was cut short; the others read after
        state = state or ckpt.read_state(output)
        step = state["step"]
        best = ckpt.read_best(output) or state.get("best")
        best = current_best(best, VALIDATION_VERSION)
        if tc["iterations"] < step:
            raise ckpt.RunFolderError(
                f"--iterations / train.iterations {tc['iterations']} is below the {step} "
                f"iterations the run in {output} has done; pass a larger value to extend it"
            )
        if tc["iterations"] == step:
            logger.info(
                "the run in %s is complete (%d iterations); pass a larger --iterations to "
                "extend it",
                output,
                step,
            )
            dist.teardown()
            return output
        check_world_size(state, info.world_size, output)
    warm = effective_warmup(tc)
    if warm != tc["warmup"]:
        logger.warning(
            "train.warmup %d is not shorter than the %d iterations: warming up over %d "
            "iteration(s) instead, so that the run reaches train.lr",
            tc["warmup"],
            tc["iterations"],
            warm,
        )

    if resume or conf["init"] == "megaloc":
        start = output / ckpt.MODEL_FILE if resume else conf["weights"]
        model, winfo = load_megaloc(start, device)
    else:
        model, winfo = load_dinov2_init(conf["weights"], device, conf["seed"])
    trained = set_trainable(model, tc["trainable_blocks"])
    set_dropout(model, tc["dropout"])
    params = [p for n, p in model.named_parameters() if p.requires_grad]
    dist.broadcast_parameters(params)
    opt = make_optimizer(params, tc["lr"], tc["weight_decay"])
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: lr_factor(s, tc))
    if state is not None:
        _restore(state, trained, opt, sched, output)
        for group, base in zip(opt.param_groups, sched.base_lrs, strict=True):
            group["lr"] = base * lr_factor(step, tc)  # the schedule of a changed length
    transform = TrainTransform(**{k: conf["augment"][k] for k in ("ops", "magnitude", "enabled")})
    loss_fn = MultiSimilarity(**conf["loss"])

    created = ckpt.prepare_run_dir(output, resume, overwrite) if info.is_main else False
    try:
        if info.is_main:
            if not resume:
                conf["weights"] = str(winfo.path)  # the record of where the run started
                # every dataset option saved, so a resume never reads a later default
                conf["datasets"] = [full_dataset(d) for d in conf["datasets"]]
                absolute_paths(conf)  # --resume works from any working directory
            if not resume or changes:
                save_yaml(conf, output / ckpt.CONFIG_FILE)
            if resume:
                dropped = ckpt.truncate_metrics(output, step)
                if dropped:
                    logger.info("dropped %d metrics line(s) after iteration %d", dropped, step)
        dist.barrier()
        logger.info(
            "training %d tensors (%.1fM values) from %s",
            len(trained),
            sum(p.numel() for p in params) / 1e6,
            winfo.description,
        )
        run = _Run(conf, output, info, device, model, trained, params, opt, sched)
        run.train(sources, val, transform, loss_fn, step, best, (state or {}).get("mining"))
    except BaseException:
        if info.is_main and not resume and ckpt.remove_failed_start(output, created):
            logger.info("removed the files of the failed start from %s", output)
        raise
    finally:
        dist.teardown()
    return output


def _restore(state: dict[str, Any], trained: list[str], opt, sched, output: Path) -> None:
    """Load the optimizer and scheduler states of a checkpoint, checking they fit."""
    saved = state.get("trained")
    if saved is not None and list(saved) != trained:
        raise ckpt.RunFolderError(
            f"the run in {output} trains {len(saved)} tensors and this configuration "
            f"{len(trained)} (train.trainable_blocks changed?); keep the run's config.yaml or "
            "start a new run"
        )
    try:
        opt.load_state_dict(state["optimizer"])
        sched.load_state_dict(state["scheduler"])
    except (KeyError, ValueError, RuntimeError) as err:
        raise ckpt.RunFolderError(
            f"the optimizer state in {output / ckpt.STATE_FILE} does not fit this model ({err}); "
            "keep the run's config.yaml or start a new run"
        ) from None


class _Run:
    """The loop of one training process (logging, validation and saving on rank 0)."""

    def __init__(self, conf, output: Path, info, device, model, trained, params, opt, sched):
        self.conf, self.tc, self.output, self.info = conf, conf["train"], output, info
        self.device, self.model, self.trained, self.params = device, model, trained, params
        self.opt, self.sched = opt, sched
        self.saved = 0  # the iteration of the last checkpoint
        self.mining: Any = None  # the run's .mining.Mining, once training starts

    def train(
        self, sources, val, transform, loss_fn: MultiSimilarity, step: int, best, saved_mining
    ) -> None:
        from ..progress import Progress
        from .data import SubBatches, loader, resolve_workers
        from .mining import Mining
        from .trainable import forward_train

        conf, tc, info, device, model = self.conf, self.tc, self.info, self.device, self.model
        P, K = tc["places_per_batch"], tc["images_per_place"]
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
        mining = self.mining = Mining(sources, conf, info, device)  # MSLS refresh_every
        mining.restore(saved_mining, step, self.output / ckpt.STATE_FILE)
        iters = [loader(d, step, workers, mining.stop(i, step)) for i, d in enumerate(datas)]
        writer = _tensorboard(self.output, step) if info.is_main else None
        model.train()
        transform.train()
        t0, first, self.saved = time.perf_counter(), step, step
        bar = Progress(tc["iterations"], "train", "it", info.is_main, log=logger, initial=step)
        try:
            for step in range(first, tc["iterations"]):
                for i in mining.refresh(step, model):  # a new loader draws with the new ones
                    iters[i] = loader(datas[i], step, workers, mining.stop(i, step))
                torch.manual_seed(iteration_seed(conf["seed"], step, info.rank))
                self.opt.zero_grad(set_to_none=True)
                try:
                    batches = [(next(it), labels) for it in iters]
                except DatasetError as err:
                    raise self._stopped(err, step, best) from None
                stats = accumulate_step(forward, batches, loss_fn)
                del batches
                means = dist.reduce_means(
                    [sum(s[0] for s in stats), sum(s[1] for s in stats) / len(stats)]
                    + [s[0] for s in stats],
                    device,
                )
                loss, mined, per_source = means[0], means[1], means[2:]
                done = step + 1
                if not math.isfinite(loss):  # before the step: the weights stay finite
                    raise ckpt.RunFolderError(
                        f"loss became {loss} at iteration {done}; lower train.lr"
                    )
                dist.average_gradients(self.params)
                if tc["grad_clip"]:
                    torch.nn.utils.clip_grad_norm_(self.params, tc["grad_clip"])
                self.opt.step()
                lr = self.opt.param_groups[0]["lr"]
                self.sched.step()
                if info.is_main:
                    bar.set_postfix(loss=f"{loss:.4f}", mined=f"{mined:.2f}")
                    bar.update()  # a log line now and then off a terminal
                    last = done == tc["iterations"]
                    if done % tc["log_every"] == 0 or last or done == 1:
                        rec = {
                            "step": done,
                            "loss": loss,
                            "mined_fraction": mined,
                            "lr": lr,
                            "sec_per_iter": (time.perf_counter() - t0) / (done - first),
                        }
                        for s, v in zip(sources, per_source, strict=True):
                            rec[f"loss/{s.name}"] = v
                        ckpt.log_metrics(self.output, rec)
                        if writer is not None:
                            for k, v in rec.items():
                                if k != "step":
                                    writer.add_scalar(k, v, done)
                    if val is not None and (done % conf["val"]["every"] == 0 or last):
                        best = self._validate(val, done, best, writer)
                    if done % tc["save_every"] == 0 or last:
                        self._save(done, best)
                dist.barrier()
        finally:
            bar.close()  # the console log handlers back
            if writer is not None:
                writer.close()

    def _stopped(self, err: DatasetError, step: int, best) -> DatasetError:
        """The error for a sub-batch that could not be loaded, after saving the run."""
        if self.info.is_main and self.info.world_size == 1 and step > self.saved:
            self._save(step, best)
        if (self.output / ckpt.STATE_FILE).exists():
            return DatasetError(
                f"{err}; the run is saved at iteration {self.saved}: fix the data and rerun "
                "with --resume"
            )
        return err

    def _validate(self, val, step: int, best, writer):
        metric = self.conf["val"]["metric"]
        recalls = val.evaluate(self.model, self.device)
        logger.info(
            "validation at %d: %s", step, ", ".join(f"{k} {v:.2f}" for k, v in recalls.items())
        )
        ckpt.log_metrics(self.output, {"step": step, "val": recalls})
        if writer is not None:
            for k, v in recalls.items():
                writer.add_scalar(f"val/{k}", v, step)
        if best is None or recalls[metric] > best["value"]:
            from .validate import VALIDATION_VERSION

            best = {"step": step, "value": recalls[metric], "metric": metric,
                    "validation": VALIDATION_VERSION}  # fmt: skip
            ckpt.save_best(self.model, self.output, best)
            ckpt.log_metrics(self.output, {"step": step, "best": best})
        return best

    def _save(self, step: int, best) -> None:
        state = {
            "step": step,
            "optimizer": self.opt.state_dict(),
            "scheduler": self.sched.state_dict(),
            "best": best,
            "trained": self.trained,
            "world_size": self.info.world_size,
            "mining": self.mining.state() if self.mining else {},  # the descriptors in force
        }
        ckpt.save_checkpoint(self.output, self.model, state)
        self.saved = step
        logger.info("saved %s at iteration %d", self.output / ckpt.MODEL_FILE, step)


def _tensorboard(output: Path, step: int):
    """A TensorBoard writer (None when not installed); a resumed run purges the events
    after its checkpoint ``step``, which it logs again."""
    try:
        from torch.utils.tensorboard import SummaryWriter
    except ImportError:
        return None
    return SummaryWriter(str(output / ckpt.TB_DIR), purge_step=step + 1 if step else None)
