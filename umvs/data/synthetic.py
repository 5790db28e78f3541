"""Synthetic DTU-layout scenes with exact ground truth: the embedded default dataset.

Each scene ("scan") is a few textured objects -- boxes, spheres, tori and displaced
height-field mounds -- on a textured square ground, in front of a dark, textureless
background (the paper's *invalid supervision in background*). The cameras sit on rings
of a dome and look at the scene centre; every scan uses the same positions, as DTU's
robot does. Every view is rendered under several lights like DTU's seven: brightness
and colour changes, one low light mounted on the camera rig whose cast shadows move
from view to view, and one with view-dependent Phong highlights -- so photometric
consistency genuinely fails in places (the paper's *ambiguous supervision in
foreground*).

Rendering is CPU ray casting with open3d. The ray of pixel ``(u, v)`` (pixel centres on
integer coordinates) starts at the camera centre with direction ``R^T K^{-1} [u, v, 1]``;
with that unnormalised direction open3d's hit distance *is* the camera-frame depth
``z``, so depth maps are exact up to float32 and the tessellation (meshes stay within
``TESSELLATION_TOLERANCE_MM`` of the analytic surfaces of :class:`Primitive`). Depth at
1/4 resolution is the full-resolution depth subsampled ``[::4, ::4]``, exactly, with
``K`` scaled by 1/4 (the project's convention). Textures are functions of the 3-D hit
point, so a surface point has the same albedo in every view.

:func:`generate` writes, under one output folder (built aside, then renamed)::

    dtu_train/   MVSNet's DTU training layout (umvs.io.layouts.DTUTrainLayout)
    test/        the DTU test layout plus ground truth (TestLayout.gt_depth / gt_mask)
    eval/        DTU's evaluation inputs: stl points, ObsMask, Plane (DTUEvalLayout)
    synthetic.json   the config and a summary

World frame: z up, the ground at ``z = 0``; lengths in millimetres, like DTU.

Example:
    >>> scene = make_scene(micro, 0)
    >>> scene.primitives[0].kind
    'ground'
    >>> camera = make_cameras(micro, 96, 64)[0]
    >>> view = render_view(scene, camera, 96, 64, "neutral")
    >>> view["image"].shape, view["depth"].shape, bool(view["depth"].max() > 300)
    ((64, 96, 3), (64, 96), True)
"""

from __future__ import annotations

import colorsys
import dataclasses
import json
import math
import time
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np
import scipy.ndimage
from tqdm import tqdm

from umvs.config import replace, to_dict
from umvs.errors import ConfigError, DatasetFormatError
from umvs.io.atomic import atomic_dir, atomic_path, atomic_write_text
from umvs.io.cams import Camera, write_cam
from umvs.io.dtu_eval import DTUEvalLayout, ObsMask, write_obs_mask, write_plane, write_stl
from umvs.io.images import write_image, write_mask
from umvs.io.layouts import DTUTrainLayout, TestLayout, scan_number
from umvs.io.pairs import write_pairs
from umvs.io.pfm import write_pfm
from umvs.io.view_selection import scores_from_points, select_views

#: Colour where a ray hits nothing: near-black and textureless, like DTU's background
#: (the paper's "invalid supervision in background").
BACKGROUND_RGB = (0.02, 0.02, 0.025)

#: Largest gap (mm) allowed between a sphere/torus mesh and its analytic surface.
TESSELLATION_TOLERANCE_MM = 0.05

#: Grid spacing of height-field meshes (mm): ripples of >= 20 mm wavelength are then
#: interpolated to within about TESSELLATION_TOLERANCE_MM.
HEIGHTFIELD_SPACING_MM = 0.7

#: Sinusoids summed per texture: enough for a noise-like, non-repeating pattern.
TEXTURE_WAVES = 16

#: A point is seen by a camera when the first hit on the ray to it lies within this
#: fraction of its distance (float32 ray casting is exact to ~1e-6).
VISIBILITY_REL_TOL = 1e-4

#: Shadow rays start this far (mm) above the surface so that they miss it.
SHADOW_RAY_OFFSET_MM = 0.2

#: Step (mm) of the central differences that give height-field normals.
NORMAL_STEP_MM = 1e-3

#: Gap (mm) kept between the footprints of two objects, and from the ground's edge.
OBJECT_GAP_MM = 6.0

#: Placement attempts before an object is shrunk and tried again.
PLACEMENT_TRIES = 50

#: Depth maps at 1/4 of the training images, as MVSNet's DTU training set has them.
DEPTH_DOWNSCALE = 4

#: Object kinds; a scene with at least this many objects has one of each.
OBJECT_KINDS = ("box", "sphere", "torus", "heightfield")

#: Seed offsets of the random streams derived from (seed, scene index).
_SCENE_STREAM, _EVAL_STREAM = 0, 1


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
        seed: the seed; with the scene index it seeds every random choice.
        num_scenes: training scans ``scan1..`` (in ``dtu_train``, ``test`` and ``eval``).
        num_holdout_scenes: further scans only in ``test`` and ``eval`` (never trained on).
        scan_prefix: scan names are ``{scan_prefix}{n}``, n from 1.
        objects_per_scene: objects on the ground (with >= 4, one of each kind).
        num_views: camera positions, spread over the rings of ``elevations_deg``.
        elevations_deg: one ring of cameras per elevation above the ground.
        azimuth_span_deg: the arc each ring covers (360: a full ring).
        camera_distance_mm: distance of every camera from ``look_at_mm``.
        look_at_mm: the point every camera looks at.
        fov_deg: horizontal field of view of train and test images.
        train_size: training images (``Rectified``); depth maps are 1/4 of it.
        test_size: test-layout images and their ground truth.
        supersample: rays per pixel side for the images (anti-aliasing); depth always
            comes from the ray through the pixel centre.
        lights: names of :data:`LIGHTS`, one training image per light (light index = position).
        test_light: the index in ``lights`` of the test images' light.
        test_image_ext: ``.jpg`` (DTU's test layout) or ``.png``.
        jpeg_quality: JPEG quality of the test images.
        num_depths: depth hypotheses written to the cam files.
        depth_margin: relative margin around the visible depths of all views.
        num_sources: source views per reference view in ``pair.txt``.
        ground_half_size_mm: the ground is the square ``|x|, |y| <= this``.
        object_spread_mm: object centres lie within this radius of the origin.
        texture_wavelength_mm: range of the texture's sinusoid wavelengths, drawn
            log-uniformly with equal amplitudes (equal energy per octave, as in natural
            images). The default reaches 160 mm, half the ground: with textures of 6-40 mm
            the images at 1/4-1/8 resolution were nearly uniform, the photometric loss
            had no basin for flows beyond ~6 quarter-pixels, and RGB2Flow learned them
            much later (1.71× against 3.41× below the zero-flow EPE after 400 steps).
        covisibility_rel_tol: depths agree (co-visibility) within this fraction.
        covisibility_stride: pixel stride of the 1/4-resolution depth used for pair.txt.
        eval_point_spacing_mm: about one stl point per spacing^2 of surface.
        obs_mask_resolution_mm: voxel size of ObsMask.
        obs_mask_dilation: voxels by which the observed voxels are grown.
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
        need(len(size) == 2 and all(s >= DEPTH_DOWNSCALE and s % DEPTH_DOWNSCALE == 0 for s in size), field,
             f"(width, height), both multiples of {DEPTH_DOWNSCALE}", size)
    need(config.supersample >= 1, "supersample", "at least 1", config.supersample)
    need(len(config.lights) >= 1 and all(n in LIGHTS for n in config.lights), "lights", "names among " + ", ".join(LIGHTS), config.lights)
    need(0 <= config.test_light < len(config.lights), "test_light", f"an index into lights (0..{len(config.lights) - 1})", config.test_light)
    need(1 <= config.jpeg_quality <= 100, "jpeg_quality", "1..100", config.jpeg_quality)
    need(config.num_depths >= 2, "num_depths", "at least 2", config.num_depths)
    need(config.num_sources >= 1, "num_sources", "at least 1", config.num_sources)
    need(config.camera_distance_mm > config.object_spread_mm, "camera_distance_mm", "more than object_spread_mm", config.camera_distance_mm)
    need(config.ground_half_size_mm > config.object_spread_mm, "ground_half_size_mm", "more than object_spread_mm", config.ground_half_size_mm)
    low, high = config.texture_wavelength_mm
    need(0 < low <= high, "texture_wavelength_mm", "(low, high) with 0 < low <= high", config.texture_wavelength_mm)
    for field in ("covisibility_rel_tol", "eval_point_spacing_mm", "obs_mask_resolution_mm", "camera_distance_mm"):
        need(getattr(config, field) > 0, field, "a positive number", getattr(config, field))
    need(config.covisibility_stride >= 1, "covisibility_stride", "at least 1", config.covisibility_stride)
    need(config.obs_mask_dilation >= 0, "obs_mask_dilation", "0 or more", config.obs_mask_dilation)
    need(bool(config.scan_prefix) and not any(c.isdigit() for c in config.scan_prefix), "scan_prefix", "a name without digits", config.scan_prefix)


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
tiny = default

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

#: Presets by name (for the CLI).
PRESETS: dict[str, SyntheticConfig] = {"micro": micro, "default": default, "tiny": tiny, "dtu_like": dtu_like}


def preset(name: str, **overrides: Any) -> SyntheticConfig:
    """The preset ``name`` with ``overrides`` applied (``None`` values are ignored, so
    unset CLI options keep the preset's values).

    Example:
        >>> preset("micro", seed=3, num_scenes=None).seed
        3
    """
    if name not in PRESETS:
        raise ConfigError("preset", "one of " + ", ".join(PRESETS), repr(name))
    changes = {key: value for key, value in overrides.items() if value is not None}
    return replace(PRESETS[name], **changes) if changes else PRESETS[name]


# --------------------------------------------------------------------------- scene description


@dataclasses.dataclass(frozen=True)
class Texture:
    """A procedural albedo defined in 3-D.

    ``t = 1/2 + 1/2 tanh(contrast * sum_k sin(2 pi d_k . p / lambda_k + phi_k) / sqrt(K/2))``
    blends ``colors[0]`` into ``colors[1]``; with ``checker_mm > 0`` the cells of a 3-D
    checker (``floor((p + checker_offset) / checker_mm)`` with odd sum) are pulled half
    way towards ``colors[2]``. ``waves`` rows are ``(dx, dy, dz, wavelength_mm, phase)``.
    """

    colors: tuple[tuple[float, float, float], ...]
    waves: tuple[tuple[float, float, float, float, float], ...]
    contrast: float
    checker_mm: float = 0.0
    checker_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def albedo(self, points: np.ndarray) -> np.ndarray:
        """RGB ``(N, 3)`` in [0, 1] at world points ``(N, 3)``."""
        waves = np.asarray(self.waves, dtype=np.float64)
        colors = np.asarray(self.colors, dtype=np.float64)
        frequency = waves[:, :3] * (2.0 * np.pi / waves[:, 3:4])
        phase = frequency @ np.asarray(points, dtype=np.float64).T + waves[:, 4:5]  # (K, N)
        signal = np.sin(phase).sum(axis=0) / math.sqrt(len(waves) / 2.0)
        blend = 0.5 + 0.5 * np.tanh(self.contrast * signal)
        rgb = colors[0] + (colors[1] - colors[0]) * blend[:, None]
        if self.checker_mm > 0:
            cells = np.floor((points + np.asarray(self.checker_offset)) / self.checker_mm).sum(axis=1)
            odd = (cells.astype(np.int64) % 2)[:, None]
            rgb = rgb + (colors[2] - rgb) * 0.5 * odd
        return rgb


@dataclasses.dataclass(frozen=True)
class Primitive:
    """One analytic surface of a scene (world frame, z up).

    ``kind`` and ``size``:

    * ``ground``: ``(half_x, half_y)``, the square ``|x - cx| <= half_x``, ``|y - cy| <=
      half_y`` at ``z = cz``.
    * ``box``: half extents ``(hx, hy, hz)`` about ``center``, turned by ``yaw_deg`` about z.
    * ``sphere``: ``(radius,)``.
    * ``torus``: ``(major, minor)`` radii, lying flat (its axis along z).
    * ``heightfield``: ``(half_x, half_y, height)``, the surface ``z = height_at(x, y)``
      over its footprint, turned by ``yaw_deg``; ``ripples`` rows are ``(amplitude, kx,
      ky, phase)`` with ``k`` in radians per mm.
    """

    kind: Literal["ground", "box", "sphere", "torus", "heightfield"]
    center: tuple[float, float, float]
    size: tuple[float, ...]
    texture: Texture
    yaw_deg: float = 0.0
    ripples: tuple[tuple[float, float, float, float], ...] = ()

    def height_at(self, x: np.ndarray, y: np.ndarray) -> np.ndarray:
        """Height-field surface: in local coordinates ``(a, b)`` (turned by ``-yaw``),
        ``s = a / half_x``, ``t = b / half_y``, ``z = cz + cos^2(pi s / 2) cos^2(pi t / 2)
        (height + sum amplitude sin(kx a + ky b + phase))`` inside the footprint, ``cz``
        outside."""
        a, b = self._local_xy(np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64))
        half_x, half_y, height = self.size
        s, t = a / half_x, b / half_y
        window = (np.cos(0.5 * np.pi * s) * np.cos(0.5 * np.pi * t)) ** 2
        bump = np.full_like(a, height)
        for amplitude, kx, ky, phase in self.ripples:
            bump = bump + amplitude * np.sin(kx * a + ky * b + phase)
        inside = (np.abs(s) <= 1.0) & (np.abs(t) <= 1.0)
        return self.center[2] + np.where(inside, window * bump, 0.0)

    def normal(self, points: np.ndarray) -> np.ndarray:
        """Outward unit normals ``(N, 3)`` of the analytic surface at points ``(N, 3)`` on it."""
        center = np.asarray(self.center, dtype=np.float64)
        if self.kind == "ground":
            return np.tile([0.0, 0.0, 1.0], (len(points), 1))
        if self.kind == "sphere":
            return _unit(points - center)
        if self.kind == "torus":
            offset = points - center
            ring = _unit(offset * [1.0, 1.0, 0.0]) * self.size[0]
            return _unit(offset - ring)
        if self.kind == "box":
            local = self._to_local(points - center)
            axis = np.argmax(np.abs(local) / np.asarray(self.size), axis=1)
            normals = np.zeros_like(local)
            normals[np.arange(len(local)), axis] = np.sign(local[np.arange(len(local)), axis])
            return self._to_world(normals)
        return self._heightfield_normal(points)

    @property
    def footprint_radius(self) -> float:
        """Radius of a circle about the centre that covers the object seen from above."""
        if self.kind in ("box", "heightfield", "ground"):
            return math.hypot(self.size[0], self.size[1])
        if self.kind == "sphere":
            return self.size[0]
        return self.size[0] + self.size[1]

    def describe(self) -> dict:
        """A plain dict of the geometry (no texture), for ``synthetic.json``."""
        info: dict[str, Any] = {"kind": self.kind, "center": _rounded(self.center), "size": _rounded(self.size), "yaw_deg": round(self.yaw_deg, 4)}
        if self.ripples:
            info["ripples"] = [_rounded(r) for r in self.ripples]
        return info

    def _heightfield_normal(self, points: np.ndarray) -> np.ndarray:
        x, y = points[:, 0], points[:, 1]
        step = NORMAL_STEP_MM
        dz_dx = (self.height_at(x + step, y) - self.height_at(x - step, y)) / (2 * step)
        dz_dy = (self.height_at(x, y + step) - self.height_at(x, y - step)) / (2 * step)
        return _unit(np.stack([-dz_dx, -dz_dy, np.ones_like(dz_dx)], axis=1))

    def _rotation(self) -> np.ndarray:
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])

    def _to_local(self, vectors: np.ndarray) -> np.ndarray:
        return vectors @ self._rotation()

    def _to_world(self, vectors: np.ndarray) -> np.ndarray:
        return vectors @ self._rotation().T

    def _local_xy(self, x: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        c, s = math.cos(math.radians(self.yaw_deg)), math.sin(math.radians(self.yaw_deg))
        dx, dy = x - self.center[0], y - self.center[1]
        return c * dx + s * dy, -s * dx + c * dy


@dataclasses.dataclass(frozen=True)
class Scene:
    """A scan: its name and its primitives, the ground first; a pixel's ``object_id``
    is the index of the primitive it sees (-1: background)."""

    name: str
    primitives: tuple[Primitive, ...]

    def describe(self) -> list[dict]:
        return [p.describe() for p in self.primitives]


def make_scene(config: SyntheticConfig, index: int) -> Scene:
    """Scene ``index`` (0-based) of ``config``: the same for the same seed and index."""
    rng = np.random.default_rng([config.seed, index, _SCENE_STREAM])
    half = config.ground_half_size_mm
    ground = Primitive("ground", (0.0, 0.0, 0.0), (half, half), _random_texture(rng, config, ground=True))
    objects: list[Primitive] = []
    for kind in _object_kinds(rng, config.objects_per_scene):
        objects.append(_place_object(rng, kind, objects, config))
    return Scene(config.scans[index], (ground, *objects))


# --------------------------------------------------------------------------- cameras


def make_cameras(
    config: SyntheticConfig, width: int, height: int, depth_range: tuple[float, float] | None = None
) -> list[Camera]:
    """The cameras of every view with ``K`` for ``width x height`` images.

    ``depth_range`` ``(min, max)`` goes into the cameras with ``config.num_depths``
    hypotheses; without it a nominal range from the camera distance and the ground.
    """
    if depth_range is None:
        reach = config.ground_half_size_mm * math.sqrt(2.0)
        depth_range = (config.camera_distance_mm - reach, config.camera_distance_mm + reach)
    K = intrinsics(config, width, height)
    return [_camera(pose, K, depth_range, config.num_depths) for pose in camera_poses(config)]


def camera_poses(config: SyntheticConfig) -> list[np.ndarray]:
    """``world_to_cam (4, 4)`` of every view (OpenCV axes: x right, y down, z forward),
    ring by ring from the lowest, alternating direction so that consecutive views are
    neighbours (like DTU's robot path)."""
    look_at = np.asarray(config.look_at_mm, dtype=np.float64)
    poses = []
    for elevation, azimuth in _ring_angles(config):
        el, az = math.radians(elevation), math.radians(azimuth)
        offset = np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        poses.append(_look_at(look_at + config.camera_distance_mm * offset, look_at))
    return poses


def intrinsics(config: SyntheticConfig, width: int, height: int) -> np.ndarray:
    """``K (3, 3)`` with the horizontal field of view ``config.fov_deg`` and the principal
    point at the image centre ``((W - 1) / 2, (H - 1) / 2)``."""
    focal = 0.5 * width / math.tan(math.radians(config.fov_deg) / 2.0)
    return np.array([[focal, 0.0, (width - 1) / 2.0], [0.0, focal, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


# --------------------------------------------------------------------------- rendering


@dataclasses.dataclass
class Hits:
    """What the rays of one image hit; every array ``(H, W, ...)``.

    Attributes:
        depth: camera-frame z, float32, 0 where nothing is hit.
        points: world hit points (zeros on the background).
        normals: outward unit normals of the analytic surfaces (zeros on the background).
        object_id: int32 index of the primitive hit, -1 on the background.
        albedo: texture colour at the hit points (zeros on the background, and
            everywhere when traced without shading).
    """

    depth: np.ndarray
    points: np.ndarray
    normals: np.ndarray
    object_id: np.ndarray
    albedo: np.ndarray

    @property
    def mask(self) -> np.ndarray:
        return self.object_id >= 0


class Renderer:
    """Ray caster of one scene; the open3d scene is built once.

    Example:
        >>> renderer = Renderer(make_scene(micro, 0))
        >>> hits, images = renderer.render(make_cameras(micro, 32, 24)[0], 32, 24, ("neutral", "shadow"))
        >>> len(images), images[0].shape, hits.depth.dtype.name
        (2, (24, 32, 3), 'float32')
    """

    def __init__(self, scene: Scene):
        import open3d as o3d  # only renderers need it

        self.scene = scene
        self._o3d = o3d
        self._raycaster = o3d.t.geometry.RaycastingScene()
        geometry_ids = []
        for primitive in scene.primitives:
            vertices, triangles = primitive_mesh(primitive)
            geometry_ids.append(
                self._raycaster.add_triangles(
                    o3d.core.Tensor(vertices.astype(np.float32)),  # type: ignore[call-overload]  # open3d's stubs lack Tensor(ndarray)
                    o3d.core.Tensor(triangles.astype(np.uint32)),  # type: ignore[call-overload]
                )
            )
        self._object_of_geometry = np.full(max(geometry_ids) + 1, -1, dtype=np.int32)
        self._object_of_geometry[geometry_ids] = np.arange(len(geometry_ids), dtype=np.int32)

    def render(
        self, camera: Camera, width: int, height: int, lights: tuple[str, ...] = ("neutral",), supersample: int = 1
    ) -> tuple[Hits, list[np.ndarray]]:
        """The hits of the pixel-centre rays and one float32 RGB ``(H, W, 3)`` image per
        light, each the mean of ``supersample^2`` rays per pixel."""
        hits = self.trace(camera, width, height, shading=supersample == 1)
        shading_hits = hits if supersample == 1 else self.trace(_supersampled(camera, supersample), width * supersample, height * supersample)
        images = [_block_mean(self.shade(shading_hits, camera, _light(name)), supersample) for name in lights]
        return hits, images

    def trace(self, camera: Camera, width: int, height: int, shading: bool = True) -> Hits:
        """Cast the ray through every pixel centre; ``camera.K`` is for ``width x height``.
        Without ``shading`` the albedo is left at zero (it is only needed to shade)."""
        directions = _pixel_directions(camera, width, height)
        origin = camera.center
        t, object_id = self.cast(np.broadcast_to(origin, directions.shape), directions)
        hit = object_id >= 0
        points = np.where(hit[:, None], origin + t[:, None] * directions, 0.0)
        normals = np.zeros_like(points)
        albedo = np.zeros_like(points)
        for index, primitive in enumerate(self.scene.primitives):
            selected = object_id == index
            normals[selected] = primitive.normal(points[selected])
            if shading:
                albedo[selected] = primitive.texture.albedo(points[selected])
        depth = np.where(hit, t, 0.0).astype(np.float32)  # t is z: the ray's z component is 1
        image, vectors = (height, width), (height, width, 3)
        return Hits(depth.reshape(image), points.reshape(vectors), normals.reshape(vectors), object_id.reshape(image), albedo.reshape(vectors))

    def shade(self, hits: Hits, camera: Camera, light: Light) -> np.ndarray:
        """Float32 RGB ``(H, W, 3)`` of ``hits`` under ``light`` (see :class:`Light`)."""
        to_light = _light_direction(light, camera)
        cosine = (hits.normals * to_light).sum(axis=-1)
        lit = np.clip(cosine, 0.0, None)
        if light.shadows:
            lit = lit * ~self._in_shadow(hits, to_light)
        radiance = hits.albedo * (light.ambient + light.diffuse * lit)[..., None]
        if light.specular > 0:
            to_eye = _unit(camera.center - hits.points.reshape(-1, 3)).reshape(hits.points.shape)
            reflected = 2.0 * cosine[..., None] * hits.normals - to_light
            highlight = np.clip((reflected * to_eye).sum(axis=-1), 0.0, None) ** light.shininess
            radiance = radiance + (light.specular * highlight * (lit > 0))[..., None]
        image = np.clip(radiance * np.asarray(light.color) * light.gain, 0.0, 1.0)
        image[~hits.mask] = BACKGROUND_RGB
        return image.astype(np.float32)

    def visible(self, points: np.ndarray, camera: Camera, width: int, height: int) -> np.ndarray:
        """Bool ``(N,)``: which world points ``(N, 3)`` (on the surfaces) the camera sees:
        inside its ``width x height`` image and not occluded."""
        u, v, z = _project(points, camera)
        inside = (z > 0) & (u >= -0.5) & (u < width - 0.5) & (v >= -0.5) & (v < height - 0.5)
        seen = np.zeros(len(points), dtype=bool)
        if inside.any():
            directions = points[inside] - camera.center
            t, _ = self.cast(np.broadcast_to(camera.center, directions.shape), directions)
            seen[inside] = t >= 1.0 - VISIBILITY_REL_TOL
        return seen

    def cast(self, origins: np.ndarray, directions: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """First hits of rays ``(N, 3) + (N, 3)``: ``t (N,)`` in units of each direction's
        length (inf on a miss) and ``object_id (N,)`` (-1 on a miss)."""
        rays = np.concatenate([origins, directions], axis=1).astype(np.float32)
        result = self._raycaster.cast_rays(self._o3d.core.Tensor(rays))  # type: ignore[call-overload]  # open3d's stubs lack Tensor(ndarray)
        t = result["t_hit"].numpy().astype(np.float64)
        geometry = result["geometry_ids"].numpy().astype(np.int64)
        hit = np.isfinite(t) & (geometry < len(self._object_of_geometry))
        object_id = np.full(len(t), -1, dtype=np.int32)
        object_id[hit] = self._object_of_geometry[geometry[hit]]
        return np.where(hit, t, np.inf), object_id

    def _in_shadow(self, hits: Hits, to_light: np.ndarray) -> np.ndarray:
        shadow = np.zeros(hits.mask.shape, dtype=bool)
        facing = hits.mask & ((hits.normals * to_light).sum(axis=-1) > 0)
        starts = hits.points[facing] + SHADOW_RAY_OFFSET_MM * hits.normals[facing]
        _, blocker = self.cast(starts, np.broadcast_to(to_light, starts.shape))
        shadow[facing] = blocker >= 0
        return shadow


def render_view(
    scene: Scene, camera: Camera, width: int, height: int, light: str = "neutral", supersample: int = 1
) -> dict[str, np.ndarray]:
    """Render one view in memory.

    Returns:
        ``image (H, W, 3)`` float32 in [0, 1], ``depth (H, W)`` float32 (0: background),
        ``normal (H, W, 3)`` world-frame unit normals, ``object_id (H, W)`` int32 (index
        into ``scene.primitives``, -1: background).
    """
    hits, (image,) = Renderer(scene).render(camera, width, height, (light,), supersample)
    return {"image": image, "depth": hits.depth, "normal": hits.normals.astype(np.float32), "object_id": hits.object_id}


def primitive_mesh(primitive: Primitive) -> tuple[np.ndarray, np.ndarray]:
    """Triangle mesh of a primitive: ``vertices (N, 3)`` float64 (world) and
    ``triangles (M, 3)`` int64, within ``TESSELLATION_TOLERANCE_MM`` of the surface."""
    import open3d as o3d

    center = np.asarray(primitive.center, dtype=np.float64)
    if primitive.kind == "ground":
        hx, hy = primitive.size
        vertices = np.array([[-hx, -hy, 0.0], [hx, -hy, 0.0], [hx, hy, 0.0], [-hx, hy, 0.0]])
        return vertices + center, np.array([[0, 1, 2], [0, 2, 3]])
    if primitive.kind == "heightfield":
        return _heightfield_mesh(primitive)
    if primitive.kind == "box":
        hx, hy, hz = primitive.size
        mesh = o3d.geometry.TriangleMesh.create_box(2 * hx, 2 * hy, 2 * hz)
        local = np.asarray(mesh.vertices) - [hx, hy, hz]
        return primitive._to_world(local) + center, np.asarray(mesh.triangles, dtype=np.int64)
    if primitive.kind == "sphere":
        radius = primitive.size[0]
        # open3d: `resolution` latitude bands and twice as many longitude segments, steps of pi / resolution
        mesh = o3d.geometry.TriangleMesh.create_sphere(radius, resolution=max(4, math.ceil(math.pi / _arc_step(radius))))
    else:
        major, minor = primitive.size
        radial = max(8, math.ceil(2 * math.pi / _arc_step(major + minor, 0.5)))
        tubular = max(8, math.ceil(2 * math.pi / _arc_step(minor, 0.5)))
        mesh = o3d.geometry.TriangleMesh.create_torus(major, minor, radial_resolution=radial, tubular_resolution=tubular)
    return np.asarray(mesh.vertices) + center, np.asarray(mesh.triangles, dtype=np.int64)


def sample_surface_points(scene: Scene, spacing_mm: float, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Points spread uniformly over every primitive's mesh, about one per
    ``spacing_mm^2``: ``points (N, 3)`` float64 and ``object_id (N,)`` int32."""
    points, ids = [], []
    for index, primitive in enumerate(scene.primitives):
        vertices, triangles = primitive_mesh(primitive)
        a, b, c = (vertices[triangles[:, k]] for k in range(3))
        area = 0.5 * np.linalg.norm(np.cross(b - a, c - a), axis=1)
        count = int(round(area.sum() / spacing_mm**2))
        chosen = rng.choice(len(area), size=count, p=area / area.sum())
        r1, r2 = np.sqrt(rng.random(count))[:, None], rng.random(count)[:, None]
        points.append((1 - r1) * a[chosen] + r1 * (1 - r2) * b[chosen] + r1 * r2 * c[chosen])
        ids.append(np.full(count, index, dtype=np.int32))
    return np.concatenate(points), np.concatenate(ids)


def scene_albedo(scene: Scene, points: np.ndarray, object_id: np.ndarray) -> np.ndarray:
    """Texture colours ``(N, 3)`` of points ``(N, 3)`` on the primitives ``object_id (N,)``."""
    albedo = np.zeros_like(points, dtype=np.float64)
    for index, primitive in enumerate(scene.primitives):
        selected = object_id == index
        albedo[selected] = primitive.texture.albedo(points[selected])
    return albedo


# --------------------------------------------------------------------------- co-visibility and DTU eval


def covisibility_scores(
    depths: list[np.ndarray], cameras: list[Camera], rel_tol: float = 0.01, stride: int = 1
) -> np.ndarray:
    """MVSNet's view-selection scores ``(V, V)`` from ground-truth depth.

    Every view's depth ``(h, w)`` (pixels ``[::stride, ::stride]``, ``cameras`` with
    ``K`` at that resolution) is back-projected; a point counts as seen by another view
    where it projects inside that view and its depth agrees with that view's depth
    within ``rel_tol``. The points and their visibility are scored with
    :func:`umvs.io.view_selection.scores_from_points`.
    """
    points, visible = [], []
    for ref, (depth, camera) in enumerate(zip(depths, cameras)):
        world = _backproject(depth, camera, stride)
        seen = np.stack([_depth_agrees(world, d, c, rel_tol) for d, c in zip(depths, cameras)])
        seen[ref] = True
        points.append(world)
        visible.append(seen)
    centers = np.stack([c.center for c in cameras])
    return scores_from_points(np.concatenate(points), np.concatenate(visible, axis=1), centers)


def obs_mask_from_points(points: np.ndarray, resolution: float, dilation: int = 1) -> ObsMask:
    """DTU's ObsMask: the voxels (size ``resolution``) holding any of ``points (N, 3)``,
    grown by ``dilation`` voxels; ``bounds`` leave room for the growth."""
    margin = (dilation + 1) * resolution
    low = np.floor((points.min(axis=0) - margin) / resolution) * resolution
    high = np.ceil((points.max(axis=0) + margin) / resolution) * resolution
    shape = np.around((high - low) / resolution).astype(np.int64) + 1
    mask = np.zeros(tuple(shape), dtype=bool)
    voxels = np.around((points - low) / resolution).astype(np.int64)
    mask[voxels[:, 0], voxels[:, 1], voxels[:, 2]] = True
    if dilation > 0:
        mask = scipy.ndimage.binary_dilation(mask, structure=np.ones((3, 3, 3), bool), iterations=dilation)
    return ObsMask(mask, np.stack([low, high]), float(resolution))


def ground_plane(scene: Scene, height_mm: float) -> np.ndarray:
    """DTU's Plane ``P (4,)``: ``[x y z 1] . P > 0`` for points more than ``height_mm``
    above the ground."""
    ground_z = scene.primitives[0].center[2]
    return np.array([0.0, 0.0, 1.0, -(ground_z + height_mm)])


# --------------------------------------------------------------------------- generation


def generate(config: SyntheticConfig, out_dir: str | Path, *, progress: bool = False) -> dict[str, Any]:
    """Write the synthetic dataset of ``config`` to ``out_dir`` and return its summary.

    ``out_dir`` is built aside and renamed at the end; an existing ``out_dir`` is
    replaced only if it is empty or an earlier output (it holds ``synthetic.json``).
    Same config, same bytes (``synthetic.json``'s ``timing_s`` and the ``.mat`` headers'
    creation time aside).
    """
    out_dir = Path(out_dir)
    _check_output_dir(out_dir)
    started = time.perf_counter()
    with atomic_dir(out_dir) as root:
        layouts = _Layouts(DTUTrainLayout(root / "dtu_train"), TestLayout(root / "test"), DTUEvalLayout(root / "eval"))
        train_cams = make_cameras(config, *config.train_size)
        test_cams = make_cameras(config, *config.test_size)
        results = []
        with tqdm(total=len(config.scans) * config.num_views, desc="synthetic views", unit="view", disable=not progress) as bar:
            for index in range(len(config.scans)):
                results.append(_generate_scan(config, index, train_cams, test_cams, layouts, bar))
        depth_range = _depth_range(config, results)
        _write_cameras(config, layouts, train_cams, test_cams, depth_range)
        _write_train_pairs(config, layouts, results)
        summary = _summary(config, results, depth_range, root, time.perf_counter() - started)
        atomic_write_text(root / "synthetic.json", json.dumps(summary, indent=2) + "\n")
    summary["root"] = str(out_dir)
    return summary


def summarize(summary: dict[str, Any]) -> str:
    """Human-readable lines of a :func:`generate` summary (for the CLI)."""
    config = summary["config"]
    train, holdout = summary["scans"]["train"], summary["scans"]["holdout"]
    depth = summary["depth_range"]
    sizes = summary["sizes"]
    counts = ", ".join(f"{name} {count}" for name, count in summary["file_counts"].items())
    lines = [
        f"synthetic DTU-layout dataset at {summary.get('root', '?')} (seed {config['seed']})",
        f"  scans: {len(train)} for training ({_span(train)}), {len(holdout)} held out ({_span(holdout)})",
        f"  views: {summary['views']} on {len(config['elevations_deg'])} ring(s) at elevations "
        + ", ".join(f"{e:g}" for e in config["elevations_deg"])
        + f" deg, {config['camera_distance_mm']:g} mm from the centre",
        f"  lights: {', '.join(summary['lights'])} (test images: {summary['lights'][summary['test_light']]})",
        f"  sizes: train {_wh(sizes['train_image'])} (depth {_wh(sizes['train_depth'])}), test {_wh(sizes['test_image'])}",
        f"  depth range: {depth['min']:.1f} .. {depth['max']:.1f} mm, {depth['num_depths']} hypotheses every {depth['interval']:.3f} mm",
        f"  files: {counts}",
        f"  time: {summary['timing_s']['total']:.1f} s ({summary['timing_s']['per_scene']:.2f} s per scan)",
    ]
    return "\n".join(lines)


@dataclasses.dataclass(frozen=True)
class _Layouts:
    train: DTUTrainLayout
    test: TestLayout
    eval: DTUEvalLayout


@dataclasses.dataclass
class _ScanResult:
    scene: Scene
    is_train: bool
    scores: np.ndarray
    depth_low: float
    depth_high: float
    eval_points: int


def _generate_scan(config, index, train_cams, test_cams, layouts, bar) -> _ScanResult:
    scene = make_scene(config, index)
    renderer = Renderer(scene)
    is_train = index < config.num_scenes
    quarter_depths, low, high = [], math.inf, -math.inf
    for view in range(config.num_views):
        depths = _write_view(config, renderer, view, train_cams[view], test_cams[view], layouts, is_train)
        quarter_depths.append(depths[0][::DEPTH_DOWNSCALE, ::DEPTH_DOWNSCALE])
        for depth in depths:
            if depth.any():
                low, high = min(low, float(depth[depth > 0].min())), max(high, float(depth.max()))
        bar.update(1)
    quarter_cams = [c.scaled(1.0 / DEPTH_DOWNSCALE) for c in train_cams]
    scores = covisibility_scores(quarter_depths, quarter_cams, config.covisibility_rel_tol, config.covisibility_stride)
    write_pairs(layouts.test.pair_file(scene.name), select_views(scores, _num_sources(config)))
    eval_points = _write_eval(config, index, scene, renderer, train_cams, layouts.eval)
    return _ScanResult(scene, is_train, scores, low, high, eval_points)


def _write_view(config, renderer, view, train_cam, test_cam, layouts, is_train) -> tuple[np.ndarray, np.ndarray]:
    """Render and write one view of one scan; returns its train and test depth."""
    scan = renderer.scene.name
    width, height = config.train_size
    test_light = config.lights[config.test_light]
    if is_train:
        train, images = renderer.render(train_cam, width, height, config.lights, config.supersample)
        _write_train_view(layouts.train, scan, view, train.depth, images)
    else:
        train = renderer.trace(train_cam, width, height, shading=False)
    if config.test_size == config.train_size and is_train:
        test, test_image = train, images[config.test_light]
    else:
        test, (test_image,) = renderer.render(test_cam, *config.test_size, (test_light,), config.supersample)
    _write_test_image(layouts.test.image(scan, view, config.test_image_ext), test_image, config.jpeg_quality)
    write_pfm(layouts.test.gt_depth(scan, view), test.depth)
    write_mask(layouts.test.gt_mask(scan, view), test.depth > 0)
    return train.depth, test.depth


def _write_train_view(layout: DTUTrainLayout, scan: str, view: int, depth: np.ndarray, images: list[np.ndarray]) -> None:
    for light, image in enumerate(images):
        write_image(layout.image(scan, view, light), image)
    quarter = depth[::DEPTH_DOWNSCALE, ::DEPTH_DOWNSCALE]
    write_pfm(layout.depth(scan, view), quarter)
    write_mask(layout.mask(scan, view), quarter > 0)
    write_pfm(layout.depth_raw(scan, view), depth)
    write_mask(layout.mask_raw(scan, view), depth > 0)


def _write_test_image(path: Path, image: np.ndarray, quality: int) -> None:
    if path.suffix != ".jpg":
        write_image(path, image)
        return
    pixels = (np.clip(image, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)
    with atomic_path(path) as tmp:
        if not cv2.imwrite(str(tmp), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, quality]):
            raise DatasetFormatError(path, "a JPEG that OpenCV can write")


def _write_eval(config, index, scene, renderer, cameras, layout: DTUEvalLayout) -> int:
    """stl points (the surface points some camera sees), ObsMask and Plane of one scan."""
    rng = np.random.default_rng([config.seed, index, _EVAL_STREAM])
    points, object_id = sample_surface_points(scene, config.eval_point_spacing_mm, rng)
    seen = np.zeros(len(points), dtype=bool)
    for camera in cameras:
        seen |= renderer.visible(points, camera, *config.train_size)
    points, object_id = points[seen], object_id[seen]
    number = scan_number(scene.name)
    write_stl(layout.stl(number), points, scene_albedo(scene, points, object_id))
    write_obs_mask(layout.obs_mask(number), obs_mask_from_points(points, config.obs_mask_resolution_mm, config.obs_mask_dilation))
    write_plane(layout.plane(number), ground_plane(scene, config.plane_height_mm))
    return len(points)


def _depth_range(config: SyntheticConfig, results: list[_ScanResult]) -> tuple[float, float]:
    """Covers every visible depth of every view and scan, with ``depth_margin``."""
    low = min(r.depth_low for r in results)
    high = max(r.depth_high for r in results)
    if not math.isfinite(low):
        raise ConfigError("look_at_mm", "cameras that see part of the scene", "views that see nothing")
    return math.floor(low * (1 - config.depth_margin) * 10) / 10, math.ceil(high * (1 + config.depth_margin) * 10) / 10


def _write_cameras(config, layouts: _Layouts, train_cams, test_cams, depth_range) -> None:
    for view, camera in enumerate(train_cams):
        write_cam(layouts.train.cam(view), _with_depth_range(camera.scaled(1.0 / DEPTH_DOWNSCALE), depth_range, config.num_depths))
    for scan in config.scans:
        for view, camera in enumerate(test_cams):
            write_cam(layouts.test.cam(scan, view), _with_depth_range(camera, depth_range, config.num_depths))


def _write_train_pairs(config, layouts: _Layouts, results: list[_ScanResult]) -> None:
    scores = _sum_in_order([r.scores for r in results if r.is_train])
    write_pairs(layouts.train.pair_file(), select_views(scores, _num_sources(config)))


def _summary(config, results, depth_range, root: Path, seconds: float) -> dict[str, Any]:
    low, high = depth_range
    width, height = config.train_size
    return {
        "generator": "umvs.data.synthetic",
        "config": to_dict(config),
        "scans": {"train": config.train_scans, "holdout": config.holdout_scans},
        "views": config.num_views,
        "lights": list(config.lights),
        "test_light": config.test_light,
        "sizes": {
            "train_image": [width, height],
            "train_depth": [width // DEPTH_DOWNSCALE, height // DEPTH_DOWNSCALE],
            "test_image": list(config.test_size),
        },
        "depth_range": {"min": low, "max": high, "num_depths": config.num_depths, "interval": (high - low) / (config.num_depths - 1)},
        "scenes": [
            {
                "name": r.scene.name,
                "split": "train" if r.is_train else "holdout",
                "visible_depth": [round(r.depth_low, 3), round(r.depth_high, 3)],
                "eval_points": r.eval_points,
                "objects": r.scene.describe(),
            }
            for r in results
        ],
        "file_counts": {name: sum(1 for p in (root / name).rglob("*") if p.is_file()) for name in ("dtu_train", "test", "eval")},
        "timing_s": {"total": round(seconds, 3), "per_scene": round(seconds / len(results), 3)},
    }


# --------------------------------------------------------------------------- helpers: scenes


def _object_kinds(rng: np.random.Generator, count: int) -> list[str]:
    """One of each kind (shuffled) while they last, then random kinds."""
    kinds = [str(k) for k in rng.permutation(OBJECT_KINDS)]
    extra = [str(k) for k in rng.choice(OBJECT_KINDS, size=max(0, count - len(kinds)))]
    return (kinds + extra)[:count]


def _place_object(rng: np.random.Generator, kind: str, placed: list[Primitive], config: SyntheticConfig) -> Primitive:
    """A random object of ``kind`` whose footprint keeps clear of the ``placed`` ones;
    shrunk a little after every ``PLACEMENT_TRIES`` failures."""
    scale = 1.0
    while True:
        for _ in range(PLACEMENT_TRIES):
            candidate = _random_object(rng, kind, scale, config)
            if _fits(candidate, placed, config):
                return candidate
        scale *= 0.85


def _random_object(rng: np.random.Generator, kind: str, scale: float, config: SyntheticConfig) -> Primitive:
    radius = config.object_spread_mm * math.sqrt(rng.random())
    angle = rng.uniform(0.0, 2 * math.pi)
    x, y = radius * math.cos(angle), radius * math.sin(angle)
    texture = _random_texture(rng, config, ground=False)
    yaw = float(rng.uniform(0.0, 90.0))
    if kind == "box":
        hx, hy, hz = (float(v) * scale for v in rng.uniform([15.0, 15.0, 15.0], [40.0, 40.0, 45.0]))
        return Primitive("box", (x, y, hz), (hx, hy, hz), texture, yaw_deg=yaw)
    if kind == "sphere":
        r = float(rng.uniform(20.0, 40.0)) * scale
        return Primitive("sphere", (x, y, r * float(rng.uniform(0.6, 1.0))), (r,), texture)
    if kind == "torus":
        major, minor = (float(v) * scale for v in rng.uniform([22.0, 7.0], [35.0, 12.0]))
        return Primitive("torus", (x, y, minor), (major, minor), texture)
    hx, hy, height = (float(v) * scale for v in rng.uniform([35.0, 35.0, 15.0], [55.0, 55.0, 35.0]))
    return Primitive("heightfield", (x, y, 0.0), (hx, hy, height), texture, yaw_deg=yaw, ripples=_random_ripples(rng, height))


def _random_ripples(rng: np.random.Generator, height: float) -> tuple[tuple[float, float, float, float], ...]:
    """Three ripples whose amplitudes add up to under half the height (so z >= 0)."""
    ripples = []
    for _ in range(3):
        amplitude = float(rng.uniform(0.08, 0.15)) * height
        wavenumber = 2 * math.pi / float(rng.uniform(20.0, 35.0))
        direction = float(rng.uniform(0.0, 2 * math.pi))
        phase = float(rng.uniform(0.0, 2 * math.pi))
        ripples.append((amplitude, wavenumber * math.cos(direction), wavenumber * math.sin(direction), phase))
    return tuple(ripples)


def _fits(candidate: Primitive, placed: list[Primitive], config: SyntheticConfig) -> bool:
    x, y = candidate.center[:2]
    reach = max(abs(x), abs(y)) + candidate.footprint_radius + OBJECT_GAP_MM
    if reach > config.ground_half_size_mm:
        return False
    for other in placed:
        gap = math.hypot(x - other.center[0], y - other.center[1]) - candidate.footprint_radius - other.footprint_radius
        if gap < OBJECT_GAP_MM:
            return False
    return True


def _random_texture(rng: np.random.Generator, config: SyntheticConfig, ground: bool) -> Texture:
    hue = float(rng.random())
    saturation = 0.3 if ground else 1.0
    dark = colorsys.hsv_to_rgb(hue, saturation * rng.uniform(0.4, 0.8), rng.uniform(0.12, 0.3))
    light = colorsys.hsv_to_rgb((hue + rng.uniform(-0.08, 0.08)) % 1.0, saturation * rng.uniform(0.2, 0.6), rng.uniform(0.6, 0.9))
    accent = colorsys.hsv_to_rgb((hue + 0.5) % 1.0, saturation * rng.uniform(0.5, 0.9), rng.uniform(0.4, 0.8))
    directions = _unit(rng.normal(size=(TEXTURE_WAVES, 3)))
    low, high = config.texture_wavelength_mm
    wavelengths = np.exp(rng.uniform(math.log(low), math.log(high), size=TEXTURE_WAVES))
    phases = rng.uniform(0.0, 2 * math.pi, size=TEXTURE_WAVES)
    waves = tuple(_floats5((*d, w, p)) for d, w, p in zip(directions, wavelengths, phases))
    checker = float(rng.uniform(8.0, 20.0)) if rng.random() < 0.5 else 0.0
    offset = _floats3(float(v) * checker for v in rng.uniform(0.25, 0.75, size=3))  # keeps the ground plane off cell borders
    colors = tuple(_floats3(rgb) for rgb in (dark, light, accent))
    return Texture(colors, waves, float(rng.uniform(1.0, 2.0)), checker, offset)


def _heightfield_mesh(primitive: Primitive) -> tuple[np.ndarray, np.ndarray]:
    half_x, half_y, _ = primitive.size
    nx = math.ceil(2 * half_x / HEIGHTFIELD_SPACING_MM) + 1
    ny = math.ceil(2 * half_y / HEIGHTFIELD_SPACING_MM) + 1
    a, b = np.meshgrid(np.linspace(-half_x, half_x, nx), np.linspace(-half_y, half_y, ny))
    flat = primitive._to_world(np.stack([a.ravel(), b.ravel(), np.zeros(a.size)], axis=1))
    x, y = flat[:, 0] + primitive.center[0], flat[:, 1] + primitive.center[1]
    vertices = np.stack([x, y, primitive.height_at(x, y)], axis=1)
    index = np.arange(nx * ny).reshape(ny, nx)
    corner = index[:-1, :-1].ravel()
    right, below, diagonal = corner + 1, corner + nx, corner + nx + 1
    triangles = np.concatenate([np.stack([corner, right, diagonal], 1), np.stack([corner, diagonal, below], 1)])
    return vertices, triangles


def _arc_step(radius: float, share: float = 1.0) -> float:
    """Angle between vertices on a circle of ``radius`` so that the cells' diagonals sag
    by at most ``share * TESSELLATION_TOLERANCE_MM``."""
    return math.sqrt(2.0) * math.acos(1.0 - share * TESSELLATION_TOLERANCE_MM / radius)


# --------------------------------------------------------------------------- helpers: cameras, rays


def _ring_angles(config: SyntheticConfig) -> list[tuple[float, float]]:
    rings = len(config.elevations_deg)
    counts = [config.num_views // rings + (1 if r < config.num_views % rings else 0) for r in range(rings)]
    angles = []
    for ring, (elevation, count) in enumerate(zip(config.elevations_deg, counts)):
        if config.azimuth_span_deg >= 360.0:
            azimuths = [i * 360.0 / count for i in range(count)]
        else:
            step = config.azimuth_span_deg / max(count - 1, 1)
            azimuths = [-config.azimuth_span_deg / 2 + i * step for i in range(count)] if count > 1 else [0.0]
        if ring % 2:
            azimuths.reverse()
        angles += [(elevation, azimuth - 90.0) for azimuth in azimuths]  # cameras on the -y side
    return angles


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    forward = _unit(target - eye)
    right = _unit(np.cross(forward, [0.0, 0.0, 1.0]))
    down = np.cross(forward, right)
    rotation = np.stack([right, down, forward])
    world_to_cam = np.eye(4)
    world_to_cam[:3, :3] = rotation
    world_to_cam[:3, 3] = -rotation @ eye
    return world_to_cam


def _camera(world_to_cam: np.ndarray, K: np.ndarray, depth_range: tuple[float, float], num_depths: int) -> Camera:
    low, high = depth_range
    return Camera(world_to_cam, K, low, (high - low) / (num_depths - 1), num_depths, high)


def _with_depth_range(camera: Camera, depth_range: tuple[float, float], num_depths: int) -> Camera:
    return _camera(camera.world_to_cam, camera.K, depth_range, num_depths)


def _supersampled(camera: Camera, factor: int) -> Camera:
    """The camera of an image ``factor`` times larger whose ``factor x factor`` blocks of
    pixel centres are spread evenly over each original pixel."""
    K = camera.K.copy()
    K[:2] *= factor
    K[:2, 2] += (factor - 1) / 2.0
    return dataclasses.replace(camera, K=K)


def _pixel_directions(camera: Camera, width: int, height: int) -> np.ndarray:
    """World directions ``R^T K^{-1} [u, v, 1]`` of the pixel centres, row-major ``(H*W, 3)``."""
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)])
    rays = np.linalg.inv(camera.K) @ pixels
    return (camera.world_to_cam[:3, :3].T @ rays).T


def _project(points: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Pixel ``u, v`` and depth ``z`` (each ``(N,)``) of world points ``(N, 3)``."""
    cam = camera.world_to_cam[:3, :3] @ points.T + camera.world_to_cam[:3, 3:4]  # (3, N): fast layout
    z = cam[2]
    safe = np.where(np.abs(z) > 1e-9, z, 1e-9)
    pixels = camera.K @ cam
    return pixels[0] / safe, pixels[1] / safe, z


def _backproject(depth: np.ndarray, camera: Camera, stride: int) -> np.ndarray:
    """World points ``(N, 3)`` of the pixels ``[::stride, ::stride]`` with depth > 0."""
    v, u = np.mgrid[0 : depth.shape[0] : stride, 0 : depth.shape[1] : stride]
    d = depth[v, u].astype(np.float64)
    valid = d > 0
    pixels = np.stack([u[valid], v[valid], np.ones(valid.sum())]).astype(np.float64)
    cam = (np.linalg.inv(camera.K) @ pixels) * d[valid]
    return (cam - camera.world_to_cam[:3, 3:4]).T @ camera.world_to_cam[:3, :3]


def _depth_agrees(points: np.ndarray, depth: np.ndarray, camera: Camera, rel_tol: float) -> np.ndarray:
    """Bool ``(N,)``: the points project into ``depth`` at a pixel whose depth matches theirs."""
    u, v, z = _project(points, camera)
    col, row = np.round(u).astype(np.int64), np.round(v).astype(np.int64)
    inside = (z > 0) & (col >= 0) & (col < depth.shape[1]) & (row >= 0) & (row < depth.shape[0])
    agrees = np.zeros(len(points), dtype=bool)
    found = depth[row[inside], col[inside]]
    agrees[inside] = (found > 0) & (np.abs(z[inside] - found) <= rel_tol * found)
    return agrees


def _light(name: str) -> Light:
    if name not in LIGHTS:
        raise ConfigError("lights", "names among " + ", ".join(LIGHTS), repr(name))
    return LIGHTS[name]


def _light_direction(light: Light, camera: Camera) -> np.ndarray:
    direction = _unit(np.asarray(light.direction, dtype=np.float64)[None])[0]
    if light.frame == "camera":
        direction = camera.world_to_cam[:3, :3].T @ direction
    return direction


def _floats3(values) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in values)
    return x, y, z


def _floats5(values) -> tuple[float, float, float, float, float]:
    a, b, c, d, e = (float(v) for v in values)
    return a, b, c, d, e


def _sum_in_order(arrays: list[np.ndarray]) -> np.ndarray:
    """``arrays[0] + arrays[1] + ...``, left to right (as ``sum``: the same rounding)."""
    total = arrays[0]
    for array in arrays[1:]:
        total = total + array
    return total


def _block_mean(image: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return image
    total = _sum_in_order([image[i::factor, j::factor] for i in range(factor) for j in range(factor)])
    return (total / factor**2).astype(np.float32)


def _unit(vectors: np.ndarray) -> np.ndarray:
    vectors = np.asarray(vectors, dtype=np.float64)
    return vectors / np.maximum(np.linalg.norm(vectors, axis=-1, keepdims=True), 1e-12)


# --------------------------------------------------------------------------- helpers: config, output


def _num_sources(config: SyntheticConfig) -> int:
    return min(config.num_sources, config.num_views - 1)


def _check_output_dir(out_dir: Path) -> None:
    if not out_dir.exists():
        return
    if not out_dir.is_dir():
        raise DatasetFormatError(out_dir, "a folder to write the synthetic dataset into", found="a file")
    if any(out_dir.iterdir()) and not (out_dir / "synthetic.json").is_file():
        raise DatasetFormatError(out_dir, "an empty folder or an earlier synthetic output (with synthetic.json) to replace", found="other files")


def _rounded(values) -> list[float]:
    return [round(float(v), 4) for v in values]


def _span(scans: list[str]) -> str:
    if not scans:
        return "none"
    return scans[0] if len(scans) == 1 else f"{scans[0]}..{scans[-1]}"


def _wh(size: list[int]) -> str:
    return f"{size[0]}x{size[1]}"
