"""Which torch device a worker computes on, given the GPUs its scheduler gave it.

A worker given GPUs computes on CUDA. Where CUDA is missing (a CPU build of torch, no
driver, a node without GPUs) it fails with :class:`DeviceUnavailableError` instead of
running silently on the CPU. One exception: with ``UMVS_LOGICAL_GPUS=1`` in the
environment, GPUs are logical, declared to the scheduler without hardware
(``ray start --num-gpus 2`` on a CPU machine), and the work runs on the CPU. Scheduling
tests use that mode to check placement on machines without GPUs.

Example:
    >>> worker_device(0)
    device(type='cpu')
    >>> expected_device_type(0)
    'cpu'
"""

from __future__ import annotations

import os
import socket

import torch

from umvs.errors import UMVSError

__all__ = ["LOGICAL_GPUS_ENV", "DeviceUnavailableError", "expected_device_type", "logical_gpus", "worker_device"]

#: Set to 1: GPUs given to workers are logical (declared, not present); compute on CPU.
LOGICAL_GPUS_ENV = "UMVS_LOGICAL_GPUS"


class DeviceUnavailableError(UMVSError, RuntimeError):
    """A worker was given GPUs but its torch sees no CUDA device."""

    def __init__(self, what: str, gpus: float, host: str | None = None):
        self.what, self.gpus, self.host = what, gpus, host or socket.gethostname()
        super().__init__(
            f"{what} was given {gpus:g} GPU(s) on {self.host}, but torch {torch.__version__} sees no CUDA device "
            f"(torch built with CUDA {torch.version.cuda or 'none'}): install a CUDA build of torch on the GPU nodes "
            f"(TORCH_INDEX_URL in scripts/bootstrap.sh), or ask for 0 GPUs"
        )

    def __reduce__(self):  # keep the fields when the error crosses a Ray process boundary
        return (type(self), (self.what, self.gpus, self.host))


def logical_gpus() -> bool:
    """Are GPUs logical here (``UMVS_LOGICAL_GPUS=1``)?"""
    return os.environ.get(LOGICAL_GPUS_ENV, "").strip().lower() in ("1", "true", "yes")


def expected_device_type(gpus: float) -> str:
    """The device type a worker given ``gpus`` computes on: ``"cuda"`` or ``"cpu"``
    (known in a driver without GPUs of its own)."""
    return "cuda" if gpus > 0 and not logical_gpus() else "cpu"


def worker_device(gpus: float, what: str = "this worker") -> torch.device:
    """The device of a worker given ``gpus`` GPUs: the first CUDA device it sees (its
    scheduler sets ``CUDA_VISIBLE_DEVICES`` to the GPUs it assigned), else the CPU.

    Raises:
        DeviceUnavailableError: ``gpus > 0``, no CUDA, and GPUs are not logical.
    """
    if expected_device_type(gpus) == "cpu":
        return torch.device("cpu")
    if not torch.cuda.is_available():
        raise DeviceUnavailableError(what, gpus)
    return torch.device("cuda", torch.cuda.current_device())
