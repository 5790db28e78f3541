"""The configs of the losses: plain dataclasses with no torch import, so reading a
config stays light. :class:`PhotometricConfig` is L_pc / L'_pc, :class:`FlowDepthConfig`
L_fc and λ, :class:`SelfTrainingConfig` L_uc, :class:`FlowLossConfig` RGB2Flow's loss.

Example:
    >>> FlowDepthConfig().weight, SemiSupervisedConfig().supervised
    (0.1, SupervisedConfig(smooth_l1_beta=1.0))
    >>> SelfTrainingConfig(xi=1.5)
    Traceback (most recent call last):
    ...
    umvs.errors.ConfigError: config field xi: expected a number in [0, 1), got 1.5
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from umvs.errors import ConfigError

__all__ = [
    "ARFLOW_STAGE1_STEP",
    "SSIM_C1",
    "SSIM_C2",
    "FlowDepthConfig",
    "FlowLossConfig",
    "PhotometricConfig",
    "SelfTrainingConfig",
    "SemiSupervisedConfig",
    "SupervisedConfig",
]

#: SSIM constants for images in [0, 1]: ``(0.01·L)²`` and ``(0.03·L)²`` with ``L = 1``
#: (Wang et al.; MonoDepth, ARFlow, the authors' code).
SSIM_C1 = 0.01**2
SSIM_C2 = 0.03**2

#: ARFlow's KITTI schedule switches to census and forward-backward occlusion at
#: epoch 50 of 1000 iterations ("stage1"); the default step of both switches.
ARFLOW_STAGE1_STEP = 50_000


@dataclass(frozen=True)
class PhotometricConfig:
    """Weights and choices of L_pc / L'_pc (defaults: the authors' code, DESIGN.md)."""

    reconstr_weight: float = 24.0  # authors: 12 * 2
    ssim_weight: float = 6.0
    smooth_weight: float = 0.18
    image_weight: float = 0.5  # share of the image term in the reconstruction error
    gradient_weight: float = 0.5  # share of the x/y image-gradient term
    smooth_l1_beta: float = 1.0  # F.smooth_l1_loss's default, as in the authors' code
    top_k: int = 3  # per pixel, keep the k best source views
    topk_reduction: Literal["sum", "mean"] = "sum"
    ssim_views: int = 2  # SSIM on the first n source views (authors: view < 3)
    ssim_window: int = 3
    ssim_c1: float = SSIM_C1
    ssim_c2: float = SSIM_C2
    smooth_edge_constant: float = 1.0  # weight = exp(-c · mean_c |∇I|)
    # Divide depth by its mean before the smoothness term (Monodepth2). On raw millimetre
    # depth (the authors' loss, False) the term outweighs the image terms on slanted
    # surfaces and stalls training (bench/RESULTS.md).
    smooth_normalise_depth: bool = True
    use_aleatoric: bool = True  # apply Eq. 8 whenever log_var is given
    aleatoric_log_var_weight: float = 1.0  # Eq. 8: ½ log Σ² (authors' code: 0.1)
    downsample_antialias: bool = True  # tent blur before subsampling in downsample_views
    # Score only the reference view's object-mask pixels (batch["masks"], test layout
    # masks/; the stage's dataset then loads them). Off: masks are for scoring only.
    use_object_masks: bool = False

    def __post_init__(self):
        for name in (
            "reconstr_weight",
            "ssim_weight",
            "smooth_weight",
            "image_weight",
            "gradient_weight",
            "smooth_edge_constant",
            "aleatoric_log_var_weight",
        ):
            if not getattr(self, name) >= 0:
                raise ConfigError(name, "a number >= 0", getattr(self, name))
        if not self.smooth_l1_beta > 0:
            raise ConfigError("smooth_l1_beta", "a number > 0", self.smooth_l1_beta)
        if self.top_k < 1:
            raise ConfigError("top_k", "an integer >= 1", self.top_k)
        if self.ssim_views < 0:
            raise ConfigError("ssim_views", "an integer >= 0", self.ssim_views)
        if self.ssim_window < 1 or self.ssim_window % 2 == 0:
            raise ConfigError("ssim_window", "an odd integer >= 1", self.ssim_window)
        if self.topk_reduction not in ("sum", "mean"):
            raise ConfigError("topk_reduction", "'sum' or 'mean'", repr(self.topk_reduction))
        if not (self.ssim_c1 > 0 and self.ssim_c2 > 0):
            raise ConfigError("ssim_c1/ssim_c2", "numbers > 0", (self.ssim_c1, self.ssim_c2))


@dataclass(frozen=True)
class FlowDepthConfig:
    """λ of Eq. 7/9 and the thresholds of the forward-backward check (UnFlow's)."""

    weight: float = 0.1  # λ; the paper's default (the authors' script used 8.0 with its own scaling)
    alpha1: float = 0.01  # relative tolerance of Eq. 5, times |F_1j|² + |F_j1|²
    alpha2: float = 0.5  # absolute tolerance of Eq. 5, in pixels²
    require_inside: bool = True  # also drop pixels whose forward flow leaves the source image

    def __post_init__(self):
        for name in ("weight", "alpha1", "alpha2"):
            if not getattr(self, name) >= 0:
                raise ConfigError(name, "a number >= 0", getattr(self, name))


#: Units of ``U`` in the certainty test ``exp(-U) > ξ`` (Eq. 11), the
#: ``uncertainty_unit`` of :class:`SelfTrainingConfig`.
UNCERTAINTY_UNITS = ("depth", "interval")


def check_uncertainty_unit(unit: object) -> None:
    """Raise the ``uncertainty_unit`` :class:`~umvs.errors.ConfigError` unless ``unit``
    is one of :data:`UNCERTAINTY_UNITS` (post-training's and the label configs' field)."""
    if unit not in UNCERTAINTY_UNITS:
        raise ConfigError("uncertainty_unit", " or ".join(repr(u) for u in UNCERTAINTY_UNITS), repr(unit))


@dataclass(frozen=True)
class SelfTrainingConfig:
    """Threshold and weights of L_uc.

    Attributes:
        xi: ``ξ`` of Eq. 11: a pixel is certain where ``exp(-U) > ξ``.
        uncertainty_unit: what ``U`` is measured in there. ``"depth"``: squared depth
            units, as Eq. 10 gives it (the paper's; at DTU's 2.65 mm planes ξ = 0.3
            keeps σ < 1.1 mm, under half a plane). ``"interval"``: squared depth-plane
            intervals of the sample (``U / depth_interval²``), so that ξ = 0.3 keeps
            σ < 1.1 planes whatever the depth units and the number of planes; the
            paper's ξ = 0.3 at its 2.65 mm planes (σ < 0.41 planes) is ξ = 0.84 here.
        min_texture: pseudo labels supervise only pixels where the clean reference
            image's local contrast (:func:`umvs.texture.local_contrast` at the label's
            resolution: luminance std in [0, 1] units) exceeds this. On a flat patch the
            label is the pre-trained network's extrapolation, which MC-Dropout passes
            share, so ``U`` does not flag it. 0 (the paper's): every certain pixel.
        stage1_weight: weight of the stage-1 loss added to L_uc (the authors' code).
        smooth_l1_beta: in depth units; ``F.smooth_l1_loss``'s default.
    """

    xi: float = 0.3
    uncertainty_unit: str = "depth"
    min_texture: float = 0.0
    stage1_weight: float = 0.1
    smooth_l1_beta: float = 1.0

    def __post_init__(self):
        if not 0 <= self.xi < 1:
            raise ConfigError("xi", "a number in [0, 1)", self.xi)
        check_uncertainty_unit(self.uncertainty_unit)
        if not 0 <= self.min_texture < 1:
            raise ConfigError("min_texture", "a number in [0, 1)", self.min_texture)
        if not self.stage1_weight >= 0:
            raise ConfigError("stage1_weight", "a number >= 0", self.stage1_weight)
        if not self.smooth_l1_beta > 0:
            raise ConfigError("smooth_l1_beta", "a number > 0", self.smooth_l1_beta)


@dataclass(frozen=True)
class SupervisedConfig:
    """The supervised baseline's loss."""

    smooth_l1_beta: float = 1.0  # in depth units; MVSNet uses F.smooth_l1_loss's default

    def __post_init__(self):
        if not self.smooth_l1_beta > 0:
            raise ConfigError("smooth_l1_beta", "a number > 0", self.smooth_l1_beta)


@dataclass(frozen=True)
class SemiSupervisedConfig:
    """Ground truth on ``labeled_fraction`` of the scenes, self-supervision elsewhere."""

    labeled_fraction: float = 0.1
    supervised_weight: float = 1.0
    self_supervised_weight: float = 1.0
    self_supervised_on_labeled: bool = False  # also apply Eq. 7/9 to the labelled samples
    seed: int = 0  # for select_labeled_scenes
    supervised: SupervisedConfig = field(default_factory=SupervisedConfig)

    def __post_init__(self):
        if not 0 <= self.labeled_fraction <= 1:
            raise ConfigError("labeled_fraction", "a number in [0, 1]", self.labeled_fraction)
        for name in ("supervised_weight", "self_supervised_weight"):
            if not getattr(self, name) >= 0:
                raise ConfigError(name, "a number >= 0", getattr(self, name))


@dataclass(frozen=True)
class FlowLossConfig:
    """Weights of the unsupervised flow loss; the defaults are ARFlow's (KITTI raw).

    Attributes:
        w_census: photometric weight of the census loss from ``census_from_step`` on
            (L1 and SSIM are then off, as in ARFlow's stage 1); None = never.
        edge_constant: ``α`` of the edge-aware weights ``exp(-α·|∇I|)``.
        occlusion: mask occluded pixels (forward-backward check) out of the photometric term.
        occlusion_alpha1, occlusion_alpha2: the check's relative and absolute thresholds.
        level_weights: photometric weight per output level, finest first (a level
            under 3 pixels high or wide has none: :data:`~umvs.losses.flow_unsup.PHOTOMETRIC_MIN_SIZE`).
        smooth_level_weights: smoothness weight per output level, finest first.
        with_backward: also score the backward flow (image 2 from image 1) and average.
    """

    w_l1: float = 0.15
    w_ssim: float = 0.85
    w_census: float = 1.0
    census_from_step: int | None = ARFLOW_STAGE1_STEP
    smoothness_order: int = 2
    w_smooth: float = 75.0
    edge_constant: float = 10.0
    occlusion: bool = True
    occlusion_from_step: int = ARFLOW_STAGE1_STEP
    occlusion_alpha1: float = 0.01
    occlusion_alpha2: float = 0.5
    level_weights: tuple[float, ...] = (1.0, 1.0, 1.0, 1.0, 0.0)
    smooth_level_weights: tuple[float, ...] = (1.0, 0.0, 0.0, 0.0, 0.0)
    with_backward: bool = True

    def __post_init__(self):
        if self.smoothness_order not in (1, 2):
            raise ConfigError("smoothness_order", "1 or 2", self.smoothness_order)
        for name in ("w_l1", "w_ssim", "w_census", "w_smooth", "edge_constant", "occlusion_alpha1", "occlusion_alpha2"):
            if getattr(self, name) < 0:
                raise ConfigError(name, "a non-negative number", getattr(self, name))
        for name in ("level_weights", "smooth_level_weights"):
            weights = getattr(self, name)
            if len(weights) == 0 or any(w < 0 for w in weights):
                raise ConfigError(name, "a non-empty list of non-negative weights, one per output level", list(weights))
