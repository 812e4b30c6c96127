"""The projector in the 3D viewport: a draw handler (Blender's ``gpu`` module) showing the rig's
frustum, its picture's outline on the wall, and the overlay as the rig would project it there.

The geometry is the core's (``mpar_addon.bim.projector_view``, wall mm); this module converts it
to world metres, caches it until the depsgraph changes, and draws lines.  Shown when
``scene.mpar.show_projector`` is on.  :func:`register` adds the draw handler and a depsgraph
handler, :func:`unregister` removes exactly those.
"""

from __future__ import annotations

import bpy
import numpy as np

from . import _core as core
from . import adapters
from . import blender_tools as tools
from . import conventions as cv

FRUSTUM_RGBA = (1.0, 0.85, 0.2, 0.9)
PICTURE_RGBA = (1.0, 0.55, 0.0, 1.0)
#: Lines are lifted this far (m) off the wall face, in front of the tags, so they never z-fight.
LIFT_M = 0.001

_handle = None
_cache: dict = {"key": None, "lines": None}


def world_lines(scene) -> dict[str, list[tuple[np.ndarray, tuple]]]:
    """``{"frustum": [...], "picture": [...], "overlay": [...]}``, each ``[(points (N, 3) world m,
    rgba), ...]`` (line strips) of the scene's rig; empty lists without a wall or rig, or when
    the rig's picture does not land on the wall."""
    out: dict[str, list] = {"frustum": [], "picture": [], "overlay": []}
    walls = tools.objects_with_role(scene, cv.ROLE_WALL)
    rigs = tools.objects_with_role(scene, cv.ROLE_RIG)
    if len(walls) != 1 or len(rigs) != 1:
        return out
    try:
        wall = adapters.wall_frame(walls[0])
        pose = adapters.rig_pose(rigs[0], wall)
        model = adapters.rig_model(rigs[0])
        overlay = adapters.overlay_from_curves(scene, wall, ("orthographic",))
        view = core.bim_projector_view().projector_view(model.projector, pose, overlay)
    except core.MparError:
        return out
    lift = np.array([0.0, 0.0, LIFT_M * 1000.0])
    for seg in view.frustum_mm[:4]:
        out["frustum"].append((wall.to_world_m(seg), FRUSTUM_RGBA))
    ring = np.vstack([view.picture_mm, view.picture_mm[:1]])
    out["picture"].append((wall.to_world_m(np.hstack([ring, np.zeros((5, 1))]) + lift), PICTURE_RGBA))
    for pts, bgr, _closed in view.overlay:
        rgba = (bgr[2] / 255.0, bgr[1] / 255.0, bgr[0] / 255.0, 1.0)
        out["overlay"].append((wall.to_world_m(np.hstack([pts, np.zeros((len(pts), 1))]) + lift), rgba))
    return out


def _mark_dirty(*_args) -> None:
    _cache["key"] = None


def _draw() -> None:
    scene = bpy.context.scene
    if scene is None or not getattr(scene, "mpar", None) or not scene.mpar.show_projector:
        return
    if _cache["key"] is None:
        _cache["lines"], _cache["key"] = world_lines(scene), True
    import gpu
    from gpu_extras.batch import batch_for_shader

    shader = gpu.shader.from_builtin("UNIFORM_COLOR")
    gpu.state.line_width_set(2.0)
    gpu.state.blend_set("ALPHA")
    for strips in _cache["lines"].values():
        for pts, rgba in strips:
            coords = [tuple(p) for a, b in zip(pts[:-1], pts[1:], strict=True) for p in (a, b)]
            batch = batch_for_shader(shader, "LINES", {"pos": coords})
            shader.uniform_float("color", rgba)
            batch.draw(shader)
    gpu.state.line_width_set(1.0)
    gpu.state.blend_set("NONE")


def register() -> None:
    global _handle
    if _handle is None:
        _handle = bpy.types.SpaceView3D.draw_handler_add(_draw, (), "WINDOW", "POST_VIEW")
    if _mark_dirty not in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.append(_mark_dirty)
    _mark_dirty()


def unregister() -> None:
    global _handle
    if _handle is not None:
        bpy.types.SpaceView3D.draw_handler_remove(_handle, "WINDOW")
        _handle = None
    while _mark_dirty in bpy.app.handlers.depsgraph_update_post:
        bpy.app.handlers.depsgraph_update_post.remove(_mark_dirty)
    _cache["key"] = _cache["lines"] = None


def snapshot(scene, eye_m, size=(1280, 720), hfov_deg: float = 70.0) -> np.ndarray:
    """``(H, W, 3)`` uint8 BGR: what the draw handler shows, seen from ``eye_m`` (world metres)
    looking at the wall's tags through a pinhole, with the wall's and the tags' outlines for
    context.  For pictures where no GPU is available (Blender in background mode has none)."""
    import cv2

    wall_obj = adapters.the_wall(scene)
    wall = adapters.wall_frame(wall_obj)
    eye_mm = wall.to_wall_mm(np.asarray([eye_m], dtype=np.float64))[0]
    target = np.append(adapters.tag_layout(scene, wall).center_mm, 0.0)
    intr = core.rig.Intrinsics.from_hfov(size[0], size[1], hfov_deg)
    eye_from_wall = core.rig.invert_rigid(core.rig.look_at(eye_mm, target))
    img = np.full((size[1], size[0], 3), 40, np.uint8)

    def strip(points_world_m, bgr, width=2):
        p = wall.to_wall_mm(np.asarray(points_world_m, dtype=np.float64))
        cam = p @ eye_from_wall[:3, :3].T + eye_from_wall[:3, 3]
        if np.any(cam[:, 2] <= 1.0):
            return  # behind the eye: not in this picture
        px = cam @ intr.K.T
        px = px[:, :2] / px[:, 2:]
        cv2.polylines(img, [np.round(px * 16).astype(np.int32)], False, bgr, width, cv2.LINE_AA, shift=4)

    x0, y0, x1, y1 = adapters.wall_window_mm(wall_obj, wall)
    face = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0], [x0, y0, 0]], float)
    strip(wall.to_world_m(face), (200, 200, 200))
    for t in adapters.tag_layout(scene, wall).tags:
        c = np.vstack([t.corners_mm(), t.corners_mm()[:1]])
        strip(wall.to_world_m(np.hstack([c, np.zeros((5, 1))])), (120, 120, 120), 1)
    for strips in world_lines(scene).values():
        for pts, rgba in strips:
            strip(pts, tuple(int(255 * c) for c in rgba[2::-1]))
    return img
