"""CPU ray casting of a scene with open3d: :class:`Hits`, :class:`Renderer` (tracing,
shading under a :class:`Light`, visibility), :func:`render_view`, and the co-visibility
scores of pair.txt. The ray of pixel ``(u, v)`` (pixel centres on integer coordinates)
starts at the camera centre with direction ``R^T K^{-1} [u, v, 1]``; with that
unnormalised direction open3d's hit distance *is* the camera-frame depth ``z``, so depth
maps are exact up to float32 and the tessellation."""

from __future__ import annotations

import dataclasses

import numpy as np

from umvs.data.synthetic._arrays import sum_in_order, unit
from umvs.data.synthetic.cameras import backproject, depth_agrees, pixel_directions, project, supersampled
from umvs.data.synthetic.presets import LIGHTS, Light
from umvs.data.synthetic.scene import Scene, primitive_mesh
from umvs.errors import ConfigError
from umvs.io.cams import Camera
from umvs.io.view_selection import scores_from_points

#: Colour where a ray hits nothing: near-black and textureless, like DTU's background
#: (the paper's "invalid supervision in background").
BACKGROUND_RGB = (0.02, 0.02, 0.025)

#: A point is seen by a camera when the first hit on the ray to it lies within this
#: fraction of its distance (float32 ray casting is exact to ~1e-6).
VISIBILITY_REL_TOL = 1e-4

#: Shadow rays start this far (mm) above the surface so that they miss it.
SHADOW_RAY_OFFSET_MM = 0.2


# --------------------------------------------------------------------------- rendering


@dataclasses.dataclass
class Hits:
    """What the rays of one image hit; every array ``(H, W, ...)``.

    ``depth`` is camera-frame z (float32); the background is 0 in every array, -1 in
    ``object_id``; ``albedo`` is all zeros when traced without shading.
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
        >>> from umvs.data.synthetic import make_cameras, make_scene, micro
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
        shading_hits = (
            hits if supersample == 1 else self.trace(supersampled(camera, supersample), width * supersample, height * supersample)
        )
        images = [_block_mean(self.shade(shading_hits, camera, _light(name)), supersample) for name in lights]
        return hits, images

    def trace(self, camera: Camera, width: int, height: int, shading: bool = True) -> Hits:
        """Cast the ray through every pixel centre; ``camera.K`` is for ``width x height``.
        Without ``shading`` the albedo is left at zero (it is only needed to shade)."""
        directions = pixel_directions(camera, width, height)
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
        return Hits(
            depth.reshape(image), points.reshape(vectors), normals.reshape(vectors), object_id.reshape(image), albedo.reshape(vectors)
        )

    def shade(self, hits: Hits, camera: Camera, light: Light) -> np.ndarray:
        """Float32 RGB ``(H, W, 3)`` of ``hits`` under ``light`` (see :class:`Light`)."""
        to_light = _light_direction(light, camera)
        cosine = (hits.normals * to_light).sum(axis=-1)
        lit = np.clip(cosine, 0.0, None)
        if light.shadows:
            lit = lit * ~self._in_shadow(hits, to_light)
        radiance = hits.albedo * (light.ambient + light.diffuse * lit)[..., None]
        if light.specular > 0:
            to_eye = unit(camera.center - hits.points.reshape(-1, 3)).reshape(hits.points.shape)
            reflected = 2.0 * cosine[..., None] * hits.normals - to_light
            highlight = np.clip((reflected * to_eye).sum(axis=-1), 0.0, None) ** light.shininess
            radiance = radiance + (light.specular * highlight * (lit > 0))[..., None]
        image = np.clip(radiance * np.asarray(light.color) * light.gain, 0.0, 1.0)
        image[~hits.mask] = BACKGROUND_RGB
        return image.astype(np.float32)

    def visible(self, points: np.ndarray, camera: Camera, width: int, height: int) -> np.ndarray:
        """Bool ``(N,)``: which world points ``(N, 3)`` (on the surfaces) the camera sees:
        inside its ``width x height`` image and not occluded."""
        u, v, z = project(points, camera)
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


# --------------------------------------------------------------------------- co-visibility


def covisibility_scores(depths: list[np.ndarray], cameras: list[Camera], rel_tol: float = 0.01, stride: int = 1) -> np.ndarray:
    """MVSNet's view-selection scores ``(V, V)`` from ground-truth depth.

    Every view's depth ``(h, w)`` (pixels ``[::stride, ::stride]``, ``cameras`` with
    ``K`` at that resolution) is back-projected; a point counts as seen by another view
    where it projects inside that view and its depth agrees with that view's depth
    within ``rel_tol``. The points and their visibility are scored with
    :func:`umvs.io.view_selection.scores_from_points`.
    """
    points, visible = [], []
    for ref, (depth, camera) in enumerate(zip(depths, cameras)):
        world = backproject(depth, camera, stride)
        seen = np.stack([depth_agrees(world, d, c, rel_tol) for d, c in zip(depths, cameras)])
        seen[ref] = True
        points.append(world)
        visible.append(seen)
    centers = np.stack([c.center for c in cameras])
    return scores_from_points(np.concatenate(points), np.concatenate(visible, axis=1), centers)


# --------------------------------------------------------------------------- helpers: shading


def _light(name: str) -> Light:
    if name not in LIGHTS:
        raise ConfigError("lights", "names among " + ", ".join(LIGHTS), repr(name))
    return LIGHTS[name]


def _light_direction(light: Light, camera: Camera) -> np.ndarray:
    direction = unit(np.asarray(light.direction, dtype=np.float64)[None])[0]
    if light.frame == "camera":
        direction = camera.world_to_cam[:3, :3].T @ direction
    return direction


def _block_mean(image: np.ndarray, factor: int) -> np.ndarray:
    if factor == 1:
        return image
    total = sum_in_order([image[i::factor, j::factor] for i in range(factor) for j in range(factor)])
    return (total / factor**2).astype(np.float32)
