"""Synthetic DTU-layout scenes: exact ground truth, determinism, complete layouts, eval files."""

import json

import numpy as np
import pytest
import scipy.io
import scipy.ndimage

from umvs import config as cfg_io
from umvs.data import synthetic
from umvs.errors import ConfigError, DatasetFormatError
from umvs.io import read_cam, read_image, read_mask, read_pairs, read_pfm
from umvs.io.dtu_eval import DTUEvalLayout, above_plane, read_obs_mask, read_plane, read_stl
from umvs.io.layouts import DTUTrainLayout, TestLayout, scan_number

# 12 views on 2 rings, 7 lights, one training scan and one held-out scan: the default's
# layout at a third of its generation time.
SMALL = cfg_io.replace(synthetic.default, num_scenes=1, num_holdout_scenes=1)

WIDTH, HEIGHT = SMALL.train_size
TESSELLATION = synthetic.TESSELLATION_TOLERANCE_MM


@pytest.fixture(scope="module")
def small_out(tmp_path_factory):
    root = tmp_path_factory.mktemp("synthetic") / "small"
    return root, synthetic.generate(SMALL, root)


@pytest.fixture(scope="module")
def micro_outs(tmp_path_factory):
    base = tmp_path_factory.mktemp("micro")
    first = synthetic.generate(synthetic.micro, base / "a")
    second = synthetic.generate(synthetic.micro, base / "b")
    other = synthetic.generate(cfg_io.replace(synthetic.micro, seed=1), base / "seed1")
    return base, (first, second, other)


# --------------------------------------------------------------------------- independent geometry


def _rays(camera, width, height):
    """Origins (3,) and unnormalised directions (H*W, 3) with z_cam = 1, from the cam alone."""
    R, t = camera.world_to_cam[:3, :3], camera.world_to_cam[:3, 3]
    v, u = np.mgrid[0:height, 0:width]
    pixels = np.stack([u.ravel(), v.ravel(), np.ones(u.size)]).astype(np.float64)
    return -R.T @ t, (R.T @ np.linalg.solve(camera.K, pixels)).T


def _ray_sphere(origin, dirs, center, radius):
    oc = origin - np.asarray(center)
    a = (dirs * dirs).sum(1)
    b = 2 * dirs @ oc
    c = oc @ oc - radius**2
    disc = b * b - 4 * a * c
    t = (-b - np.sqrt(np.maximum(disc, 0))) / (2 * a)
    return np.where((disc >= 0) & (t > 0), t, np.inf)


def _yaw(deg):
    c, s = np.cos(np.radians(deg)), np.sin(np.radians(deg))
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1.0]])


def _ray_box(origin, dirs, center, half, yaw_deg):
    R = _yaw(yaw_deg)
    o = R.T @ (origin - np.asarray(center))
    d = dirs @ R  # each row R^T d
    with np.errstate(divide="ignore", invalid="ignore"):
        t1, t2 = (-np.asarray(half) - o) / d, (np.asarray(half) - o) / d
    near = np.nanmax(np.minimum(t1, t2), axis=1)
    far = np.nanmin(np.maximum(t1, t2), axis=1)
    return np.where((near <= far) & (near > 0), near, np.inf)


def _ray_ground(origin, dirs, half):
    t = -origin[2] / dirs[:, 2]
    x, y = origin[0] + t * dirs[:, 0], origin[1] + t * dirs[:, 1]
    return np.where((t > 0) & (np.abs(x) <= half[0]) & (np.abs(y) <= half[1]), t, np.inf)


def _heightfield_z(p, x, y):
    """The height-field formula of Primitive's docstring, written again here."""
    c, s = np.cos(np.radians(p.yaw_deg)), np.sin(np.radians(p.yaw_deg))
    dx, dy = x - p.center[0], y - p.center[1]
    a, b = c * dx + s * dy, -s * dx + c * dy
    hx, hy, height = p.size
    bump = height + sum(amp * np.sin(kx * a + ky * b + ph) for amp, kx, ky, ph in p.ripples)
    window = (np.cos(np.pi * a / (2 * hx)) * np.cos(np.pi * b / (2 * hy))) ** 2
    return p.center[2] + np.where((np.abs(a) <= hx) & (np.abs(b) <= hy), window * bump, 0.0)


def _surface_distance(p, points):
    """Unsigned distance of points (N, 3) to the analytic surface of primitive p."""
    q = points - np.asarray(p.center)
    if p.kind == "sphere":
        return np.abs(np.linalg.norm(q, axis=1) - p.size[0])
    if p.kind == "torus":
        return np.abs(np.hypot(np.hypot(q[:, 0], q[:, 1]) - p.size[0], q[:, 2]) - p.size[1])
    if p.kind == "box":
        excess = np.abs(q @ _yaw(p.yaw_deg)) - np.asarray(p.size)
        return np.abs(np.linalg.norm(np.maximum(excess, 0), axis=1) + np.minimum(excess.max(axis=1), 0))
    if p.kind == "heightfield":
        return np.abs(points[:, 2] - _heightfield_z(p, points[:, 0], points[:, 1]))
    inside = (np.abs(q[:, 0]) <= p.size[0]) & (np.abs(q[:, 1]) <= p.size[1])
    return np.where(inside, np.abs(q[:, 2]), np.inf)


# --------------------------------------------------------------------------- ground truth


@pytest.mark.parametrize("scene_index, view", [(0, 2), (1, 9)])
def test_depth_agrees_with_analytic_ray_primitive_intersection(scene_index, view):
    scene = synthetic.make_scene(SMALL, scene_index)
    camera = synthetic.make_cameras(SMALL, WIDTH, HEIGHT)[view]
    out = synthetic.render_view(scene, camera, WIDTH, HEIGHT)
    depth, ids = out["depth"].ravel().astype(np.float64), out["object_id"].ravel()
    origin, dirs = _rays(camera, WIDTH, HEIGHT)
    analytic, firm = {}, {}  # firm: not grazing, where the mesh must match to the tolerance
    for index, p in enumerate(scene.primitives):
        if p.kind == "sphere":
            analytic[index] = t = _ray_sphere(origin, dirs, p.center, p.size[0])
            normal = (origin + np.nan_to_num(t, posinf=0.0)[:, None] * dirs - np.asarray(p.center)) / p.size[0]
            cosine = np.abs((normal * dirs).sum(1)) / np.linalg.norm(dirs, axis=1)
            firm[index] = np.isfinite(t) & (cosine > 0.2)
        elif p.kind == "box":
            analytic[index] = _ray_box(origin, dirs, p.center, p.size, p.yaw_deg)
        elif p.kind == "ground":
            analytic[index] = _ray_ground(origin, dirs, p.size)
        if index in analytic and index not in firm:
            firm[index] = np.isfinite(analytic[index])
    checked = 0
    for index, t in analytic.items():
        p, seen = scene.primitives[index], ids == index
        assert np.isfinite(t[seen]).all(), p.kind
        error = depth[seen] - t[seen]  # t is the camera z: the direction's z_cam is 1
        if p.kind == "sphere":
            # the inscribed mesh lies behind the sphere by at most the sag along the normal
            normal = (origin + t[seen, None] * dirs[seen] - np.asarray(p.center)) / p.size[0]
            cosine = np.abs((normal * dirs[seen]).sum(1)) / np.linalg.norm(dirs[seen], axis=1)
            assert error.min() > -0.01
            facing = firm[index][seen]
            assert facing.mean() > 0.8 and np.all(error[facing] < TESSELLATION / cosine[facing] + 0.01)
        else:
            assert np.abs(error).max() < 0.01, p.kind  # flat faces: exact up to float32
        checked += seen.sum()
    hit = depth > 0
    nearest = np.min(np.stack([np.where(firm[i], t, np.inf) for i, t in analytic.items()]), axis=0)
    # nothing analytic in front of the rendered surface (beyond a sphere's sag at cosine 0.2)
    assert np.all(depth[hit] <= nearest[hit] + TESSELLATION / 0.2 + 0.01)
    assert np.all(~np.isfinite(nearest[~hit]))  # the background is where no ray hits anything
    assert checked > 0.5 * hit.sum() and (~hit).sum() > 0
    # tori and height fields: the hit points lie on their analytic surfaces
    points = origin + depth[:, None] * dirs
    for index, p in enumerate(scene.primitives):
        if p.kind in ("torus", "heightfield") and (ids == index).any():
            assert _surface_distance(p, points[ids == index]).max() < 0.1, p.kind


def test_quarter_depth_is_full_depth_subsampled():
    scene = synthetic.make_scene(SMALL, 0)
    camera = synthetic.make_cameras(SMALL, WIDTH, HEIGHT)[4]
    full = synthetic.render_view(scene, camera, WIDTH, HEIGHT)["depth"]
    quarter = synthetic.render_view(scene, camera.scaled(0.25), WIDTH // 4, HEIGHT // 4)["depth"]
    sub = full[::4, ::4]
    assert quarter.shape == sub.shape == (HEIGHT // 4, WIDTH // 4)
    assert np.array_equal(quarter > 0, sub > 0)
    assert np.abs(quarter - sub).max() < 1e-2


def test_written_depth_is_the_render(small_out):
    root, _ = small_out
    scene = synthetic.make_scene(SMALL, 0)
    camera = synthetic.make_cameras(SMALL, WIDTH, HEIGHT)[7]
    depth = synthetic.render_view(scene, camera, WIDTH, HEIGHT)["depth"]
    train = DTUTrainLayout(root / "dtu_train")
    assert np.array_equal(read_pfm(train.depth_raw("scan1", 7)), depth)
    assert np.array_equal(read_pfm(train.depth("scan1", 7)), depth[::4, ::4])
    # the written 1/4 cam is the render camera scaled by 1/4
    assert np.allclose(read_cam(train.cam(7)).K, camera.scaled(0.25).K)
    assert np.allclose(read_cam(train.cam(7)).world_to_cam, camera.world_to_cam)


def test_texture_is_a_function_of_the_surface_point_and_lights_break_consistency():
    """Under the neutral light a surface point has the same colour from every view;
    the rig-mounted shadow light and the Phong highlight change it between views."""
    scene = synthetic.make_scene(SMALL, 0)
    renderer = synthetic.Renderer(scene)
    cams = synthetic.make_cameras(SMALL, WIDTH, HEIGHT)
    ref, src = cams[1], cams[3]
    hits = renderer.trace(ref, WIDTH, HEIGHT)
    both = hits.mask & renderer.visible(hits.points.reshape(-1, 3), src, WIDTH, HEIGHT).reshape(hits.mask.shape)
    assert both.sum() > 0.3 * hits.mask.sum()
    changes = {}
    for name in ("neutral", "warm", "shadow", "specular"):
        light = synthetic.LIGHTS[name]
        from_ref, from_src = renderer.shade(hits, ref, light), renderer.shade(hits, src, light)
        changes[name] = np.abs(from_ref - from_src).max(axis=-1)[both]
    assert changes["neutral"].max() < 1e-6 and changes["warm"].max() < 1e-6
    assert (changes["shadow"] > 0.1).mean() > 0.02  # shadows move with the camera rig
    assert (changes["specular"] > 0.1).sum() > 10  # highlights move with the eye


# --------------------------------------------------------------------------- determinism


def test_same_seed_gives_identical_files(micro_outs):
    base, _ = micro_outs
    files_a = sorted(p.relative_to(base / "a") for p in (base / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(base / "b") for p in (base / "b").rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) > 50
    for rel in files_a:
        a, b = base / "a" / rel, base / "b" / rel
        if rel.name == "synthetic.json":
            ja, jb = json.loads(a.read_text()), json.loads(b.read_text())
            ja.pop("timing_s"), jb.pop("timing_s")
            assert ja == jb
        else:
            assert a.read_bytes() == b.read_bytes(), rel


def test_different_seeds_differ(micro_outs):
    base, (first, _, other) = micro_outs
    assert first["scenes"][0]["objects"] != other["scenes"][0]["objects"]
    image = "dtu_train/Rectified/scan1_train/rect_001_0_r5000.png"
    assert not np.array_equal(read_image(base / "a" / image), read_image(base / "seed1" / image))


# --------------------------------------------------------------------------- layouts


def test_training_layout_complete_and_readable(small_out):
    root, summary = small_out
    train = DTUTrainLayout(root / "dtu_train")
    assert train.scans() == ["scan1"]  # the held-out scan2 is not in the training layout
    depth_min, depth_max = summary["depth_range"]["min"], summary["depth_range"]["max"]
    pairs = read_pairs(train.pair_file())
    assert sorted(pairs) == list(range(SMALL.num_views))
    for view in range(SMALL.num_views):
        cam = read_cam(train.cam(view))
        assert cam.depth_num == SMALL.num_depths and cam.depth_min == depth_min and cam.depth_max == pytest.approx(depth_max)
        assert cam.K[0, 2] == pytest.approx((WIDTH - 1) / 8)  # K at 1/4 of the images
        assert train.lights("scan1", view) == list(range(7))
        assert read_image(train.image("scan1", view, 5)).shape == (HEIGHT, WIDTH, 3)
        depth, mask = read_pfm(train.depth("scan1", view)), read_mask(train.mask("scan1", view))
        assert depth.shape == mask.shape == (HEIGHT // 4, WIDTH // 4)
        raw = read_pfm(train.depth_raw("scan1", view))
        assert raw.shape == read_mask(train.mask_raw("scan1", view)).shape == (HEIGHT, WIDTH)
        valid = raw[raw > 0]
        assert depth_min <= valid.min() and valid.max() <= depth_max  # hypotheses cover every view
        assert len(pairs[view]) == 10 and view not in [src for src, _ in pairs[view]]


def test_test_layout_complete_and_readable(small_out):
    root, summary = small_out
    test = TestLayout(root / "test")
    assert test.scenes() == ["scan1", "scan2"] == summary["scans"]["train"] + summary["scans"]["holdout"]
    width, height = SMALL.test_size
    for scan in test.scenes():
        assert test.views(scan) == list(range(SMALL.num_views))
        pairs = read_pairs(test.pair_file(scan))
        assert sorted(pairs) == list(range(SMALL.num_views))
        for view in (0, 11):
            assert test.image(scan, view).suffix == ".jpg"
            assert read_image(test.image(scan, view)).shape == (height, width, 3)
            cam = read_cam(test.cam(scan, view))
            assert cam.K[0, 2] == pytest.approx((width - 1) / 2)  # K at the test resolution
            depth, mask = read_pfm(test.gt_depth(scan, view)), read_mask(test.gt_mask(scan, view))
            assert depth.shape == mask.shape == (height, width)
            assert np.array_equal(mask, depth > 0)
    # the test image is the neutral training image (light 3), up to JPEG
    neutral = read_image(DTUTrainLayout(root / "dtu_train").image("scan1", 0, 3))
    assert np.abs(read_image(test.image("scan1", 0)) - neutral).mean() < 0.02


def test_masks_mark_the_dark_background_invalid(small_out):
    root, _ = small_out
    train = DTUTrainLayout(root / "dtu_train")
    background = np.asarray(synthetic.BACKGROUND_RGB)
    for view in range(SMALL.num_views):
        raw, mask = read_pfm(train.depth_raw("scan1", view)), read_mask(train.mask_raw("scan1", view))
        assert np.array_equal(mask, raw > 0)
        assert (~mask).sum() > 0.02 * mask.size  # every view sees some background
        image = read_image(train.image("scan1", view, 3))
        inner = scipy.ndimage.binary_erosion(~mask)  # anti-aliasing blends the border pixels
        assert np.abs(image[inner] - background).max() < 1.5 / 255  # dark and textureless
        assert image[mask].std() > 0.1  # textured foreground
        quarter, quarter_mask = read_pfm(train.depth("scan1", view)), read_mask(train.mask("scan1", view))
        assert np.array_equal(quarter_mask, quarter > 0) and np.array_equal(quarter, raw[::4, ::4])


def test_pairs_follow_co_visibility_on_the_ring(small_out):
    root, _ = small_out
    pairs = read_pairs(DTUTrainLayout(root / "dtu_train").pair_file())
    score = {ref: dict(sources) for ref, sources in pairs.items()}
    # ring 1 holds views 0..5 from azimuth -60 to +60 degrees: neighbours beat the far end
    assert score[0][1] > score[0].get(5, 0.0)
    assert score[2][3] > score[2].get(5, 0.0) and score[2][1] > score[2].get(5, 0.0)
    assert pairs[0][0][0] in (1, 11)  # the best source is a neighbour on its ring or above it
    scan_pairs = read_pairs(TestLayout(root / "test").pair_file("scan1"))
    assert [s for s, _ in scan_pairs[0]] == [s for s, _ in pairs[0]]  # one training scan: same scores


def test_covisibility_scores_ignore_views_that_see_nothing():
    scene = synthetic.make_scene(synthetic.micro, 0)
    cams = [c.scaled(0.25) for c in synthetic.make_cameras(synthetic.micro, 96, 64)]
    depths = [synthetic.render_view(scene, c, 24, 16)["depth"] for c in cams]
    depths[2] = np.zeros_like(depths[2])
    scores = synthetic.covisibility_scores(depths, cams, 0.01)
    assert np.all(scores[2] == 0) and np.all(scores[:, 2] == 0)
    assert scores[0, 1] > 0 and np.allclose(scores, scores.T)


# --------------------------------------------------------------------------- DTU evaluation files


def test_eval_files_read_back_and_lie_on_the_surfaces(small_out):
    root, _ = small_out
    layout = DTUEvalLayout(root / "eval")
    for index, scan in enumerate(SMALL.scans):
        number = scan_number(scan)
        stl = read_stl(layout.stl(number)).astype(np.float64)
        scene = synthetic.make_scene(SMALL, index)
        distance = np.min([_surface_distance(p, stl) for p in scene.primitives], axis=0)
        assert len(stl) > 1000 and distance.max() < 0.1
        obs, plane = read_obs_mask(layout.obs_mask(number)), read_plane(layout.plane(number))
        above = above_plane(stl, plane)
        assert 0.05 < above.mean() < 0.95  # objects above, the ground below
        assert not above[np.abs(stl[:, 2]) < 1e-3].any()
        assert obs.contains(stl[above]).all() and obs.resolution == SMALL.obs_mask_resolution_mm
        assert obs.mask.mean() < 0.5  # not everything is observed


def test_stl_points_are_seen_by_some_camera(small_out):
    root, _ = small_out
    stl = read_stl(DTUEvalLayout(root / "eval").stl(1)).astype(np.float64)
    # no point on the hidden bottom of an object: all lie at z >= 0 and none under a box
    assert stl[:, 2].min() > -1e-3
    scene = synthetic.make_scene(SMALL, 0)
    renderer = synthetic.Renderer(scene)
    cams = synthetic.make_cameras(SMALL, WIDTH, HEIGHT)
    seen = np.zeros(len(stl), bool)
    for cam in cams:
        seen |= renderer.visible(stl, cam, WIDTH, HEIGHT)
    assert seen.mean() > 0.999  # float32 storage moves a few points by ~1e-5 mm


# --------------------------------------------------------------------------- config, output folder, summary


def test_presets():
    assert set(synthetic.PRESETS) == {"micro", "default", "dtu_like"}
    assert synthetic.default.lights[3] == "neutral" and synthetic.default.num_lights == 7
    dtu = synthetic.dtu_like
    assert (dtu.train_size, dtu.test_size, dtu.num_views, dtu.num_depths) == ((640, 512), (1600, 1200), 49, 192)
    assert len(synthetic.camera_poses(dtu)) == 49
    micro = synthetic.micro
    assert micro.lights[micro.test_light] == "neutral"
    assert synthetic.PRESETS["micro"] is micro
    assert cfg_io.from_dict(synthetic.SyntheticConfig, cfg_io.to_dict(dtu)) == dtu
    assert synthetic.preset("dtu_like", seed=None, num_scenes=2) == cfg_io.replace(dtu, num_scenes=2)
    with pytest.raises(ConfigError, match="preset"):
        synthetic.preset("huge")


@pytest.mark.parametrize(
    "change, field",
    [
        ({"train_size": [98, 64]}, "train_size"),
        ({"lights": ["neutral", "disco"]}, "lights"),
        ({"test_light": 7}, "test_light"),
        ({"elevations_deg": [95.0]}, "elevations_deg"),
        ({"num_views": 1}, "num_views"),
        ({"num_lightz": 3}, "num_lightz"),
    ],
)
def test_bad_config_names_the_field(change, field):
    with pytest.raises(ConfigError) as info:
        cfg_io.from_dict(synthetic.SyntheticConfig, change)
    assert info.value.field == field


def test_refuses_to_replace_a_foreign_folder(tmp_path):
    (tmp_path / "notes.txt").write_text("keep me")
    with pytest.raises(DatasetFormatError, match="synthetic.json"):
        synthetic.generate(synthetic.micro, tmp_path)
    assert (tmp_path / "notes.txt").read_text() == "keep me"


def test_summary_and_its_text(small_out):
    root, summary = small_out
    assert json.loads((root / "synthetic.json").read_text())["config"] == cfg_io.to_dict(SMALL)
    assert summary["file_counts"]["dtu_train"] == 12 * (7 + 4) + 12 + 1
    assert [s["split"] for s in summary["scenes"]] == ["train", "holdout"]
    kinds = {o["kind"] for o in summary["scenes"][0]["objects"]}
    assert kinds == {"ground", "box", "sphere", "torus", "heightfield"}
    text = synthetic.summarize(summary)
    assert str(root) in text and "scan1" in text and "160x128" in text and "hypotheses" in text
