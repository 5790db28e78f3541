"""Monte-Carlo Dropout: a parameter-free dropout layer and the switches that control it.

``model.train()``: ordinary dropout at ``rate``; ``model.eval()``: identity;
:func:`mc_mode`: every module in eval mode (BatchNorm on running statistics) and only
the dropout layers on. Inside :func:`seeded_dropout` the mask of sample ``t`` of batch
item ``b`` depends only on ``(seed_b, t, layer name)``, not on chunking or batch
composition, which :mod:`umvs.models.mc_dropout` relies on.

Example:
    >>> import torch.nn as nn
    >>> net = nn.Sequential(nn.Linear(4, 4), MCDropout(0.5)).eval()
    >>> x = torch.ones(1, 4)
    >>> bool(torch.equal(net(x), net(x)))                  # eval: dropout off
    True
    >>> with mc_mode(net), seeded_dropout(net, seed=3, samples=[0]):
    ...     a = net(x)
    >>> with mc_mode(net), seeded_dropout(net, seed=3, samples=[0]):
    ...     b = net(x)
    >>> bool(torch.equal(a, b)), net[1].mc_enabled        # same seed, same mask; restored
    (True, False)
"""

from __future__ import annotations

import contextlib
import hashlib
from typing import Iterator, Sequence

import torch
import torch.nn as nn
import torch.nn.functional as F

from umvs.errors import ConfigError, ShapeError


class MCDropout(nn.Module):
    """Element-wise dropout that MC mode can switch on while the model is in eval mode
    (no parameters or buffers, so no ``state_dict`` key).

    Args:
        rate: probability of zeroing an element, in ``[0, 1)``; kept elements are
            scaled by ``1 / (1 - rate)`` (inverted dropout, as ``nn.Dropout``).

    Shapes: any ``(N, ...)`` → the same.
    """

    def __init__(self, rate: float = 0.5):
        super().__init__()
        if not 0.0 <= rate < 1.0:
            raise ConfigError("dropout_rate", "a number in [0, 1)", rate)
        self.rate = float(rate)
        self.mc_enabled = False
        # One seed per stacked row (sample-major: t0b0, t0b1, ..., t1b0, ...), set by
        # seeded_dropout(); None draws from torch's global generator.
        self.row_seeds: list[int] | None = None

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not (self.training or self.mc_enabled) or self.rate == 0.0:
            return x
        if self.row_seeds is None:
            return F.dropout(x, self.rate, training=True)
        return x * self._seeded_mask(x)

    def extra_repr(self) -> str:
        return f"rate={self.rate}"

    def _seeded_mask(self, x: torch.Tensor) -> torch.Tensor:
        """``(N, ...)`` keep mask scaled by ``1/(1-rate)``, one generator per row."""
        seeds = self.row_seeds or []
        if x.shape[0] != len(seeds):
            raise ShapeError("dropout input", f"({len(seeds)}, ...) = samples x batch rows set by seeded_dropout", tuple(x.shape))
        row_shape = tuple(x.shape[1:])
        rows = []
        for seed in seeds:
            generator = torch.Generator(device=x.device)
            generator.manual_seed(seed)
            rows.append(torch.rand(row_shape, generator=generator, device=x.device, dtype=torch.float32))
        keep = torch.stack(rows) >= self.rate
        return keep.to(x.dtype) * (1.0 / (1.0 - self.rate))


def dropout_layers(model: nn.Module) -> list[tuple[str, MCDropout]]:
    """``(qualified name, layer)`` of every :class:`MCDropout` in ``model``."""
    return [(name, module) for name, module in model.named_modules() if isinstance(module, MCDropout)]


def set_mc_mode(model: nn.Module, enabled: bool = True) -> None:
    """Switch MC mode on (every module to eval, dropout layers on) or off (dropout
    layers back to following ``model.training``). Does not call ``model.train()``."""
    if enabled:
        model.eval()
    for _, layer in dropout_layers(model):
        layer.mc_enabled = enabled


@contextlib.contextmanager
def mc_mode(model: nn.Module, enabled: bool = True) -> Iterator[nn.Module]:
    """Context manager form of :func:`set_mc_mode`; restores every module's
    ``training`` flag and every dropout layer's state on exit."""
    training = {name: module.training for name, module in model.named_modules()}
    previous = {name: layer.mc_enabled for name, layer in dropout_layers(model)}
    try:
        set_mc_mode(model, enabled)
        yield model
    finally:
        for name, module in model.named_modules():
            module.training = training[name]
        for name, layer in dropout_layers(model):
            layer.mc_enabled = previous[name]


@contextlib.contextmanager
def seeded_dropout(model: nn.Module, seed: int | Sequence[int], samples: Sequence[int], batch_size: int = 1) -> Iterator[None]:
    """Make every dropout layer of ``model`` draw reproducible masks.

    Inside, a layer's input must have ``len(samples) * batch_size`` rows, stacked
    sample-major; the mask of row ``(t, b)`` is drawn from a generator seeded with
    :func:`mask_seed` ``(seed_b, t, layer name)``, where ``seed_b`` is ``seed`` or
    ``seed[b]``.

    Args:
        model: the module whose dropout layers to seed; layer names are relative to
            it, so pass the same module wherever masks must agree.
        seed: one seed for all batch items, or one per item (e.g. per view, so a
            label does not depend on which views share its batch).
        samples: the MC sample indices stacked in the next forward passes.
    """
    seeds = _per_item_seeds(seed, batch_size)
    layers = dropout_layers(model)
    previous = {name: layer.row_seeds for name, layer in layers}
    try:
        for name, layer in layers:
            layer.row_seeds = [mask_seed(item_seed, t, name) for t in samples for item_seed in seeds]
        yield
    finally:
        for name, layer in layers:
            layer.row_seeds = previous[name]


def mask_seed(seed: int, sample: int, layer: str) -> int:
    """A 63-bit generator seed for one (seed, MC sample, layer) triple.

    Example:
        >>> mask_seed(0, 1, "cost_regularization.drop6") == mask_seed(0, 1, "cost_regularization.drop6")
        True
        >>> mask_seed(0, 1, "a") == mask_seed(0, 2, "a")
        False
    """
    digest = hashlib.blake2b(f"{seed}/{sample}/{layer}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "little") & ((1 << 63) - 1)


# --------------------------------------------------------------------------- helpers


def _per_item_seeds(seed: int | Sequence[int], batch_size: int) -> list[int]:
    if isinstance(seed, int):
        return [seed] * batch_size
    seeds = [int(s) for s in seed]
    if len(seeds) != batch_size:
        raise ShapeError("seed", f"one int, or {batch_size} ints (one per batch item)", (len(seeds),))
    return seeds
