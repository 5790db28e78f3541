"""The configs of the data pipeline: :class:`DatasetConfig` and :class:`AugmentConfig`.
Plain dataclasses with no torch or OpenCV import, so reading a config stays light.

Example:
    >>> from umvs.config import replace
    >>> config = DatasetConfig(root="/data/dtu", layout="dtu_train", light="random")
    >>> config.stage_scale_values()
    (0.25,)
    >>> replace(config, num_stages=3).stage_scale_values()
    (0.25, 0.5, 1.0)
    >>> Path(dtu_scan_list("val")).name
    'val.txt'
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

from umvs.errors import ConfigError
from umvs.io.layouts import DTU_NUM_LIGHTS, DTU_STANDARD_LIGHT

__all__ = [
    "CASCADE_STAGE_SCALES",
    "DEPTH_SCALE",
    "DTU_LISTS",
    "DTU_SPLITS",
    "AugmentConfig",
    "DatasetConfig",
    "dtu_scan_list",
]

#: MVSNet regresses depth at 1/4 of the image; ``depth_gt`` is given at this scale.
DEPTH_SCALE = 0.25
#: CasMVSNet's three stages, coarse to fine, as fractions of the image size.
CASCADE_STAGE_SCALES = (0.25, 0.5, 1.0)
#: MVSNet's DTU split (``lists/dtu/{train,val,test}.txt`` of MVSNet_pytorch): 79
#: training, 18 validation and 22 evaluation scans.
DTU_LISTS = Path(__file__).resolve().parent / "lists" / "dtu"
DTU_SPLITS = ("train", "val", "test")


def _require(ok: bool, field: str, expected: str, got) -> None:
    if not ok:
        raise ConfigError(field, expected, got)


@dataclasses.dataclass(frozen=True)
class DatasetConfig:
    """What a :class:`~umvs.data.datasets.MVSDataset` reads and how.

    Attributes:
        layout: ``"dtu_train"`` (MVSNet's DTU training set) or ``"test"``.
        scans: scan (scene) names to use; ``None``: every scan found (or ``scan_list``).
        scan_list: a text file with one scan name a line (``#`` starts a comment),
            e.g. MVSNet's ``lists/dtu/train.txt``; exclusive with ``scans``.
        num_views: the reference plus ``num_views - 1`` source views (7 for training
            as in the paper, 5 for testing).
        interval_scale: multiplies the cam file's depth interval (1.06 is MVSNet's DTU
            training value; 1.0 uses the cam files as they are).
        light: ``"random"`` -- a light drawn per item and epoch from those on disk
            (training); ``"all"`` -- every light is its own item (MVSNet's enumeration);
            an int -- that light for every item (3 is DTU's standard light). The test
            layout has one image per view and ignores this field.
        num_stages: 1 (MVSNet) or more (cascade, 3 for CasMVSNet).
        stage_scales: image fractions of the stages, coarse to fine; ``None``: (0.25,)
            for one stage, (0.25, 0.5, 1.0) for three.
        max_size: ``(max_width, max_height)``: larger images are shrunk to fit, keeping
            their aspect ratio (exclusive with ``resize_to``).
        divisible_by: without ``resize_to``, both sides are then reduced to a multiple
            of this (the network's total stride; 1 turns it off).
        repeat_sources: when ``pair.txt`` lists fewer than ``num_views - 1`` sources for
            a reference, reuse them cyclically instead of raising.
        load_masks: give samples the views' object masks (test layout ``masks/``;
            for ``loss.photometric.use_object_masks``, which sets it).
        seed: seeds the per-item light draw with ``(seed, epoch, index)``.
    """

    root: str = ""
    layout: Literal["dtu_train", "test"] = "dtu_train"
    scans: tuple[str, ...] | None = None
    scan_list: str | None = None
    num_views: int = 7
    num_depths: int = 192
    interval_scale: float = 1.0
    light: Literal["random", "all"] | int = DTU_STANDARD_LIGHT
    load_gt: bool = True
    num_stages: int = 1
    stage_scales: tuple[float, ...] | None = None
    resize_to: tuple[int, int] | None = None
    max_size: tuple[int, int] | None = None
    divisible_by: int = 32
    repeat_sources: bool = False
    load_masks: bool = False
    seed: int = 0

    def __post_init__(self):
        _require(self.layout in ("dtu_train", "test"), "layout", "'dtu_train' or 'test'", self.layout)
        _require(self.num_views >= 2, "num_views", "an integer >= 2 (a reference and a source)", self.num_views)
        _require(self.num_depths >= 2, "num_depths", "an integer >= 2", self.num_depths)
        _require(self.interval_scale > 0, "interval_scale", "a positive number", self.interval_scale)
        light_ok = self.light in ("random", "all") or (
            isinstance(self.light, int) and not isinstance(self.light, bool) and 0 <= self.light < DTU_NUM_LIGHTS
        )
        _require(light_ok, "light", f"'random', 'all' or a light index 0..{DTU_NUM_LIGHTS - 1}", repr(self.light))
        _require(self.num_stages >= 1, "num_stages", "an integer >= 1", self.num_stages)
        if self.stage_scales is None:
            _require(self.num_stages in (1, 3), "stage_scales", "a list of scales for num_stages other than 1 or 3", None)
        else:
            _require(
                len(self.stage_scales) == self.num_stages, "stage_scales", f"{self.num_stages} scales (num_stages)", list(self.stage_scales)
            )
            _require(all(0 < s <= 1 for s in self.stage_scales), "stage_scales", "scales in (0, 1]", list(self.stage_scales))
        _require(self.divisible_by >= 1, "divisible_by", "an integer >= 1", self.divisible_by)
        _require(self.scans is None or self.scan_list is None, "scan_list", "scans or scan_list, not both", self.scan_list)
        _require(self.resize_to is None or self.max_size is None, "max_size", "resize_to or max_size, not both", self.max_size)
        if self.resize_to is not None:
            width, height = self.resize_to
            ok = width > 0 and height > 0 and width % self.divisible_by == 0 and height % self.divisible_by == 0
            _require(ok, "resize_to", f"positive (width, height) divisible by divisible_by={self.divisible_by}", list(self.resize_to))
        if self.max_size is not None:
            _require(min(self.max_size) >= self.divisible_by, "max_size", f"sides >= divisible_by={self.divisible_by}", list(self.max_size))
        _require(self.seed >= 0, "seed", "a non-negative integer", self.seed)

    def stage_scale_values(self) -> tuple[float, ...]:
        """The stage scales in use, coarse to fine."""
        if self.stage_scales is not None:
            return tuple(float(s) for s in self.stage_scales)
        return (DEPTH_SCALE,) if self.num_stages == 1 else CASCADE_STAGE_SCALES


def dtu_scan_list(split: str) -> str:
    """The shipped scan list of MVSNet's DTU ``split`` (``train``, ``val``, ``test``)."""
    if split not in DTU_SPLITS:
        raise ConfigError("split", "one of " + ", ".join(DTU_SPLITS), repr(split))
    return str(DTU_LISTS / f"{split}.txt")


@dataclass(frozen=True)
class AugmentConfig:
    """Ranges of the photometric augmentations; a zero range disables an op."""

    brightness: float = 0.4  # factor drawn from [1 - b, 1 + b]
    contrast: float = 0.4  # factor drawn from [1 - c, 1 + c], around the mean grey
    saturation: float = 0.4  # factor drawn from [1 - s, 1 + s], around the pixel's grey
    gamma_range: tuple[float, float] = (0.8, 1.25)  # I ** gamma, gamma uniform in the range
    noise_std: float = 0.02  # additive Gaussian noise, in [0, 1] intensity units
    mask_probability: float = 0.5  # chance that a view gets a masked rectangle
    mask_size_range: tuple[float, float] = (0.1, 0.3)  # rectangle side as a share of H (and of W)
    mask_fill: float = 0.0
    augment_reference: bool = True  # False: view 0 is left as it is
    seed: int = 0

    def __post_init__(self):
        for name in ("brightness", "contrast", "saturation"):
            if not 0 <= getattr(self, name) <= 1:
                raise ConfigError(name, "a number in [0, 1]", getattr(self, name))
        low, high = self.gamma_range
        if not 0 < low <= high:
            raise ConfigError("gamma_range", "0 < low <= high", self.gamma_range)
        if not self.noise_std >= 0:
            raise ConfigError("noise_std", "a number >= 0", self.noise_std)
        if not 0 <= self.mask_probability <= 1:
            raise ConfigError("mask_probability", "a number in [0, 1]", self.mask_probability)
        low, high = self.mask_size_range
        if not 0 <= low <= high <= 1:
            raise ConfigError("mask_size_range", "0 <= low <= high <= 1", self.mask_size_range)
        if self.seed < 0:
            raise ConfigError("seed", "an integer >= 0", self.seed)
