"""Camera geometry: round trips, analytic plane cases, Depth2Flow, gradchecks."""

import math

import pytest
import torch

from umvs import geometry
from umvs.errors import ShapeError


def _look_at(center, target=(0.0, 0.0, 0.0), up=(0.0, -1.0, 0.0), dtype=torch.float64):
    """world_to_cam (4, 4) of a camera at ``center`` looking at ``target``."""
    center = torch.tensor(center, dtype=dtype)
    forward = torch.tensor(target, dtype=dtype) - center
    forward = forward / forward.norm()
    right = torch.linalg.cross(forward, torch.tensor(up, dtype=dtype))
    right = right / right.norm()
    down = torch.linalg.cross(forward, right)
    R = torch.stack([right, down, forward])
    T = torch.eye(4, dtype=dtype)
    T[:3, :3] = R
    T[:3, 3] = -R @ center
    return T


def _intrinsics(width, height, focal, dtype=torch.float64):
    return torch.tensor([[focal, 0, (width - 1) / 2], [0, focal, (height - 1) / 2], [0, 0, 1]], dtype=dtype)


def _texture(points):
    """A smooth procedural texture of world points ``(..., 3)`` → ``(..., 3)``."""
    x, y = points[..., 0], points[..., 1]
    return torch.stack(
        [
            0.5 + 0.4 * torch.sin(0.021 * x) * torch.cos(0.017 * y),
            0.5 + 0.4 * torch.cos(0.013 * x + 0.3),
            0.5 + 0.4 * torch.sin(0.011 * y + 0.007 * x),
        ],
        dim=-1,
    )


def _render_plane(world_to_cam, K, height, width, plane_z=0.0):
    """Image and depth of the textured plane z = plane_z seen by one camera."""
    cam_to_world = torch.linalg.inv(world_to_cam)
    rays = torch.linalg.inv(K) @ geometry.pixel_grid(height, width, dtype=K.dtype)  # camera frame, z = 1
    dirs = cam_to_world[:3, :3] @ rays
    origin = cam_to_world[:3, 3:4]
    t = (plane_z - origin[2]) / dirs[2]  # camera z == t because rays have z = 1
    points = origin + dirs * t
    image = _texture(points.T).T.reshape(3, height, width)
    return image, t.reshape(height, width)


class TestProjection:
    def test_project_backproject_roundtrip(self):
        K = _intrinsics(40, 30, 35.0).unsqueeze(0)
        depth = torch.rand(1, 30, 40, dtype=torch.float64) * 5 + 1
        points = geometry.backproject(depth, K).reshape(1, 3, -1)
        pixels, z = geometry.project(points, K)
        grid = geometry.pixel_grid(30, 40, dtype=torch.float64)[:2]
        assert torch.allclose(pixels[0], grid, atol=1e-9)
        assert torch.allclose(z[0], depth.reshape(-1), atol=1e-12)

    def test_relative_transform_maps_ref_points_into_source(self):
        ref = _look_at((0, -50, -500.0))
        src = _look_at((80, -40, -480.0))
        world_point = torch.tensor([10.0, 5.0, 3.0, 1.0], dtype=torch.float64)
        ref_to_src = geometry.relative_transform(ref, src)
        assert torch.allclose(ref_to_src @ (ref @ world_point), src @ world_point, atol=1e-9)

    def test_scale_intrinsics_matches_subsampled_depth(self):
        K = _intrinsics(64, 48, 50.0).unsqueeze(0)
        depth = torch.rand(1, 48, 64, dtype=torch.float64) + 1
        full = geometry.backproject(depth, K)[:, :, ::4, ::4]
        quarter = geometry.backproject(depth[:, ::4, ::4], geometry.scale_intrinsics(K, 0.25))
        assert torch.allclose(full, quarter, atol=1e-9)

    def test_shape_errors(self):
        K = _intrinsics(8, 8, 10.0).unsqueeze(0)
        with pytest.raises(ShapeError, match="depth"):
            geometry.backproject(torch.ones(1, 1, 8, 8), K)


class TestPlaneSweep:
    @pytest.fixture
    def scene(self):
        height, width = 24, 32
        K = _intrinsics(width, height, 30.0)
        ref = _look_at((0.0, -20.0, -300.0), target=(0, 0, 0))
        src = _look_at((40.0, -10.0, -290.0), target=(0, 0, 0))
        ref_img, ref_depth = _render_plane(ref, K, height, width)
        src_img, _ = _render_plane(src, K, height, width)
        return dict(K=K, ref=ref, src=src, ref_img=ref_img, ref_depth=ref_depth, src_img=src_img)

    def test_inverse_warp_at_true_depth_reproduces_reference(self, scene):
        K = scene["K"].unsqueeze(0)
        ref_to_src = geometry.relative_transform(scene["ref"], scene["src"]).unsqueeze(0)
        warped, valid = geometry.inverse_warp(scene["src_img"][None], scene["ref_depth"][None], K, K, ref_to_src)
        valid = valid[0, 0] > 0
        assert valid.float().mean() > 0.5
        # Bilinear interpolation of a smooth texture: small error wherever visible.
        error = (warped[0] - scene["ref_img"]).abs().amax(0)[valid]
        assert error.max() < 0.02

    def test_inverse_warp_at_wrong_depth_does_not(self, scene):
        K = scene["K"].unsqueeze(0)
        ref_to_src = geometry.relative_transform(scene["ref"], scene["src"]).unsqueeze(0)

        def mean_error(scale):
            warped, valid = geometry.inverse_warp(scene["src_img"][None], scene["ref_depth"][None] * scale, K, K, ref_to_src)
            return (warped[0] - scene["ref_img"]).abs().amax(0)[valid[0, 0] > 0].mean()

        assert mean_error(1.1) > 5 * mean_error(1.0)

    def test_homography_warp_equals_inverse_warp_per_plane(self, scene):
        """A fronto-parallel hypothesis d is the inverse warp with constant depth d."""
        K = scene["K"].unsqueeze(0)
        ref_to_src = geometry.relative_transform(scene["ref"], scene["src"]).unsqueeze(0)
        hypotheses = torch.tensor([[250.0, 300.0, 350.0]], dtype=torch.float64)
        volume = geometry.homography_warp(scene["src_img"][None], K, K, ref_to_src, hypotheses)
        assert volume.shape == (1, 3, 3, 24, 32)
        for i, d in enumerate(hypotheses[0]):
            warped, _ = geometry.inverse_warp(
                scene["src_img"][None], torch.full((1, 24, 32), float(d), dtype=torch.float64), K, K, ref_to_src
            )
            assert torch.allclose(volume[:, :, i], warped, atol=1e-9)

    def test_homography_warp_identity_for_same_camera(self, scene):
        K = scene["K"].unsqueeze(0)
        identity = torch.eye(4, dtype=torch.float64).unsqueeze(0)
        feature = torch.rand(1, 4, 24, 32, dtype=torch.float64)
        volume = geometry.homography_warp(feature, K, K, identity, torch.tensor([[100.0, 900.0]], dtype=torch.float64))
        assert torch.allclose(volume[:, :, 0], feature, atol=1e-9)
        assert torch.allclose(volume[:, :, 1], feature, atol=1e-9)

    def test_per_pixel_hypotheses_match_shared_planes(self, scene):
        K = scene["K"].unsqueeze(0)
        ref_to_src = geometry.relative_transform(scene["ref"], scene["src"]).unsqueeze(0)
        planes = torch.tensor([[280.0, 320.0]], dtype=torch.float64)
        shared = geometry.homography_warp(scene["src_img"][None], K, K, ref_to_src, planes)
        per_pixel = geometry.homography_warp(scene["src_img"][None], K, K, ref_to_src, planes[:, :, None, None].expand(1, 2, 24, 32))
        assert torch.allclose(shared, per_pixel)

    def test_points_behind_source_camera_are_zero(self):
        K = _intrinsics(8, 6, 5.0).unsqueeze(0)
        flip = torch.eye(4, dtype=torch.float64)
        flip[0, 0] = flip[2, 2] = -1.0  # source camera looks the other way
        volume = geometry.homography_warp(
            torch.ones(1, 1, 6, 8, dtype=torch.float64), K, K, flip.unsqueeze(0), torch.tensor([[5.0]], dtype=torch.float64)
        )
        assert volume.abs().max() == 0


class TestDepthToFlow:
    def test_flow_equals_projection_of_gt_points(self):
        height, width = 20, 28
        K = _intrinsics(width, height, 25.0)
        ref, src = _look_at((0.0, -30.0, -250.0)), _look_at((-35.0, -20.0, -260.0))
        _, depth = _render_plane(ref, K, height, width)
        flow = geometry.depth_to_flow(depth[None], K[None], K[None], geometry.relative_transform(ref, src)[None])
        # Independent route: world points from the ref camera, projected by src's P = K [R|t].
        world = torch.linalg.inv(ref) @ torch.cat(
            [geometry.backproject(depth[None], K[None]).reshape(3, -1), torch.ones(1, height * width, dtype=torch.float64)]
        )
        projected = K @ (src @ world)[:3]
        expected = projected[:2] / projected[2:] - geometry.pixel_grid(height, width, dtype=torch.float64)[:2]
        assert torch.allclose(flow[0].reshape(2, -1), expected, atol=1e-8)

    def test_flow_warp_with_depth_flow_equals_inverse_warp(self):
        height, width = 20, 28
        K = _intrinsics(width, height, 25.0)
        ref, src = _look_at((0.0, -30.0, -250.0)), _look_at((30.0, -20.0, -255.0))
        src_img, _ = _render_plane(src, K, height, width)
        _, depth = _render_plane(ref, K, height, width)
        ref_to_src = geometry.relative_transform(ref, src)[None]
        flow = geometry.depth_to_flow(depth[None], K[None], K[None], ref_to_src)
        by_flow = geometry.flow_warp(src_img[None], flow)
        by_depth, _ = geometry.inverse_warp(src_img[None], depth[None], K[None], K[None], ref_to_src)
        assert torch.allclose(by_flow, by_depth, atol=1e-9)


class TestGradcheck:
    def _inputs(self):
        torch.manual_seed(0)
        K = _intrinsics(6, 5, 6.0).unsqueeze(0)
        ref_to_src = geometry.relative_transform(_look_at((0, 0, -20.0)), _look_at((1.5, 0.3, -19.0))).unsqueeze(0)
        image = torch.rand(1, 2, 5, 6, dtype=torch.float64, requires_grad=True)
        depth = (torch.rand(1, 5, 6, dtype=torch.float64) * 2 + 19).requires_grad_(True)
        return K, ref_to_src, image, depth

    def test_inverse_warp(self):
        K, ref_to_src, image, depth = self._inputs()
        assert torch.autograd.gradcheck(lambda i, d: geometry.inverse_warp(i, d, K, K, ref_to_src)[0], (image, depth))

    def test_homography_warp(self):
        K, ref_to_src, image, _ = self._inputs()
        hypotheses = torch.tensor([[19.0, 20.5, 21.3]], dtype=torch.float64, requires_grad=True)
        assert torch.autograd.gradcheck(lambda i, h: geometry.homography_warp(i, K, K, ref_to_src, h), (image, hypotheses))

    def test_depth_to_flow(self):
        K, ref_to_src, _, depth = self._inputs()
        assert torch.autograd.gradcheck(lambda d: geometry.depth_to_flow(d, K, K, ref_to_src), (depth,))


def test_pixel_grid_layout():
    grid = geometry.pixel_grid(3, 4)
    assert grid.shape == (3, 12)
    assert grid[0, 5] == 1 and grid[1, 5] == 1 and math.isclose(float(grid[2].sum()), 12.0)
