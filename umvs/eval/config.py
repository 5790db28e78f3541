"""Evaluation settings: plain dataclasses with no torch or open3d import, so loading a
job config stays light.

Example:
    >>> FusionConfig(min_consistent_views=2).num_sources
    10
    >>> DTUMetricConfig().max_dist
    20.0
"""

from __future__ import annotations

import dataclasses
from typing import Literal

from umvs.errors import ConfigError

__all__ = ["DTU_DOWNSAMPLE_DENSITY", "DTU_MAX_DIST", "DTU_PATCH_MARGIN", "DTUMetricConfig", "FusionConfig"]


@dataclasses.dataclass(frozen=True)
class FusionConfig:
    """Filtering and fusion settings (MVSNet's defaults).

    Attributes:
        num_sources: source views of ``pair.txt`` checked per reference view.
        min_consistent_views: sources a pixel must be consistent with to be kept.
        max_reproj_error_px: ref -> src -> ref reprojection error limit (pixels of the depth map).
        max_rel_depth_diff: relative depth difference limit of the round trip.
        confidence_threshold: keep pixels with confidence above this; 0 disables the
            test (and no confidence maps are needed).
        min_certainty: keep pixels with ``exp(-U)`` above this; 0 disables (no
            uncertainty maps needed).
        max_confidence_drop: the confidence test drops at most this share of a
            reference view's pixels with depth: where ``confidence_threshold`` would
            drop more, that view's threshold is lowered to this quantile of its
            confidences. A model whose confidence is low everywhere (a self-supervised
            one on real photographs: median 0.16) then still keeps its most confident
            pixels, while one whose confidence clears the threshold is unaffected.
            1 (the default): no cap.
        min_texture: keep only pixels whose reference image has a local contrast
            (:func:`umvs.texture.local_contrast` at the depth map's resolution,
            luminance std in [0, 1] units) above this: on a flat patch a photometric
            depth is an extrapolation, not a measurement. Applied after the
            confidence test, so that ``max_confidence_drop``'s share is of every pixel
            with depth. 0 (the default): no test.
        use_object_masks: drop reference depth pixels outside the view's object mask
            (test layout ``masks/``, then needed for every view). Off: masks are for
            scoring only.
    """

    num_sources: int = 10
    min_consistent_views: int = 3
    max_reproj_error_px: float = 1.0
    max_rel_depth_diff: float = 0.01
    confidence_threshold: float = 0.8
    min_certainty: float = 0.0
    max_confidence_drop: float = 1.0
    min_texture: float = 0.0
    use_object_masks: bool = False
    progress: bool = False

    def __post_init__(self):
        if self.num_sources < 1:
            raise ConfigError("num_sources", "an integer >= 1", self.num_sources)
        if self.min_consistent_views < 0:
            raise ConfigError("min_consistent_views", "an integer >= 0", self.min_consistent_views)
        if not self.max_reproj_error_px > 0:
            raise ConfigError("max_reproj_error_px", "a positive number", self.max_reproj_error_px)
        if not self.max_rel_depth_diff > 0:
            raise ConfigError("max_rel_depth_diff", "a positive number", self.max_rel_depth_diff)
        if not 0.0 <= self.confidence_threshold < 1.0:
            raise ConfigError("confidence_threshold", "a number in [0, 1)", self.confidence_threshold)
        if not 0.0 <= self.min_certainty < 1.0:
            raise ConfigError("min_certainty", "a number in [0, 1)", self.min_certainty)
        if not 0.0 < self.max_confidence_drop <= 1.0:
            raise ConfigError("max_confidence_drop", "a number in (0, 1]", self.max_confidence_drop)
        if not 0.0 <= self.min_texture < 1.0:
            raise ConfigError("min_texture", "a number in [0, 1)", self.min_texture)

    @property
    def needs_confidence(self) -> bool:
        """Whether fusion reads confidence maps."""
        return self.confidence_threshold > 0

    @property
    def needs_uncertainty(self) -> bool:
        """Whether fusion reads uncertainty maps."""
        return self.min_certainty > 0


#: DTU's thinning radius of the estimated cloud (mm).
DTU_DOWNSAMPLE_DENSITY = 0.2
#: Distances at or beyond this (mm) are outliers, left out of DTU's means.
DTU_MAX_DIST = 20.0
#: The Python port's margin (mm) around ``BB`` of the estimated points used for completeness.
DTU_PATCH_MARGIN = 60.0


@dataclasses.dataclass(frozen=True)
class DTUMetricConfig:
    """How :func:`~umvs.eval.pointcloud.dtu_metrics` evaluates a cloud (DTU's defaults).

    Attributes:
        downsample_density: thinning spacing of the estimated cloud (scene units).
        max_dist: distances below this count in the means.
        bbox_margin: margin around ``BB`` of the estimated points matched for completeness.
    """

    downsample_density: float = DTU_DOWNSAMPLE_DENSITY
    downsample: Literal["radius", "voxel", "none"] = "radius"
    max_dist: float = DTU_MAX_DIST
    bbox_margin: float = DTU_PATCH_MARGIN
    stl_in_obs_mask: bool = False
    seed: int = 0

    def __post_init__(self):
        if not self.downsample_density > 0:
            raise ConfigError("downsample_density", "a positive number", self.downsample_density)
        if self.downsample not in ("radius", "voxel", "none"):
            raise ConfigError("downsample", "'radius', 'voxel' or 'none'", repr(self.downsample))
        if not self.max_dist > 0:
            raise ConfigError("max_dist", "a positive number", self.max_dist)
        if not self.bbox_margin >= 0:
            raise ConfigError("bbox_margin", "a number >= 0", self.bbox_margin)
