"""Device names as the commands take them (``auto``, ``cpu``, ``cuda``, ``cuda:N``)."""

from __future__ import annotations

import contextlib
import os
import re
from collections.abc import Iterator

import torch

from .config import ConfigError

DEVICE_NAME = re.compile(r"auto|cpu|cuda(:\d+)?")
"""The device names every command accepts."""


class DeviceError(ConfigError):
    """A device that is not a device name, or that this machine does not have."""


def check_device_name(name: object) -> str:
    """``name`` if it is one of :data:`DEVICE_NAME`, else a DeviceError that says what is."""
    if not isinstance(name, str) or not DEVICE_NAME.fullmatch(name):
        raise DeviceError(
            f"--device {name!r} (conf 'device') is not a device: use auto, cpu, cuda or cuda:N"
        )
    return name


def pick_device(name: str, local_rank: int = 0) -> torch.device:
    """The torch device for ``name``, checked against this machine.

    ``auto`` is CUDA when there is a GPU, else the CPU; a bare ``cuda`` is
    ``cuda:LOCAL_RANK`` (modulo the GPUs there are), so torchrun's processes
    spread over the GPUs.
    """
    check_device_name(name)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise DeviceError(f"--device {name} was asked for but CUDA is not available; use cpu")
    if name == "cuda":
        name = f"cuda:{local_rank % torch.cuda.device_count()}"
    dev = torch.device(name)
    count = torch.cuda.device_count() if dev.type == "cuda" else 0
    if dev.type == "cuda" and dev.index >= count:
        raise DeviceError(
            f"--device {name}: this machine has {count} CUDA device(s) (cuda:0 to cuda:{count - 1})"
        )
    return dev


@contextlib.contextmanager
def exact_fp32() -> Iterator[None]:
    """Full float32 matrix products and convolutions inside (no TF32), restored after.

    PyTorch lets cuDNN convolutions use TF32 by default, and a program may
    have lowered ``torch.set_float32_matmul_precision`` for its own training;
    either would round MegaLoc's float32 products to 10-bit mantissas on
    recent GPUs. Only CUDA reads these flags, so on the CPU this changes nothing.
    """
    matmul = torch.get_float32_matmul_precision()
    conv = torch.backends.cudnn.allow_tf32
    torch.set_float32_matmul_precision("highest")
    torch.backends.cudnn.allow_tf32 = False
    try:
        yield
    finally:
        torch.set_float32_matmul_precision(matmul)
        torch.backends.cudnn.allow_tf32 = conv


def available_cpus() -> int:
    """CPUs this process may run on (its affinity mask where the OS has one)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)
