"""Pictures of point clouds (umvs.eval.preview): the projected-point renderer on clouds
with known projections, the cameras that frame a cloud, DTU's distance-coloured error
clouds (umvs.eval.pointcloud), and ``umvs view``."""

from __future__ import annotations

import numpy as np
import pytest

from jobs.cli import main
from umvs.errors import UMVSError
from umvs.eval import preview as preview_module
from umvs.eval.pointcloud import (
    ERROR_BEYOND_RGB,
    ERROR_UNEVALUATED_RGB,
    dtu_metrics,
    error_cloud_paths,
    error_colors,
)
from umvs.eval.preview import (
    BACKGROUND_RGB,
    CAPTION_PX,
    GAP_PX,
    Camera,
    hints_from_cameras,
    orbit_cameras,
    preview,
    render_points,
    render_views,
    view_clouds,
)
from umvs.io.dtu_eval import DTUEvalLayout, ObsMask, write_obs_mask, write_plane, write_stl
from umvs.io.images import load_image
from umvs.io.ply import read_ply, write_ply

WIDTH, HEIGHT, FOCAL = 64, 48, 40.0


def _camera(world_to_cam=None):
    K = np.array([[FOCAL, 0.0, (WIDTH - 1) / 2], [0.0, FOCAL, (HEIGHT - 1) / 2], [0.0, 0.0, 1.0]])
    return Camera(K=K, world_to_cam=np.eye(4) if world_to_cam is None else world_to_cam, width=WIDTH, height=HEIGHT)


def _read_png(path):
    """A PNG as written: ``uint8 (H, W, 3)`` RGB."""
    return load_image(path)[..., ::-1]


def _lit(image):
    return np.any(image != BACKGROUND_RGB, axis=2)


def test_points_on_a_plane_land_where_the_camera_projects_them():
    camera = _camera()
    pixels = np.array([[3, 5], [60, 2], [31, 23], [10, 40], [63, 47]])  # (col, row)
    depth = 4.0
    points = np.column_stack([(pixels - [camera.K[0, 2], camera.K[1, 2]]) * depth / FOCAL, np.full(len(pixels), depth)])
    colors = (np.arange(len(pixels))[:, None] * [40, 20, 10] + [30, 60, 90]).astype(np.uint8)
    image = render_points(points, colors, camera, point_radius=0)
    for (col, row), color in zip(pixels, colors):
        assert image[row, col].tolist() == color.tolist()
    assert _lit(image).sum() == len(pixels)
    # a splat of radius 1 covers the 3 x 3 pixels around each projection (clipped at the border)
    splatted = _lit(render_points(points[2:3], colors[2:3], camera, point_radius=1))
    assert splatted.sum() == 9 and splatted[22:25, 30:33].all()


def test_the_nearest_point_wins_a_pixel_and_points_behind_are_not_drawn():
    camera = _camera()
    ray = np.array([0.25, -0.5, 1.0])
    points = np.stack([ray * 6.0, ray * 2.0, ray * 4.0, -ray * 3.0])  # the last one is behind the camera
    colors = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 0]], dtype=np.uint8)
    image = render_points(points, colors, camera, point_radius=2)
    col, row = np.rint(camera.K[:2, :2] @ ray[:2] + camera.K[:2, 2]).astype(int)
    assert image[row, col].tolist() == [0, 255, 0]
    assert _lit(image).sum() == 25 and not np.any(np.all(image == [255, 255, 0], axis=2))


def test_an_empty_cloud_is_a_clear_error():
    with pytest.raises(UMVSError, match="empty point cloud"):
        preview({"scan1": (np.zeros((0, 3)), None)})
    with pytest.raises(UMVSError, match="at least one point cloud"):
        preview({})
    with pytest.raises(UMVSError, match="nan/inf"):
        orbit_cameras(np.array([[0.0, 0.0, np.nan]]))


def test_orbit_cameras_frame_the_whole_cloud_from_the_hinted_side():
    directions = np.random.default_rng(0).normal(size=(2000, 3))
    cloud = 30.0 * directions / np.linalg.norm(directions, axis=1, keepdims=True) + [100.0, -50.0, 700.0]
    view_from, up = np.array([0.0, 0.0, -1.0]), np.array([0.0, -1.0, 0.0])
    cameras = orbit_cameras(cloud, 3, (WIDTH, HEIGHT), view_from=view_from, up=up)
    centre = np.median(cloud, axis=0)
    for camera in cameras:
        image = render_points(cloud, None, camera, point_radius=0)
        border = np.concatenate([_lit(image)[[0, -1]].ravel(), _lit(image)[:, [0, -1]].ravel()])
        assert _lit(image).sum() > 300 and not border.any()  # framed, with a margin
    middle = cameras[1].world_to_cam
    eye = -middle[:3, :3].T @ middle[:3, 3]
    np.testing.assert_allclose((eye - centre) / np.linalg.norm(eye - centre), view_from, atol=1e-9)
    above = centre + 10.0 * up
    u, v, w = middle[:3, :3] @ above + middle[:3, 3]
    assert v / w < 0  # the up hint points up in the image
    side = cameras[0].world_to_cam
    assert not np.allclose(side, middle)


def test_hints_from_cameras_point_toward_the_cameras():
    down = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])  # rows: camera x, y, z in world; looks along +y
    world_to_cams = []
    for x in (-10.0, 10.0):
        world_to_cam = np.eye(4)
        world_to_cam[:3, :3] = down
        world_to_cam[:3, 3] = -down @ np.array([x, -100.0, 0.0])
        world_to_cams.append(world_to_cam)
    hints = hints_from_cameras(np.stack(world_to_cams), np.zeros((5, 3)))
    np.testing.assert_allclose(hints["view_from"], [0.0, -100.0, 0.0])
    np.testing.assert_allclose(hints["up"], [0.0, 0.0, 1.0])


def test_preview_stacks_one_captioned_row_per_cloud_seen_by_the_same_cameras():
    cloud = np.random.default_rng(1).uniform(-1, 1, size=(500, 3))
    image = preview(
        {"cloud": (cloud, None), "half": (cloud[:250], np.full((250, 3), 200, np.uint8)), "none": (np.zeros((0, 3)), None)},
        num_views=2,
        size=(40, 30),
        renderer="points",
        point_radius=0,
    )
    assert image.shape == (3 * (CAPTION_PX + 30) + 2 * GAP_PX, 2 * 40 + GAP_PX, 3) and image.dtype == np.uint8
    for view in range(2):
        columns = slice(view * (40 + GAP_PX), view * (40 + GAP_PX) + 40)
        rows = [image[k * (CAPTION_PX + 30 + GAP_PX) + CAPTION_PX :][:30, columns] for k in range(3)]
        assert _lit(rows[0]).sum() > _lit(rows[1]).sum() > 0 and _lit(rows[2]).sum() == 0
        assert np.all(_lit(rows[1]) <= _lit(rows[0]))  # the same cameras: the half lies within the whole


def test_render_views_colours_an_uncoloured_cloud_by_depth_alike_in_every_view():
    cloud = np.random.default_rng(2).uniform(-1, 1, size=(300, 3))
    cameras = orbit_cameras(cloud, 2, (48, 36))
    views = render_views(cloud, None, cameras, renderer="points", point_radius=0)
    colours = [{tuple(c) for c in view[_lit(view)]} for view in views]
    assert len(colours[0]) > 20 and len(colours[0] & colours[1]) > 10


def test_open3d_renders_where_gl_works_else_auto_falls_back_to_projected_points():
    cloud = np.random.default_rng(4).uniform(-1, 1, size=(300, 3))
    colors = np.full((300, 3), 220, np.uint8)
    cameras = orbit_cameras(cloud, 1, (48, 36))
    points = render_views(cloud, colors, cameras, renderer="points", point_radius=1)[0]
    auto = render_views(cloud, colors, cameras, renderer="auto", point_radius=1)[0]
    if preview_module.gl_available():
        rendered = render_views(cloud, colors, cameras, renderer="open3d", point_radius=1)[0]
        assert rendered.shape == points.shape and np.array_equal(auto, rendered)
        assert (_lit(rendered) & _lit(points)).sum() > 0.5 * _lit(points).sum()  # the same cameras see the same points
    else:
        assert np.array_equal(auto, points)
        with pytest.raises(UMVSError, match="no working GL"):
            render_views(cloud, colors, cameras, renderer="open3d")


@pytest.fixture()
def plane_eval(tmp_path):
    """DTU evaluation files of scan 3: an stl grid on z = 0 (40 x 40, spacing 1), its
    corner x + y <= 4.5 below the ground plane; the observation mask is x < 29."""
    x, y = np.meshgrid(np.arange(40.0), np.arange(40.0))
    stl = np.stack([x.ravel(), y.ravel(), np.zeros(x.size)], axis=1)
    layout = DTUEvalLayout(tmp_path / "eval")
    write_stl(layout.stl(3), stl)
    bounds = np.array([[-10.0, -10.0, -30.0], [50.0, 50.0, 30.0]])
    mask = np.ones((31, 31, 31), dtype=bool)
    mask[20:] = False  # voxels of x >= 30 (resolution 2, from -10)
    write_obs_mask(layout.obs_mask(3), ObsMask(mask, bounds, 2.0))
    write_plane(layout.plane(3), np.array([1.0, 1.0, 0.0, -4.5]))
    return tmp_path / "eval", stl


def test_error_colours_blend_white_to_red_then_green_beyond_max_dist():
    colours = error_colors([0.0, 10.0, 19.0, 20.0, np.inf], max_dist=20.0)
    assert colours.dtype == np.uint8
    assert colours.tolist() == [[255, 255, 255], [255, 128, 128], [255, 13, 13], list(ERROR_BEYOND_RGB), list(ERROR_BEYOND_RGB)]
    with pytest.raises(UMVSError, match="nan"):
        error_colors([np.nan])


def test_dtu_metrics_writes_its_own_distances_as_error_clouds(plane_eval, tmp_path):
    eval_root, stl = plane_eval
    estimate = stl[::2] + [0.0, 0.0, 0.5]  # every other stl point, 0.5 above
    estimate[:40, 2] += 25.0  # in the mask, beyond max_dist from every stl point
    plain = dtu_metrics(estimate, 3, eval_root)
    metrics = dtu_metrics(estimate, 3, eval_root, error_clouds=tmp_path / "errors")
    assert metrics == plain
    data_to_stl, stl_to_data = error_cloud_paths(tmp_path / "errors", 3)
    xyz, rgb = read_ply(data_to_stl)
    assert len(xyz) == metrics["num_points_downsampled"]
    outside = xyz[:, 0] >= 29.0
    assert np.all(rgb[outside] == ERROR_UNEVALUATED_RGB) and (~outside).sum() == metrics["num_points_in_mask"]
    inside_rgb, inside_xyz = rgb[~outside], xyz[~outside]
    far = inside_xyz[:, 2] > 10.0
    assert np.all(inside_rgb[far] == ERROR_BEYOND_RGB)
    assert np.all(inside_rgb[~far] == error_colors([0.5])[0])
    xyz, rgb = read_ply(stl_to_data)
    assert len(xyz) == len(stl)
    below = xyz[:, 0] + xyz[:, 1] <= 4.5
    assert np.all(rgb[below] == ERROR_UNEVALUATED_RGB) and (~below).sum() == metrics["num_stl_evaluated"]
    hit = np.isin(xyz[:, :2] @ [1, 1000], (stl[::2][40:, :2] @ [1, 1000]))
    assert np.all(rgb[hit & ~below] == error_colors([0.5])[0])  # the stl points the estimate covers


def test_umvs_view_writes_a_png_where_there_is_no_display(tmp_path, monkeypatch, capsys):
    cloud = np.random.default_rng(3).uniform(-1, 1, size=(400, 3)).astype(np.float32)
    ply = write_ply(tmp_path / "cloud.ply", cloud, np.full((400, 3), 180, np.uint8))
    other = write_ply(tmp_path / "errors.ply", cloud[:100])
    out = tmp_path / "shown.png"
    assert main(["view", str(ply), str(other), "--out", str(out), "--views", "2", "--size", "50x40", "--renderer", "points"]) == 0
    assert f"preview written to {out}" in capsys.readouterr().out
    image = _read_png(out)
    assert image.shape == (2 * (CAPTION_PX + 40) + GAP_PX, 2 * 50 + GAP_PX, 3) and _lit(image).sum() > 100
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    assert main(["view", str(ply), "--renderer", "points"]) == 0
    assert _read_png(tmp_path / "cloud.png").shape[:2] == (CAPTION_PX + 240, 3 * 320 + 2 * GAP_PX)
    with pytest.raises(SystemExit):
        main(["view", str(ply), "--size", "50"])  # expected WIDTHxHEIGHT
    assert main(["view", str(write_ply(tmp_path / "empty.ply", np.zeros((0, 3))))]) == 2
    assert "empty point cloud" in capsys.readouterr().err


def test_umvs_view_opens_a_window_where_a_display_exists(tmp_path, monkeypatch):
    shown = []
    monkeypatch.setattr(preview_module, "_open_window", lambda clouds, title: shown.append((len(clouds), title)))
    monkeypatch.setenv("DISPLAY", ":0")
    ply = write_ply(tmp_path / "cloud.ply", np.eye(3))
    assert view_clouds([ply]) is None and shown == [(1, "cloud.ply")]
    assert view_clouds([ply], tmp_path / "out.png", renderer="points") == tmp_path / "out.png"  # --out: a PNG anyway
