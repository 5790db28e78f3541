"""Depth supervision of U-MVS and its references.

* :mod:`~umvs.losses.photometric` — L_pc (Eq. 3) and L'_pc (Eq. 8);
* :mod:`~umvs.losses.flow_depth` — L_fc (Eq. 4-6) with the forward-backward occlusion mask;
* :mod:`~umvs.losses.combined` — L_ssp / L'_ssp (Eq. 7, 9);
* :mod:`~umvs.losses.self_training` — the uncertainty mask and L_uc (Eq. 11-12);
* :mod:`~umvs.losses.supervised` — the supervised baseline and the semi-supervised mix.

The unsupervised optical-flow losses of RGB2Flow live in ``umvs.losses.flow_unsup``.
"""

from umvs.losses.combined import self_supervised_loss
from umvs.losses.flow_depth import FlowDepthConfig, flow_depth_loss
from umvs.losses.occlusion import forward_backward_occlusion
from umvs.losses.photometric import PhotometricConfig, downsample_views, edge_aware_smoothness, photometric_loss
from umvs.losses.self_training import SelfTrainingConfig, uncertainty_loss, uncertainty_mask
from umvs.losses.supervised import (
    SemiSupervisedConfig,
    SupervisedConfig,
    select_labeled_scenes,
    semi_supervised_loss,
    supervised_loss,
)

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
