"""What the synthetic generator builds: :class:`SyntheticConfig`, the lights and the
named synthetic-data presets (how to train on one is :func:`umvs.train.config.preset`)."""

from __future__ import annotations

import dataclasses
from typing import Any, Literal

from umvs.config import replace
from umvs.errors import ConfigError

#: Depth maps at 1/4 of the training images, as MVSNet's DTU training set has them.
DEPTH_DOWNSCALE = 4


# --------------------------------------------------------------------------- lights


@dataclasses.dataclass(frozen=True)
class Light:
    """One lighting condition: ambient plus one directional light.

    ``direction`` points from the surface towards the light, in the world frame, or in
    the camera frame for a light mounted on the camera rig (it moves with the view, so
    its shadows differ between views). ``radiance = albedo * (ambient + diffuse *
    max(0, n.l) * unshadowed) + specular * max(0, r.v)^shininess``, times ``color *
    gain``, clipped to [0, 1].
    """

    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    gain: float = 1.0
    direction: tuple[float, float, float] = (0.3, -0.4, 0.87)
    frame: Literal["world", "camera"] = "world"
    ambient: float = 0.4
    diffuse: float = 0.6
    shadows: bool = False
    specular: float = 0.0
    shininess: float = 30.0


#: The lighting conditions by name.
LIGHTS: dict[str, Light] = {
    "neutral": Light(),
    "bright": Light(gain=1.35),
    "dark": Light(gain=0.6),
    "warm": Light(color=(1.15, 0.95, 0.72)),
    "cool": Light(color=(0.78, 0.95, 1.2)),
    # low, from the upper left of the camera: long shadows that move with the view
    "shadow": Light(direction=(-0.75, -0.45, -0.5), frame="camera", ambient=0.2, diffuse=0.95, shadows=True),
    "specular": Light(ambient=0.35, diffuse=0.55, specular=0.8, shininess=25.0),
}

#: Seven lights like DTU's; index 3 is the neutral one, as DTU's test images use light 3.
DTU_LIGHTS = ("bright", "cool", "dark", "neutral", "warm", "shadow", "specular")


# --------------------------------------------------------------------------- config


@dataclasses.dataclass(frozen=True)
class SyntheticConfig:
    """What :func:`generate` builds. Lengths in mm, angles in degrees, sizes (width, height).

    Attributes:
        num_scenes: training scans ``scan1..`` (in ``dtu_train``, ``test`` and ``eval``).
        num_holdout_scenes: further scans only in ``test`` and ``eval`` (never trained on).
        objects_per_scene: objects on the ground (with >= 4, one of each kind).
        num_views: camera positions, spread over the rings of ``elevations_deg``.
        azimuth_span_deg: the arc each ring covers (360: a full ring).
        train_size: training images (``Rectified``); depth maps are 1/4 of it.
        supersample: rays per pixel side for the images (anti-aliasing); depth always
            comes from the ray through the pixel centre.
        lights: names of :data:`LIGHTS`, one training image per light (light index = position).
        test_light: the index in ``lights`` of the test images' light.
        depth_margin: relative margin around the visible depths of all views.
        ground_half_size_mm: the ground is the square ``|x|, |y| <= this``.
        texture_wavelength_mm: range of the texture's sinusoid wavelengths, drawn
            log-uniformly (equal energy per octave, as in natural images); up to half
            the ground so coarse images keep texture for the flow loss
            (bench/RESULTS.md, "Flow training").
        covisibility_rel_tol: depths agree (co-visibility) within this fraction.
        covisibility_stride: pixel stride of the 1/4-resolution depth used for pair.txt.
        eval_point_spacing_mm: about one stl point per spacing^2 of surface.
        plane_height_mm: height of DTU's Plane above the ground (points on the ground
            are below it, so completeness counts the objects, as DTU excludes its table).
    """

    seed: int = 0
    num_scenes: int = 3
    num_holdout_scenes: int = 1
    scan_prefix: str = "scan"
    objects_per_scene: int = 4
    num_views: int = 12
    elevations_deg: tuple[float, ...] = (30.0, 42.0)
    azimuth_span_deg: float = 120.0
    camera_distance_mm: float = 600.0
    look_at_mm: tuple[float, float, float] = (0.0, 0.0, 30.0)
    fov_deg: float = 30.0
    train_size: tuple[int, int] = (160, 128)
    test_size: tuple[int, int] = (160, 128)
    supersample: int = 2
    lights: tuple[str, ...] = DTU_LIGHTS
    test_light: int = 3
    test_image_ext: Literal[".jpg", ".png"] = ".jpg"
    jpeg_quality: int = 98
    num_depths: int = 48
    depth_margin: float = 0.02
    num_sources: int = 10
    ground_half_size_mm: float = 200.0
    object_spread_mm: float = 100.0
    texture_wavelength_mm: tuple[float, float] = (6.0, 160.0)
    covisibility_rel_tol: float = 0.01
    covisibility_stride: int = 2
    eval_point_spacing_mm: float = 1.5
    obs_mask_resolution_mm: float = 2.0
    obs_mask_dilation: int = 1
    plane_height_mm: float = 1.0

    def __post_init__(self):
        _validate(self)

    @property
    def num_lights(self) -> int:
        return len(self.lights)

    @property
    def train_scans(self) -> list[str]:
        return [f"{self.scan_prefix}{n}" for n in range(1, self.num_scenes + 1)]

    @property
    def holdout_scans(self) -> list[str]:
        first = self.num_scenes + 1
        return [f"{self.scan_prefix}{n}" for n in range(first, first + self.num_holdout_scenes)]

    @property
    def scans(self) -> list[str]:
        """Every scan, training ones first; scene index ``i`` is ``scans[i]``."""
        return self.train_scans + self.holdout_scans


def _validate(config: SyntheticConfig) -> None:
    def need(ok: bool, field: str, expected: str, got: Any) -> None:
        if not ok:
            raise ConfigError(field, expected, repr(got))

    need(config.num_scenes >= 1, "num_scenes", "at least 1", config.num_scenes)
    need(config.num_holdout_scenes >= 0, "num_holdout_scenes", "0 or more", config.num_holdout_scenes)
    need(config.objects_per_scene >= 1, "objects_per_scene", "at least 1", config.objects_per_scene)
    need(config.num_views >= 2, "num_views", "at least 2", config.num_views)
    need(len(config.elevations_deg) >= 1, "elevations_deg", "at least one ring", config.elevations_deg)
    need(len(config.elevations_deg) <= config.num_views, "elevations_deg", "no more rings than num_views", config.elevations_deg)
    need(all(0.0 < e < 89.0 for e in config.elevations_deg), "elevations_deg", "angles in (0, 89) degrees", config.elevations_deg)
    need(0.0 < config.fov_deg < 150.0, "fov_deg", "a field of view in (0, 150) degrees", config.fov_deg)
    for field in ("train_size", "test_size"):
        size = getattr(config, field)
        need(
            len(size) == 2 and all(s >= DEPTH_DOWNSCALE and s % DEPTH_DOWNSCALE == 0 for s in size),
            field,
            f"(width, height), both multiples of {DEPTH_DOWNSCALE}",
            size,
        )
    need(config.supersample >= 1, "supersample", "at least 1", config.supersample)
    need(len(config.lights) >= 1 and all(n in LIGHTS for n in config.lights), "lights", "names among " + ", ".join(LIGHTS), config.lights)
    need(
        0 <= config.test_light < len(config.lights), "test_light", f"an index into lights (0..{len(config.lights) - 1})", config.test_light
    )
    need(1 <= config.jpeg_quality <= 100, "jpeg_quality", "1..100", config.jpeg_quality)
    need(config.num_depths >= 2, "num_depths", "at least 2", config.num_depths)
    need(config.num_sources >= 1, "num_sources", "at least 1", config.num_sources)
    need(config.camera_distance_mm > config.object_spread_mm, "camera_distance_mm", "more than object_spread_mm", config.camera_distance_mm)
    need(
        config.ground_half_size_mm > config.object_spread_mm,
        "ground_half_size_mm",
        "more than object_spread_mm",
        config.ground_half_size_mm,
    )
    low, high = config.texture_wavelength_mm
    need(0 < low <= high, "texture_wavelength_mm", "(low, high) with 0 < low <= high", config.texture_wavelength_mm)
    for field in ("covisibility_rel_tol", "eval_point_spacing_mm", "obs_mask_resolution_mm", "camera_distance_mm"):
        need(getattr(config, field) > 0, field, "a positive number", getattr(config, field))
    need(config.covisibility_stride >= 1, "covisibility_stride", "at least 1", config.covisibility_stride)
    need(config.obs_mask_dilation >= 0, "obs_mask_dilation", "0 or more", config.obs_mask_dilation)
    need(
        bool(config.scan_prefix) and not any(c.isdigit() for c in config.scan_prefix),
        "scan_prefix",
        "a name without digits",
        config.scan_prefix,
    )


# --------------------------------------------------------------------------- presets


#: Very fast tests: 2 scans, 5 views, 96x64 (1/4: 24x16, divisible by 8 for a 3-level
#: cost-volume U-Net), 3 lights.
micro = SyntheticConfig(
    num_scenes=2,
    num_holdout_scenes=0,
    num_views=5,
    elevations_deg=(35.0,),
    azimuth_span_deg=60.0,
    train_size=(96, 64),
    test_size=(96, 64),
    supersample=1,
    lights=("neutral", "shadow", "specular"),
    test_light=0,
    num_depths=32,
    texture_wavelength_mm=(10.0, 50.0),
    eval_point_spacing_mm=3.0,
    obs_mask_resolution_mm=4.0,
)

#: The CPU default: 3 training scans + 1 held out, 12 views, 160x128, DTU's 7 lights.
default = SyntheticConfig()

#: DTU's sizes: 49 views on 7 rings, 640x512 training and 1600x1200 test images, 192 planes.
dtu_like = SyntheticConfig(
    num_scenes=12,
    num_holdout_scenes=4,
    num_views=49,
    elevations_deg=(25.0, 30.0, 35.0, 40.0, 45.0, 50.0, 55.0),
    azimuth_span_deg=90.0,
    train_size=(640, 512),
    test_size=(1600, 1200),
    supersample=1,
    num_depths=192,
    texture_wavelength_mm=(2.5, 40.0),
    covisibility_stride=4,
    eval_point_spacing_mm=0.4,
    obs_mask_resolution_mm=1.0,
)

#: Synthetic-data presets by name (for the CLI).
PRESETS: dict[str, SyntheticConfig] = {"micro": micro, "default": default, "dtu_like": dtu_like}


def preset(name: str, **overrides: Any) -> SyntheticConfig:
    """The synthetic-data preset ``name`` with ``overrides`` applied (``None`` values are
    ignored, so unset CLI options keep the preset's values).

    Example:
        >>> preset("micro", seed=3, num_scenes=None).seed
        3
    """
    if name not in PRESETS:
        raise ConfigError("preset", "one of " + ", ".join(PRESETS), repr(name))
    changes = {key: value for key, value in overrides.items() if value is not None}
    return replace(PRESETS[name], **changes) if changes else PRESETS[name]
