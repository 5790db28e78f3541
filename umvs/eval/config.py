"""Settings of the evaluation that a YAML config names: plain dataclasses, no torch or
open3d, so that loading a job config does not import them.

Example:
    >>> FusionConfig(min_consistent_views=2).num_sources
    10
"""

from __future__ import annotations

import dataclasses

from umvs.errors import ConfigError

__all__ = ["FusionConfig"]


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
        progress: show a tqdm bar over the views (a log line per view is always written at INFO).
    """

    num_sources: int = 10
    min_consistent_views: int = 3
    max_reproj_error_px: float = 1.0
    max_rel_depth_diff: float = 0.01
    confidence_threshold: float = 0.8
    min_certainty: float = 0.0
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
