"""Synthetic DTU-layout scenes with exact ground truth: the embedded default dataset.

Each scan is a few textured objects on a textured ground before a dark, textureless
background (the paper's *invalid supervision in background*), seen from DTU-like camera
rings under several lights, including moving shadows and Phong highlights, so
photometric consistency genuinely fails in places (*ambiguous supervision in
foreground*). Depth maps are exact up to float32 and the tessellation; depth at 1/4
resolution is the full-resolution depth subsampled ``[::4, ::4]``.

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

from umvs.data.synthetic.cameras import camera_poses, intrinsics, make_cameras
from umvs.data.synthetic.presets import (
    DEPTH_DOWNSCALE,
    DTU_LIGHTS,
    LIGHTS,
    PRESETS,
    Light,
    SyntheticConfig,
    default,
    dtu_like,
    micro,
    preset,
)
from umvs.data.synthetic.render import (
    BACKGROUND_RGB,
    SHADOW_RAY_OFFSET_MM,
    VISIBILITY_REL_TOL,
    Hits,
    Renderer,
    covisibility_scores,
    render_view,
)
from umvs.data.synthetic.scene import (
    HEIGHTFIELD_SPACING_MM,
    NORMAL_STEP_MM,
    OBJECT_GAP_MM,
    OBJECT_KINDS,
    PLACEMENT_TRIES,
    TESSELLATION_TOLERANCE_MM,
    TEXTURE_WAVES,
    Primitive,
    Scene,
    Texture,
    ground_plane,
    make_scene,
    obs_mask_from_points,
    primitive_mesh,
    sample_surface_points,
    scene_albedo,
)
from umvs.data.synthetic.write import generate, summarize

__all__ = [
    # presets
    "DEPTH_DOWNSCALE",
    "DTU_LIGHTS",
    "LIGHTS",
    "PRESETS",
    "Light",
    "SyntheticConfig",
    "default",
    "dtu_like",
    "micro",
    "preset",
    # scene
    "HEIGHTFIELD_SPACING_MM",
    "NORMAL_STEP_MM",
    "OBJECT_GAP_MM",
    "OBJECT_KINDS",
    "PLACEMENT_TRIES",
    "TESSELLATION_TOLERANCE_MM",
    "TEXTURE_WAVES",
    "Primitive",
    "Scene",
    "Texture",
    "ground_plane",
    "make_scene",
    "obs_mask_from_points",
    "primitive_mesh",
    "sample_surface_points",
    "scene_albedo",
    # cameras
    "camera_poses",
    "intrinsics",
    "make_cameras",
    # render
    "BACKGROUND_RGB",
    "SHADOW_RAY_OFFSET_MM",
    "VISIBILITY_REL_TOL",
    "Hits",
    "Renderer",
    "covisibility_scores",
    "render_view",
    # write
    "generate",
    "summarize",
]
