"""BatchNorm statistics recomputed for a trained model's final weights ("precise BN").

During training BatchNorm normalises each step by its batch's statistics and keeps
an exponential average of them (``momentum`` 0.1) for evaluation. Over a short run
that average lags the weights: after ``n`` steps it still holds ``0.9^n`` of the
initial ``(0, 1)`` and mixes statistics of weights the optimizer has since left. The
evaluated model then differs from the trained one. :func:`recalibrate_batchnorm`
resets the running statistics and replaces them by the plain mean over training
batches, forwarded with the final weights and no gradient, in training mode (dropout
on, as in the steps whose activations BatchNorm normalised). The training loop
forwards them un-augmented, as the model will see images once trained
(:func:`umvs.train.loop.recalibrate`).
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Any

import torch
from torch import nn

from umvs.train.runtime import collective_device

__all__ = ["average_across_processes", "batchnorm_layers", "recalibrate_batchnorm"]


def batchnorm_layers(model: nn.Module) -> list[nn.modules.batchnorm._BatchNorm]:
    """Every BatchNorm layer of ``model`` (1-D, 2-D or 3-D) that keeps running statistics."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm) and m.track_running_stats]


@torch.no_grad()
def recalibrate_batchnorm(model: nn.Module, batches: Iterable[Any], forward: Callable[[nn.Module, Any], Any], max_batches: int) -> int:
    """Recompute the running mean and variance of every BatchNorm layer of ``model`` as
    the average over up to ``max_batches`` of ``batches``: ``forward(model, batch)``
    runs the model as a training step does (its result is discarded).

    Returns the number of batches used; 0 (and ``model`` unchanged) where ``model`` has
    no BatchNorm layer, ``max_batches`` is 0 or ``batches`` is empty. The parameters
    are not touched; ``model`` is left in training mode with each layer's ``momentum``
    as it was.
    """
    layers = batchnorm_layers(model)
    if not layers or max_batches < 1:
        return 0
    kept = [tuple(buffer.clone() for buffer in _statistics(m)) for m in layers]
    momenta = [m.momentum for m in layers]
    for m in layers:
        m.reset_running_stats()
        m.momentum = None  # a cumulative average: every batch counts the same
    model.train()
    used = 0
    try:
        for batch in batches:
            if used >= max_batches:
                break
            forward(model, batch)
            used += 1
    finally:
        for m, values, momentum in zip(layers, kept, momenta):
            m.momentum = momentum
            if used == 0:  # nothing seen: keep what training left rather than (0, 1)
                for buffer, value in zip(_statistics(m), values):
                    buffer.copy_(value)
    return used


@torch.no_grad()
def average_across_processes(model: nn.Module) -> None:
    """Replace every BatchNorm layer's running mean and variance by their mean over the
    processes of the default ``torch.distributed`` group (DDP workers that each
    recomputed their own on their shard); nothing to do without a group of two or more."""
    if not (torch.distributed.is_available() and torch.distributed.is_initialized()) or torch.distributed.get_world_size() == 1:
        return
    world = torch.distributed.get_world_size()
    for layer in batchnorm_layers(model):
        for buffer in _statistics(layer)[:2]:  # the mean and variance; the batch count is each worker's
            total = buffer.to(collective_device(buffer.device), torch.float64)
            torch.distributed.all_reduce(total)
            buffer.copy_((total / world).to(buffer.device, buffer.dtype))


def _statistics(layer: nn.modules.batchnorm._BatchNorm) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``(running_mean, running_var, num_batches_tracked)`` of a layer that tracks them."""
    mean, var, tracked = layer.running_mean, layer.running_var, layer.num_batches_tracked
    if mean is None or var is None or tracked is None:
        raise ValueError(f"{type(layer).__name__} keeps no running statistics (track_running_stats=False)")
    return mean, var, tracked
