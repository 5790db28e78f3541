"""Fast Monte-Carlo Dropout sampling (Eq. 10) that pays only for what dropout changes.

Dropout only changes what lies below the first dropout layer, so :func:`mc_sample`
computes the rest once per input (MVSNet: features, cost volume and U-Net encoder;
CasMVSNet: all FPN features and stage 1's encoder) and runs the remainder per sample,
stacked along the batch in chunks sized to ``memory_budget_bytes``. Masks are seeded
per ``(seed, sample, layer)``, so chunking does not change results;
:func:`mc_sample_naive` (``T`` full passes, same masks) is the reference it is tested
against. ``cascade="stage1"`` is an approximation for CasMVSNet: the ``T`` samples stop
after stage 1, stages 2-3 run once around their mean, and the stage-1 variance
(upsampled) is the epistemic part.

Example:
    >>> from umvs.models import build_model, MVSNetConfig
    >>> model = build_model("mvsnet", MVSNetConfig(num_depths=8))
    >>> images = torch.rand(1, 3, 3, 32, 32)
    >>> K = torch.tensor([[30.0, 0, 16], [0, 30, 16], [0, 0, 1]]).expand(1, 3, 3, 3)
    >>> world_to_cam = torch.eye(4).expand(1, 3, 4, 4).clone()
    >>> world_to_cam[0, 1:, 0, 3] = torch.tensor([-5.0, 5.0])
    >>> result = mc_sample(model, images, K, world_to_cam, torch.linspace(100, 200, 8)[None], T=4)
    >>> tuple(result.mean.shape), bool((result.uncertainty >= result.epistemic_var).all())
    ((1, 8, 8), True)
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Sequence

import torch

from umvs.errors import ConfigError
from umvs.models.dropout import mc_mode, seeded_dropout

#: T of the paper ("forward propagation ... for T=20 times").
DEFAULT_SAMPLES = 20

#: How :func:`mc_sample` treats a cascade's later stages (see the module docstring).
CASCADE_MODES = ("full", "stage1")

#: Memory for one chunk of stacked per-sample work (leaves room for the shared trunk on
#: a 24 GB machine at 640×512×192).
DEFAULT_MEMORY_BUDGET = 2 * 1024**3


@dataclass
class MCResult:
    """Per-pixel statistics of ``T`` MC-Dropout samples (Eq. 10), all ``(B, h, w)``.

    Attributes:
        mean: ``D̄ = (1/T) Σ_t D_t``, the pseudo label.
        epistemic_var: ``(1/T) Σ_t D_t² - D̄²`` (computed two-pass, without
            cancellation at depths of hundreds of units).
        aleatoric_var: ``(1/T) Σ_t σ_t² = exp(log Σ²)`` (the head has no dropout).
        uncertainty: ``U = epistemic_var + aleatoric_var`` (Eq. 10).
        confidence: mean photometric confidence of the samples.
        samples: ``(T, B, h, w)`` depth samples if asked for, else ``None``.
    """

    mean: torch.Tensor
    epistemic_var: torch.Tensor
    aleatoric_var: torch.Tensor
    uncertainty: torch.Tensor
    confidence: torch.Tensor
    samples: torch.Tensor | None = None


def mc_sample(
    model,
    images: torch.Tensor,
    K: torch.Tensor,
    world_to_cam: torch.Tensor,
    depth_values: torch.Tensor,
    T: int = DEFAULT_SAMPLES,
    seed: int | Sequence[int] = 0,
    memory_budget_bytes: int = DEFAULT_MEMORY_BUDGET,
    return_samples: bool = False,
    chunk_size: int | None = None,
    cascade: Literal["full", "stage1"] = "full",
) -> MCResult:
    """``T`` MC-Dropout depth samples of one input, sharing everything above the
    first dropout layer.

    Args:
        model: :class:`~umvs.models.aleatoric.UncertaintyMVS`.
        images, K, world_to_cam, depth_values: as the backbone's ``forward``.
        seed: one seed, or one per batch item (e.g. per view, for labels that do not
            depend on batch composition); sample ``t``'s masks depend only on
            ``(seed, t, layer)``.
        memory_budget_bytes: memory for one chunk of stacked samples (estimated by
            the backbone's ``head_bytes_per_sample``); at least one sample per chunk.
        return_samples: keep the ``(T, B, h, w)`` samples in the result.
        chunk_size: samples per chunk, overriding the budget.
        cascade: ``"full"`` (exact: every stage per sample) or ``"stage1"`` (CasMVSNet
            only, approximate: samples of stage 1, stages 2-3 once around their mean;
            ``samples`` are then the stage-1 samples upsampled to the final size).

    Returns:
        :class:`MCResult`.
    """
    _check_count("T", T)
    if chunk_size is not None:
        _check_count("chunk_size", chunk_size)
    backbone = model.backbone
    if cascade not in CASCADE_MODES:
        raise ConfigError("cascade", " or ".join(repr(m) for m in CASCADE_MODES), repr(cascade))
    if cascade == "stage1" and not hasattr(backbone, "stage1_head"):
        raise ConfigError("cascade", "'full' for a backbone without later stages (MVSNet)", repr(cascade))
    batch = images.shape[0]
    with torch.no_grad(), mc_mode(model):
        if backbone.config.validate_inputs:
            backbone.validate_inputs(images, K, world_to_cam, depth_values)
        trunk = backbone.trunk(images, K, world_to_cam, depth_values)
        head = backbone.head if cascade == "full" else backbone.stage1_head
        per_sample = backbone.head_bytes_per_sample(trunk) if cascade == "full" else backbone.stage1_bytes_per_sample(trunk)
        chunk = chunk_size or _chunk_from_budget(memory_budget_bytes, per_sample, T)
        depths, confidences = [], []
        for start in range(0, T, chunk):
            samples = list(range(start, min(T, start + chunk)))
            with seeded_dropout(backbone, seed, samples, batch):
                out = head(trunk, num_samples=len(samples))
            depths.append(out["depth"].unflatten(0, (len(samples), batch)))
            confidences.append(out["confidence"].unflatten(0, (len(samples), batch)))
            del out
        depth_samples = torch.cat(depths)
        if cascade == "stage1":
            return _refined_stage1(model, backbone, trunk, images, depth_samples, return_samples)
        del trunk
        log_var = model.log_var(images, tuple(depth_samples.shape[-2:]))
    return _summarise(depth_samples, torch.cat(confidences), torch.exp(log_var).expand_as(depth_samples), return_samples)


def mc_sample_naive(
    model,
    images: torch.Tensor,
    K: torch.Tensor,
    world_to_cam: torch.Tensor,
    depth_values: torch.Tensor,
    T: int = DEFAULT_SAMPLES,
    seed: int | Sequence[int] = 0,
    return_samples: bool = False,
) -> MCResult:
    """The reference: ``T`` independent full forward passes of ``model`` in MC mode,
    sample ``t`` with the same masks as in :func:`mc_sample`."""
    _check_count("T", T)
    batch = images.shape[0]
    depths, confidences, variances = [], [], []
    with torch.no_grad(), mc_mode(model):
        for t in range(T):
            with seeded_dropout(model.backbone, seed, [t], batch):
                out = model(images, K, world_to_cam, depth_values)
            depths.append(out["depth"])
            confidences.append(out["confidence"])
            variances.append(torch.exp(out["log_var"]))
            del out
    return _summarise(torch.stack(depths), torch.stack(confidences), torch.stack(variances), return_samples)


# --------------------------------------------------------------------------- helpers


def _summarise(depths, confidences, aleatoric, return_samples) -> MCResult:
    """Eq. 10 from ``(T, B, h, w)`` depth samples, confidences and σ² samples."""
    mean = depths.mean(dim=0)
    epistemic = ((depths - mean) ** 2).mean(dim=0)
    aleatoric_var = aleatoric.mean(dim=0)
    return MCResult(
        mean=mean,
        epistemic_var=epistemic,
        aleatoric_var=aleatoric_var,
        uncertainty=epistemic + aleatoric_var,
        confidence=confidences.mean(dim=0),
        samples=depths if return_samples else None,
    )


def _refined_stage1(model, backbone, trunk, images, stage1_samples: torch.Tensor, return_samples: bool) -> MCResult:
    """``cascade="stage1"``: stages 2-3 once around the mean of the ``(T, B, h/4, w/4)``
    stage-1 samples; their variance, upsampled, is the epistemic part."""
    from umvs.models.casmvsnet import upsample_depth

    stage1_mean = stage1_samples.mean(dim=0)
    refined = backbone.refine(trunk, {"depth": stage1_mean}, num_samples=1)
    size = tuple(refined["depth"].shape[-2:])
    epistemic = upsample_depth(((stage1_samples - stage1_mean) ** 2).mean(dim=0), size)
    aleatoric = torch.exp(model.log_var(images, size)).expand_as(epistemic)
    samples = upsample_depth(stage1_samples.flatten(0, 1), size).unflatten(0, stage1_samples.shape[:2]) if return_samples else None
    return MCResult(
        mean=refined["depth"],
        epistemic_var=epistemic,
        aleatoric_var=aleatoric,
        uncertainty=epistemic + aleatoric,  # Eq. 10 with stage 1's variance
        confidence=refined["confidence"],
        samples=samples,
    )


def _chunk_from_budget(budget: int, per_sample: int, total: int) -> int:
    return max(1, min(total, int(budget) // max(1, int(per_sample))))


def _check_count(name: str, value: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < 1:
        raise ConfigError(name, "an integer >= 1", value)
