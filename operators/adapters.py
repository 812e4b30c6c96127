"""Blender objects -> core inputs: the wall frame, the tag layout, the rig and its pose, the eyes.

Every reader checks what it reads and raises a core ``MparError`` (``ConfigError``) with one
clear message, so operators and the worker report the same thing.  Conventions:
:mod:`.conventions`; frames: :mod:`mpar_addon.wall`, :mod:`mpar_addon.rig`.
"""

from __future__ import annotations

import json
import math

import numpy as np

from . import _core as core
from . import blender_tools as tools
from . import conventions as cv
from ._core import blender_optics as optics


def the_wall(scene):
    walls = tools.objects_with_role(scene, cv.ROLE_WALL)
    if not walls:
        raise core.ConfigError("the scene has no MPAR wall (add one with MPAR > Add Wall)")
    if len(walls) > 1:
        raise core.ConfigError(
            f"the scene has {len(walls)} MPAR walls ({', '.join(o.name for o in walls)}); keep one"
        )
    return walls[0]


def wall_frame(wall_obj) -> core.wall.WallFrame:
    """The wall object's local frame: origin, local X (wall x), local +Z (normal into the room)."""
    m = tools.matrix(wall_obj.matrix_world)
    return core.wall.WallFrame(m[:3, 3], m[:3, 0], m[:3, 2])


def wall_window_mm(wall_obj, wall: core.wall.WallFrame | None = None) -> tuple[float, float, float, float]:
    """The wall mesh's extent on its face, wall mm ``(x0, y0, x1, y1)`` (from its world
    vertices, so a scaled wall object counts at its size)."""
    wall = wall or wall_frame(wall_obj)
    n = len(wall_obj.data.vertices)
    if n == 0:
        raise core.ConfigError(f"the wall {wall_obj.name!r} has no vertices")
    co = np.empty(n * 3)
    wall_obj.data.vertices.foreach_get("co", co)
    m = tools.matrix(wall_obj.matrix_world)
    xy = wall.to_wall_mm(co.reshape(n, 3) @ m[:3, :3].T + m[:3, 3])[:, :2]
    lo, hi = xy.min(axis=0), xy.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def tags_of(scene) -> list:
    return tools.objects_with_role(scene, cv.ROLE_TAG)


def tag_from_object(obj, wall: core.wall.WallFrame) -> core.tags.Tag:
    try:
        tag_id = int(obj[cv.TAG_ID])
        size = float(obj[cv.TAG_SIZE_MM])
    except (KeyError, TypeError, ValueError):
        raise core.ConfigError(f"tag object {obj.name!r} lacks {cv.TAG_ID} / {cv.TAG_SIZE_MM}") from None
    m = tools.matrix(obj.matrix_world)
    centre = wall.to_wall_mm(m[:3, 3][None])[0]
    if abs(centre[2]) > core.tags.ON_WALL_TOLERANCE_MM:
        raise core.ConfigError(
            f"tag {tag_id} ({obj.name!r}) is {centre[2]:.0f} mm off the wall plane "
            f"(tolerance {core.tags.ON_WALL_TOLERANCE_MM:g} mm)"
        )
    x_wall = wall.wall_from_world[:3, :3] @ m[:3, 0]
    rotation = math.degrees(math.atan2(x_wall[1], x_wall[0]))
    return core.tags.Tag(tag_id, size, (float(centre[0]), float(centre[1])), round(rotation, 9))


def tag_layout(scene, wall: core.wall.WallFrame | None = None) -> core.tags.TagLayout:
    """The layout of every tag anchor.  Errors: a wall without tags, a duplicated id, a tag off
    the wall (its plane or its face, beyond ``mpar_addon.tags.ON_WALL_TOLERANCE_MM``), two tags
    overlapping (:func:`mpar_addon.tags.check_tags_on_wall`)."""
    wall_obj = the_wall(scene)
    wall = wall or wall_frame(wall_obj)
    objs = tags_of(scene)
    if not objs:
        raise core.ConfigError("the wall has no tags (add a tag grid with MPAR > Tag Grid)")
    families = {str(o.get(cv.TAG_FAMILY, core.tags.FAMILY)) for o in objs}
    if len(families) != 1:
        raise core.ConfigError(f"tags of mixed families {sorted(families)}; MPAR uses one family per wall")
    ids: dict[int, str] = {}
    for o in objs:
        i = o.get(cv.TAG_ID)
        if i in ids:
            raise core.ConfigError(f"tag id {i} is used twice ({ids[i]!r} and {o.name!r})")
        ids[i] = o.name
    tags = sorted((tag_from_object(o, wall) for o in objs), key=lambda t: t.id)
    layout = core.tags.TagLayout(tags, families.pop())
    core.tags.check_tags_on_wall(layout, wall_window_mm(wall_obj, wall))
    return layout


def the_rig(scene):
    rigs = tools.objects_with_role(scene, cv.ROLE_RIG)
    if not rigs:
        raise core.ConfigError("the scene has no MPAR rig (add one with MPAR > Add Rig)")
    if len(rigs) > 1:
        raise core.ConfigError(f"the scene has {len(rigs)} MPAR rigs; keep one")
    return rigs[0]


def rig_model(rig_obj) -> core.rig.RigModel:
    raw = rig_obj.get(cv.RIG_MODEL_JSON)
    if raw is None:
        return core.rig.RigModel.default()
    try:
        return core.rig.RigModel.from_dict(json.loads(raw))
    except (TypeError, ValueError) as e:
        raise core.ConfigError(f"rig {rig_obj.name!r}: {cv.RIG_MODEL_JSON} is not a valid rig: {e}") from None


def rig_pose(rig_obj, wall: core.wall.WallFrame) -> np.ndarray:
    """``wall3d_from_projector3d`` (4x4 mm) of the rig object; the wall must be in front of it."""
    pose = optics.wall3d_from_device3d(wall, tools.matrix(rig_obj.matrix_world))
    if pose[2, 3] <= 0:
        raise core.ConfigError(f"rig {rig_obj.name!r} is behind the wall (wall z = {pose[2, 3]:.0f} mm)")
    if pose[2, 2] >= 0:
        raise core.ConfigError(f"rig {rig_obj.name!r} does not face the wall")
    return pose


def eye_mm(obj, wall: core.wall.WallFrame) -> np.ndarray:
    """An observer's eye in wall mm (z > 0: in the room, in front of the wall)."""
    eye = wall.to_wall_mm(tools.matrix(obj.matrix_world)[:3, 3][None])[0]
    if not eye[2] > 0:
        raise core.ConfigError(
            f"observer {obj.name!r} is on the wrong side of the wall ({-eye[2]:.0f} mm behind its face)"
        )
    return eye


def observers(scene, wall: core.wall.WallFrame) -> list[dict]:
    return [
        {"name": o.name, "eye_mm": eye_mm(o, wall).tolist()}
        for o in tools.objects_with_role(scene, cv.ROLE_OBSERVER)
    ]


def overlay_curves(scene) -> list:
    return tools.objects_with_role(scene, cv.ROLE_OVERLAY)


def overlay_from_curves(
    scene, wall: core.wall.WallFrame, kinds=("orthographic", "observer")
) -> core.overlay.Overlay:
    """Silhouette curve objects -> an ``Overlay`` of polylines in wall mm (z dropped)."""
    prims = []
    for obj in overlay_curves(scene):
        if obj.get(cv.OVERLAY_KIND, "orthographic") not in kinds or obj.type != "CURVE":
            continue
        color = core.overlay.parse_color(obj.get(cv.OVERLAY_COLOR, "#ffffff"))
        width = float(obj.get(cv.OVERLAY_WIDTH_MM, 4.0))
        for pts_world, closed in tools.curve_polylines_world(obj):
            pts = wall.to_wall_mm(pts_world)[:, :2]
            prims.append(core.overlay.Polyline(pts, color, width, closed, layer=obj.name))
    return core.overlay.Overlay(prims, name="blender silhouettes")
