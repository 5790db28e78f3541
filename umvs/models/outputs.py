"""The resolution contract of the depth networks.

Every backbone declares its ``stage_scales``: the resolution of each depth output
relative to the input image, coarse to fine -- MVSNet ``(0.25,)``, CasMVSNet
``(0.25, 0.5, 1.0)``. A map at scale ``s`` of ``(H, W)`` images is ``(H·s, W·s)`` and
equals the full-resolution map subsampled ``[::1/s, ::1/s]``; K scales row-wise with it.

Example:
    >>> stage_scales("casmvsnet"), depth_scale("mvsnet"), flow_scale("casmvsnet")
    ((0.25, 0.5, 1.0), 0.25, 0.25)
    >>> subsample_step(1.0, 0.25)
    4
"""

from __future__ import annotations

import torch

from umvs.errors import ShapeError
from umvs.models.config import stage_scales
from umvs.models.modules import resize_image

__all__ = ["at_scale", "depth_scale", "flow_scale", "stage_outputs", "stage_scales", "subsample_step"]

#: Output keys that are per-pixel maps (and so follow a change of scale).
MAP_KEYS = ("depth", "confidence", "log_var", "uncertainty")


def depth_scale(name: str) -> float:
    """Scale of the final ``depth`` (and of the pseudo labels made from it)."""
    return stage_scales(name)[-1]


def flow_scale(name: str) -> float:
    """Scale at which L_fc compares depth with RGB2Flow (the coarsest output: the
    flow cache holds flows at this scale)."""
    return stage_scales(name)[0]


def stage_outputs(outputs: dict, scales: tuple[float, ...]) -> list[dict]:
    """The model's outputs split per stage, coarse to fine.

    Args:
        outputs: the model's dict. One stage: the dict itself. Several: ``"stage1"`` ..
            ``"stageS"`` dicts of ``depth``, ``confidence`` ``(B, h_s, w_s)``, plus a
            top-level ``log_var (B, h, w)`` at the last stage's resolution.
        scales: the backbone's :func:`stage_scales`.

    Returns:
        One dict per stage with ``depth``, ``confidence`` and, where the model has the
        aleatoric head, ``log_var`` at that stage's resolution (area-averaged from the
        head's map for the coarser stages).
    """
    if len(scales) == 1:
        return [outputs]
    log_var = outputs.get("log_var")
    stages = []
    for index in range(len(scales)):
        key = f"stage{index + 1}"
        if key not in outputs:
            raise ShapeError("outputs", f"a cascade's per-stage dicts 'stage1'..'stage{len(scales)}'", sorted(outputs))
        stage = dict(outputs[key])
        if log_var is not None:
            size = tuple(stage["depth"].shape[-2:])
            stage["log_var"] = resize_image(log_var.unsqueeze(1), size).squeeze(1)
        stages.append(stage)
    return stages


def subsample_step(from_scale: float, to_scale: float) -> int:
    """The integer step that takes a map at ``from_scale`` to ``to_scale`` (coarser)."""
    ratio = from_scale / to_scale
    step = round(ratio)
    if step < 1 or abs(step - ratio) > 1e-6:
        raise ShapeError("scale", f"a coarser scale than {from_scale:g} by an integer factor", to_scale)
    return step


def at_scale(maps: dict, from_scale: float, to_scale: float) -> dict:
    """The per-pixel maps of ``maps`` (keys :data:`MAP_KEYS`) subsampled from
    ``from_scale`` to the coarser ``to_scale`` (exact in the pixel convention); other
    entries unchanged.

    Example:
        >>> at_scale({"depth": torch.arange(16.0).reshape(1, 4, 4)}, 1.0, 0.5)["depth"].tolist()
        [[[0.0, 2.0], [8.0, 10.0]]]
    """
    step = subsample_step(from_scale, to_scale)
    if step == 1:
        return maps
    return {k: (v[..., ::step, ::step] if k in MAP_KEYS and isinstance(v, torch.Tensor) else v) for k, v in maps.items()}
