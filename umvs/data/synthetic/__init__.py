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

Rendering is CPU ray casting with open3d (:mod:`.render`): depth maps are exact up to
float32 and the tessellation (meshes stay within ``TESSELLATION_TOLERANCE_MM`` of the
analytic surfaces of :class:`Primitive`). Depth at 1/4 resolution is the
full-resolution depth subsampled ``[::4, ::4]``, exactly, with ``K`` scaled by 1/4 (the
project's convention). Textures are functions of the 3-D hit point, so a surface point
has the same albedo in every view.

:func:`generate` writes, under one output folder (built aside, then renamed)::

    dtu_train/   MVSNet's DTU training layout (umvs.io.layouts.DTUTrainLayout)
    test/        the DTU test layout plus ground truth (TestLayout.gt_depth / gt_mask)
    eval/        DTU's evaluation inputs: stl points, ObsMask, Plane (DTUEvalLayout)
    synthetic.json   the config and a summary

World frame: z up, the ground at ``z = 0``; lengths in millimetres, like DTU.

The modules: :mod:`.presets` (config, lights, presets), :mod:`.scene` (objects, meshes,
surface points), :mod:`.cameras`, :mod:`.render` and :mod:`.write` (:func:`generate`);
everything public is importable from here.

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
