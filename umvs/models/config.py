"""The configs of the networks, and the constants their checks and the resolution
contract read: plain dataclasses, no torch, so that reading a training or pipeline
config does not import it.

* :class:`MVSNetConfig` (:mod:`umvs.models.mvsnet`), :class:`CasMVSNetConfig`
  (:mod:`umvs.models.casmvsnet`), :class:`PWCLiteConfig` (RGB2Flow,
  :mod:`umvs.models.pwcnet`); the model modules import them from here.
* :data:`STAGE_SCALES` / :func:`stage_scales`: the resolution of each backbone's depth
  outputs (:mod:`umvs.models.outputs`), known by name without building a model.

Example:
    >>> stage_scales("casmvsnet"), MVSNetConfig(num_depths=32).num_depths
    ((0.25, 0.5, 1.0), 32)
    >>> MVSNetConfig(num_depths=12)
    Traceback (most recent call last):
    ...
    umvs.errors.ConfigError: config field num_depths: expected a positive multiple of 8, got 12
"""

from __future__ import annotations

from dataclasses import dataclass

from umvs.errors import ConfigError

__all__ = [
    "CASMVSNET_STAGES",
    "CASMVSNET_STAGE_STRIDES",
    "MVSNET_FEATURE_STRIDE",
    "STAGE_SCALES",
    "UNET_STRIDE",
    "CasMVSNetConfig",
    "MVSNetConfig",
    "PWCLiteConfig",
    "stage_scales",
]

#: The 3D U-Net halves depth, height and width three times (Conv_1, Conv_3, Conv_5).
UNET_STRIDE = 8

#: MVSNet's FeatureNet: two stride-2 convolutions put features at ¼ of the image resolution.
MVSNET_FEATURE_STRIDE = 4

#: CasMVSNet's stage names and their feature strides (¼, ½, full resolution).
CASMVSNET_STAGES = ("stage1", "stage2", "stage3")
CASMVSNET_STAGE_STRIDES = (4, 2, 1)

#: The resolution contract (:mod:`umvs.models.outputs`): the scales of each backbone's
#: depth outputs relative to the input image, coarse to fine.
STAGE_SCALES: dict[str, tuple[float, ...]] = {
    "mvsnet": (1.0 / MVSNET_FEATURE_STRIDE,),
    "casmvsnet": tuple(1.0 / stride for stride in CASMVSNET_STAGE_STRIDES),
}


def stage_scales(name: str) -> tuple[float, ...]:
    """The scales of backbone ``name``'s depth outputs, coarse to fine."""
    if name not in STAGE_SCALES:
        raise ConfigError("model.name", "one of " + ", ".join(STAGE_SCALES), repr(name))
    return STAGE_SCALES[name]


@dataclass(frozen=True)
class MVSNetConfig:
    """MVSNet as U-MVS trains it (defaults: the paper / MVSNet_pytorch)."""

    #: depth hypotheses the data pipeline samples (forward accepts any D divisible by 8).
    num_depths: int = 192
    #: channels of FeatureNet's output (32 in MVSNet; inner widths are ¼, ½ of it).
    feature_channels: int = 32
    #: base width of the 3D U-Net (8, 16, 32, 64 channels at its four scales).
    unet_base_channels: int = 8
    #: MC-Dropout rate of Drop_6 / Drop_7 (paper's table: 0.5).
    dropout_rate: float = 0.5
    #: the authors' code has one more dropout after the ¼-scale encoder (conv4).
    extra_dropout_quarter: bool = False
    #: MVSNet's depth refinement network (off in U-MVS and MVSNet_pytorch training).
    refine: bool = False
    #: forward() checks depth hypotheses are positive and increasing (one device sync).
    validate_inputs: bool = True

    def __post_init__(self):
        if self.num_depths < UNET_STRIDE or self.num_depths % UNET_STRIDE:
            raise ConfigError("num_depths", f"a positive multiple of {UNET_STRIDE}", self.num_depths)
        if self.feature_channels < 4 or self.feature_channels % 4:
            raise ConfigError("feature_channels", "a positive multiple of 4", self.feature_channels)
        if self.unet_base_channels < 1:
            raise ConfigError("unet_base_channels", "a positive integer", self.unet_base_channels)
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ConfigError("dropout_rate", "a number in [0, 1)", self.dropout_rate)


@dataclass(frozen=True)
class CasMVSNetConfig:
    """CasMVSNet as U-MVS trains it (defaults: the paper / cascade-stereo)."""

    #: hypotheses per stage (coarse to fine).
    ndepths: tuple[int, ...] = (48, 32, 8)
    #: hypothesis spacing of each stage in units of the input interval. Stage 1 spans
    #: the whole given range (as in cascade-stereo), so its ratio is informational.
    depth_interval_ratios: tuple[float, ...] = (4.0, 2.0, 1.0)
    #: FPN base width: features of 4b, 2b, b channels at ¼, ½, full resolution.
    feature_base_channels: int = 8
    #: base width of each stage's 3D U-Net (cascade-stereo's cr_base_chs).
    stage_channels: tuple[int, ...] = (8, 8, 8)
    #: MC-Dropout rate of stage 1's Drop_6 / Drop_7.
    dropout_rate: float = 0.5
    #: the authors' extra dropout after stage 1's ¼-scale encoder block.
    extra_dropout_quarter: bool = False
    #: forward() checks depth hypotheses are positive and increasing (one device sync).
    validate_inputs: bool = True

    def __post_init__(self):
        for name in ("ndepths", "depth_interval_ratios", "stage_channels"):
            if len(getattr(self, name)) != len(CASMVSNET_STAGES):
                raise ConfigError(name, f"{len(CASMVSNET_STAGES)} values, one per stage", list(getattr(self, name)))
        for count in self.ndepths:
            if count < UNET_STRIDE or count % UNET_STRIDE:
                raise ConfigError("ndepths", f"positive multiples of {UNET_STRIDE}", list(self.ndepths))
        if any(ratio <= 0 for ratio in self.depth_interval_ratios):
            raise ConfigError("depth_interval_ratios", "positive numbers", list(self.depth_interval_ratios))
        if self.feature_base_channels < 1 or any(c < 1 for c in self.stage_channels):
            raise ConfigError("stage_channels", "positive channel counts", list(self.stage_channels))
        if not 0.0 <= self.dropout_rate < 1.0:
            raise ConfigError("dropout_rate", "a number in [0, 1)", self.dropout_rate)


@dataclass(frozen=True)
class PWCLiteConfig:
    """PWC-Lite (ARFlow) hyper-parameters; the defaults are ARFlow's but ``normalize_features``
    (training configs also set ``upsample=False``: :data:`umvs.train.config.TRAIN_FLOW_UPSAMPLED`).

    Attributes:
        pyramid_channels: channels of the feature pyramid's levels, finest (1/2) first;
            level ``l`` (1-based) has stride ``2^l``.
        search_range: maximum displacement of the cost volume, in pixels of each level
            (``(2r+1)²`` correlation channels).
        output_level: index of the last decoded level, counting from the coarsest
            (0 = 1/64); 4 stops at 1/4 resolution for 6 levels.
        upsample: upsample every output flow by the finest decoded level's stride (×4),
            as ARFlow does; False returns the flows at the decoded levels' resolutions.
        dropout: rate of a channel dropout on the cost volume and reduced features that
            enter the flow estimator (not on the flow itself), or None (ARFlow has none).
        normalize_features: centre and scale the two images' features of each level by
            their joint mean and standard deviation before the cost volume (UFlow,
            Jonschkowski et al. 2020; no parameters): ARFlow's raw features drift in
            scale per level and during training (bench/RESULTS.md, "Flow training").
        image_scale: the network runs on the images resized by this factor, in
            training and inference alike (0.5: half the width and height, about a
            quarter of the compute); its flows are brought back to the images' size, in
            their pixels (:func:`umvs.models.pwcnet.full_resolution`). 1: as they are.
    """

    pyramid_channels: tuple[int, ...] = (16, 32, 64, 96, 128, 192)
    search_range: int = 4
    output_level: int = 4
    upsample: bool = True
    dropout: float | None = None
    normalize_features: bool = True
    image_scale: float = 1.0

    def __post_init__(self):
        if not 0.0 < self.image_scale <= 1.0:
            raise ConfigError("image_scale", "a factor in (0, 1]", self.image_scale)
        if len(self.pyramid_channels) < 1 or any(c < 1 for c in self.pyramid_channels):
            raise ConfigError("pyramid_channels", "a non-empty list of positive channel counts", list(self.pyramid_channels))
        if self.search_range < 0:
            raise ConfigError("search_range", "a non-negative integer", self.search_range)
        if not 0 <= self.output_level < len(self.pyramid_channels):
            raise ConfigError("output_level", f"an integer in [0, {len(self.pyramid_channels) - 1}]", self.output_level)
        if self.dropout is not None and not 0.0 <= self.dropout < 1.0:
            raise ConfigError("dropout", "None or a rate in [0, 1)", self.dropout)

    @property
    def output_stride(self) -> int:
        """Stride of the finest decoded level (4 for the defaults)."""
        return 2 ** (len(self.pyramid_channels) - self.output_level)
