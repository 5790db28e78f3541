"""Depth networks of U-MVS: MVSNet and CasMVSNet with MC-Dropout, the aleatoric head,
dropout control and fast MC sampling.

* :func:`build_model` -- ``"mvsnet"`` or ``"casmvsnet"`` → :class:`UncertaintyMVS`
  (``.backbone`` + ``.aleatoric``);
* :func:`load_backbone_checkpoint` -- MVSNet_pytorch / cascade-stereo checkpoints
  (``{'model': state_dict, ...}``) into ``.backbone``, strictly
  (:mod:`umvs.models.weights`);
* :class:`MVSNetConfig`, :class:`CasMVSNetConfig`, :func:`stage_scales` -- the
  backbones' configs and output scales, importable without torch
  (:mod:`umvs.models.config`, with RGB2Flow's ``PWCLiteConfig``);
* :func:`mc_mode`, :func:`seeded_dropout` -- dropout control
  (:mod:`umvs.models.dropout`);
* :func:`mc_sample`, :func:`mc_sample_naive` -- Eq. 10 (:mod:`umvs.models.mc_dropout`).

Example:
    >>> model = build_model("casmvsnet")
    >>> type(model.backbone).__name__, type(model.aleatoric).__name__
    ('CasMVSNet', 'AleatoricNet')
"""

from __future__ import annotations

import importlib
from typing import Any, Mapping

from umvs.config import from_dict
from umvs.errors import ConfigError
from umvs.lazy import lazy_exports

# Submodules load on first use (PEP 562): importing the package imports none of them
# (nor torch: the configs in umvs.models.config are read without it), so a submodule
# imported on its own (pytest collecting its doctests) is never executed twice, which
# would give two copies of its classes.
_EXPORTS = {
    "AleatoricNet": "aleatoric",
    "UncertaintyMVS": "aleatoric",
    "CasMVSNet": "casmvsnet",
    "CasMVSNetConfig": "config",
    "MCDropout": "dropout",
    "mc_mode": "dropout",
    "seeded_dropout": "dropout",
    "set_mc_mode": "dropout",
    "MCResult": "mc_dropout",
    "mc_sample": "mc_dropout",
    "mc_sample_naive": "mc_dropout",
    "DepthHypothesesError": "modules",
    "MVSNet": "mvsnet",
    "MVSNetConfig": "config",
    "at_scale": "outputs",
    "depth_scale": "outputs",
    "flow_scale": "outputs",
    "stage_outputs": "outputs",
    "stage_scales": "config",
    "check_state_dict": "weights",
    "load_backbone_checkpoint": "weights",
}

__all__ = sorted([*_EXPORTS, "build_model"])


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())


#: name → (module, backbone class, config class) under umvs.models.
BACKBONES = {"mvsnet": ("mvsnet", "MVSNet", "MVSNetConfig"), "casmvsnet": ("casmvsnet", "CasMVSNet", "CasMVSNetConfig")}


def build_model(name: str, config: Any = None):
    """A backbone with the aleatoric head.

    Args:
        name: ``"mvsnet"`` or ``"casmvsnet"``.
        config: the backbone's config (:class:`MVSNetConfig` / :class:`CasMVSNetConfig`),
            a dict of its fields (checked strictly), or ``None`` for the defaults.

    Returns:
        :class:`~umvs.models.aleatoric.UncertaintyMVS`.
    """
    from umvs.models.aleatoric import AleatoricNet, UncertaintyMVS

    if name not in BACKBONES:
        raise ConfigError("model.name", "one of " + ", ".join(BACKBONES), repr(name))
    module_name, backbone_name, config_name = BACKBONES[name]
    module = importlib.import_module(f"{__name__}.{module_name}")
    backbone_cls, config_cls = getattr(module, backbone_name), getattr(module, config_name)
    if config is None:
        config = config_cls()
    elif isinstance(config, Mapping):
        config = from_dict(config_cls, config, prefix="model.")
    elif not isinstance(config, config_cls):
        raise ConfigError("model.config", f"a {config_cls.__name__} for {name!r}", type(config).__name__)
    return UncertaintyMVS(backbone_cls(config), AleatoricNet())
