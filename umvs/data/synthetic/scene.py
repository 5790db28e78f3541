"""Scene description and sampling: :class:`Texture`, :class:`Primitive`, :class:`Scene`,
:func:`make_scene` (random object placement from the seed), the primitives' meshes,
points sampled on them with their albedo, and DTU's ObsMask and Plane of a scene."""

from __future__ import annotations

import colorsys
import dataclasses
import math
from typing import Any, Literal

import numpy as np
import scipy.ndimage

from umvs.data.synthetic._arrays import unit
from umvs.data.synthetic.presets import SyntheticConfig
from umvs.io.dtu_eval import ObsMask

#: Largest gap (mm) allowed between a sphere/torus mesh and its analytic surface.
TESSELLATION_TOLERANCE_MM = 0.05

#: Grid spacing of height-field meshes (mm): ripples of >= 20 mm wavelength are then
#: interpolated to within about TESSELLATION_TOLERANCE_MM.
HEIGHTFIELD_SPACING_MM = 0.7

#: Sinusoids summed per texture: enough for a noise-like, non-repeating pattern.
TEXTURE_WAVES = 16

#: Step (mm) of the central differences that give height-field normals.
NORMAL_STEP_MM = 1e-3

#: Gap (mm) kept between the footprints of two objects, and from the ground's edge.
OBJECT_GAP_MM = 6.0

#: Placement attempts before an object is shrunk and tried again.
PLACEMENT_TRIES = 50

#: Object kinds; a scene with at least this many objects has one of each.
OBJECT_KINDS = ("box", "sphere", "torus", "heightfield")

#: Seed offsets of the random streams derived from (seed, scene index): the scene's
#: objects, and the points sampled on them for DTU's evaluation files.
SCENE_STREAM, EVAL_STREAM = 0, 1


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
            return unit(points - center)
        if self.kind == "torus":
            offset = points - center
            ring = unit(offset * [1.0, 1.0, 0.0]) * self.size[0]
            return unit(offset - ring)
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
        info: dict[str, Any] = {
            "kind": self.kind,
            "center": _rounded(self.center),
            "size": _rounded(self.size),
            "yaw_deg": round(self.yaw_deg, 4),
        }
        if self.ripples:
            info["ripples"] = [_rounded(r) for r in self.ripples]
        return info

    def _heightfield_normal(self, points: np.ndarray) -> np.ndarray:
        x, y = points[:, 0], points[:, 1]
        step = NORMAL_STEP_MM
        dz_dx = (self.height_at(x + step, y) - self.height_at(x - step, y)) / (2 * step)
        dz_dy = (self.height_at(x, y + step) - self.height_at(x, y - step)) / (2 * step)
        return unit(np.stack([-dz_dx, -dz_dy, np.ones_like(dz_dx)], axis=1))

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
    rng = np.random.default_rng([config.seed, index, SCENE_STREAM])
    half = config.ground_half_size_mm
    ground = Primitive("ground", (0.0, 0.0, 0.0), (half, half), _random_texture(rng, config, ground=True))
    objects: list[Primitive] = []
    for kind in _object_kinds(rng, config.objects_per_scene):
        objects.append(_place_object(rng, kind, objects, config))
    return Scene(config.scans[index], (ground, *objects))


# --------------------------------------------------------------------------- meshes and surface points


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


# --------------------------------------------------------------------------- DTU eval: ObsMask and Plane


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
    directions = unit(rng.normal(size=(TEXTURE_WAVES, 3)))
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


# --------------------------------------------------------------------------- helpers: numbers


def _floats3(values) -> tuple[float, float, float]:
    x, y, z = (float(v) for v in values)
    return x, y, z


def _floats5(values) -> tuple[float, float, float, float, float]:
    a, b, c, d, e = (float(v) for v in values)
    return a, b, c, d, e


def _rounded(values) -> list[float]:
    return [round(float(v), 4) for v in values]
