"""Depth supervision of U-MVS and its references.

* :mod:`~umvs.losses.photometric` — L_pc (Eq. 3) and L'_pc (Eq. 8);
* :mod:`~umvs.losses.flow_depth` — L_fc (Eq. 4-6) with the forward-backward occlusion mask;
* :mod:`~umvs.losses.combined` — L_ssp / L'_ssp (Eq. 7, 9);
* :mod:`~umvs.losses.self_training` — the uncertainty mask and L_uc (Eq. 11-12);
* :mod:`~umvs.losses.supervised` — the supervised baseline and the semi-supervised mix.

The unsupervised optical-flow losses of RGB2Flow live in ``umvs.losses.flow_unsup``; the
configs of every loss in :mod:`~umvs.losses.config` (no torch). The names below are
imported from their submodules on first use, so that importing a config does not load
torch.
"""

from __future__ import annotations

from umvs.lazy import lazy_exports

_EXPORTS = {
    "FlowDepthConfig": "config",
    "PhotometricConfig": "config",
    "SelfTrainingConfig": "config",
    "SemiSupervisedConfig": "config",
    "SupervisedConfig": "config",
    "self_supervised_loss": "combined",
    "flow_depth_loss": "flow_depth",
    "forward_backward_occlusion": "occlusion",
    "downsample_views": "photometric",
    "edge_aware_smoothness": "photometric",
    "photometric_loss": "photometric",
    "uncertainty_loss": "self_training",
    "uncertainty_mask": "self_training",
    "select_labeled_scenes": "supervised",
    "semi_supervised_loss": "supervised",
    "supervised_loss": "supervised",
}

__all__ = [
    "FlowDepthConfig",
    "PhotometricConfig",
    "SelfTrainingConfig",
    "SemiSupervisedConfig",
    "SupervisedConfig",
    "downsample_views",
    "edge_aware_smoothness",
    "flow_depth_loss",
    "forward_backward_occlusion",
    "photometric_loss",
    "select_labeled_scenes",
    "self_supervised_loss",
    "semi_supervised_loss",
    "supervised_loss",
    "uncertainty_loss",
    "uncertainty_mask",
]


__getattr__, __dir__ = lazy_exports(__name__, _EXPORTS, globals())
