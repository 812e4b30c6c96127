"""Blender-side work behind small functions (Bonsai's "tool" layer): create and find MPAR objects.

Geometry comes in already computed (core types, wall millimetres or world metres); these
functions only turn it into Blender data.  Object conventions: :mod:`.conventions`.
"""

from __future__ import annotations

import json
import math

import bpy
import numpy as np

from . import _core as core
from . import conventions as cv

# -- finding things ------------------------------------------------------------------------------


def objects_with_role(scene: bpy.types.Scene, role: str) -> list[bpy.types.Object]:
    return sorted((o for o in scene.objects if o.get(cv.ROLE) == role), key=lambda o: o.name)


def ensure_collection(scene: bpy.types.Scene, name: str) -> bpy.types.Collection:
    coll = bpy.data.collections.get(name)
    if coll is None:
        coll = bpy.data.collections.new(name)
    if coll.name not in scene.collection.children:
        scene.collection.children.link(coll)
    return coll


def link(obj: bpy.types.Object, coll: bpy.types.Collection) -> bpy.types.Object:
    coll.objects.link(obj)
    return obj


def matrix(m) -> np.ndarray:
    """mathutils.Matrix (or anything 4x4) -> ``(4, 4)`` float64."""
    return np.array([list(row) for row in m], dtype=np.float64)


def to_blender_matrix(m: np.ndarray):
    from mathutils import Matrix

    return Matrix([list(map(float, row)) for row in np.asarray(m)])


# -- materials -----------------------------------------------------------------------------------


def _diffuse_material(name: str, color=(0.8, 0.8, 0.8)) -> bpy.types.Material:
    mat = bpy.data.materials.get(name) or bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    bsdf.inputs["Color"].default_value = (*color, 1.0)
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    mat.diffuse_color = (*color, 1.0)
    return mat


#: linear albedo of the paper and the ink of a printed tag (what a laser print on white paper gives)
PAPER_ALBEDO = 0.8
INK_ALBEDO = 0.04


def tag_image(tag_id: int) -> bpy.types.Image:
    """The tag's cells (1-cell quiet zone, 10 x 10 pixels) as albedo, packed into the .blend."""
    name = f"mpar_tag36h11_{tag_id:03d}"
    img = bpy.data.images.get(name)
    if img is not None:
        return img
    cells = core.tags.tag_image(tag_id, cell_px=1, quiet_cells=1)  # uint8, 0 = ink
    albedo = np.where(cells > 127, PAPER_ALBEDO, INK_ALBEDO).astype(np.float32)[::-1]  # rows bottom-up
    h, w = albedo.shape
    img = bpy.data.images.new(name, w, h, alpha=False, float_buffer=True)
    img.colorspace_settings.name = "Non-Color"  # the values are linear albedo already
    rgba = np.ones((h, w, 4), np.float32)
    rgba[..., :3] = albedo[..., None]
    img.pixels.foreach_set(rgba.ravel())
    img.pack()
    return img


def tag_material(tag_id: int) -> bpy.types.Material:
    name = f"mpar_tag_{tag_id:03d}"
    mat = bpy.data.materials.get(name)
    if mat is not None:
        return mat
    mat = bpy.data.materials.new(name)
    mat.use_nodes = True
    nt = mat.node_tree
    nt.nodes.clear()
    out = nt.nodes.new("ShaderNodeOutputMaterial")
    bsdf = nt.nodes.new("ShaderNodeBsdfDiffuse")
    tex = nt.nodes.new("ShaderNodeTexImage")
    tex.image = tag_image(tag_id)
    tex.interpolation = "Closest"  # cell edges stay sharp at any distance
    tex.extension = "EXTEND"
    nt.links.new(tex.outputs["Color"], bsdf.inputs["Color"])
    nt.links.new(bsdf.outputs[0], out.inputs["Surface"])
    return mat


# -- meshes --------------------------------------------------------------------------------------


def _quad_mesh(name: str, x0: float, y0: float, x1: float, y1: float) -> bpy.types.Mesh:
    me = bpy.data.meshes.new(name)
    me.from_pydata([(x0, y0, 0.0), (x1, y0, 0.0), (x1, y1, 0.0), (x0, y1, 0.0)], [], [(0, 1, 2, 3)])
    uv = me.uv_layers.new(name="UVMap")
    for loop, co in zip(me.loops, [(0, 0), (1, 0), (1, 1), (0, 1)], strict=True):
        uv.data[loop.index].uv = co
    me.update()
    return me


def make_wall(scene, width_m: float, height_m: float, location, yaw_deg: float, name: str = "MPAR Wall"):
    """A vertical wall plane: face normal along local +Z; origin (wall mm 0, 0) at its bottom-left."""
    me = _quad_mesh(name, 0.0, 0.0, width_m, height_m)
    me.materials.append(_diffuse_material("mpar_wall", (PAPER_ALBEDO,) * 3))
    obj = bpy.data.objects.new(name, me)
    obj[cv.ROLE] = cv.ROLE_WALL
    # local Y -> world +Z (up), local +Z (into the room) -> world -Y turned by yaw
    obj.rotation_euler = (math.radians(90.0), 0.0, math.radians(yaw_deg))
    obj.location = location
    return link(obj, scene.collection)


def offset_wall_mesh(obj, offset_m) -> None:
    """Move the wall's mesh in its own plane (local X/Y) without moving its origin."""
    for v in obj.data.vertices:
        v.co.x += float(offset_m[0])
        v.co.y += float(offset_m[1])
    obj.data.update()


def wall_object_matrix(frame: core.wall.WallFrame) -> np.ndarray:
    """The wall object's ``matrix_world`` for a wall frame: local X, Y, Z = wall x, y, normal."""
    m = np.eye(4)
    m[:3, 0], m[:3, 1], m[:3, 2] = frame.x_axis, frame.y_axis, frame.normal
    m[:3, 3] = frame.origin_m
    return m


def make_tag(scene, wall_obj, tag: core.tags.Tag, family: str):
    """A tag anchor: a plane the size of the printed tag (quiet zone included), textured with it."""
    half = tag.size_mm * (core.tags.CELLS_BLACK + 2) / core.tags.CELLS_BLACK / 2000.0
    me = _quad_mesh(f"mpar_tag_{tag.id:03d}", -half, -half, half, half)
    me.materials.append(tag_material(tag.id))
    obj = bpy.data.objects.new(f"Tag {tag.id}", me)
    obj[cv.ROLE] = cv.ROLE_TAG
    obj[cv.TAG_ID] = int(tag.id)
    obj[cv.TAG_FAMILY] = family
    obj[cv.TAG_SIZE_MM] = float(tag.size_mm)
    link(obj, ensure_collection(scene, cv.COLLECTION_TAGS))
    obj.parent = wall_obj
    obj.matrix_parent_inverse.identity()
    # in the wall's local frame (metres) the tag sits on the face, lifted a hair into the room
    obj.location = (tag.center_mm[0] / 1000.0, tag.center_mm[1] / 1000.0, cv.TAG_LIFT_M)
    obj.rotation_euler = (0.0, 0.0, math.radians(tag.rotation_deg))
    obj.scale = (1.0, 1.0, 1.0)
    return obj


def make_rig(scene, rig_model: core.rig.RigModel, world_from_local: np.ndarray, name: str = "MPAR Rig"):
    """The projector (an empty, Blender camera axes: looks down -Z) carrying the rig model."""
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = "CONE"
    obj.empty_display_size = 0.15
    obj[cv.ROLE] = cv.ROLE_RIG
    obj[cv.RIG_MODEL_JSON] = json.dumps(rig_model.to_dict())
    obj.matrix_world = to_blender_matrix(world_from_local)
    return link(obj, ensure_collection(scene, cv.COLLECTION_RIG))


def make_observer(scene, location, name: str = "Observer"):
    obj = bpy.data.objects.new(name, None)
    obj.empty_display_type = "SPHERE"
    obj.empty_display_size = 0.12
    obj[cv.ROLE] = cv.ROLE_OBSERVER
    obj.location = location
    return link(obj, scene.collection)


def make_mesh_object(coll, name: str, vertices_m: np.ndarray, faces: np.ndarray, props: dict):
    me = bpy.data.meshes.new(name)
    me.from_pydata(np.asarray(vertices_m, float).tolist(), [], np.asarray(faces, int).tolist())
    me.update()
    obj = bpy.data.objects.new(name, me)
    for k, v in props.items():
        if v is not None:
            obj[k] = v
    return link(obj, coll)


def make_polyline_curves(
    coll, name: str, polylines_world_m: list[np.ndarray], props: dict, closed: bool = True
):
    """One curve object holding every outline (POLY splines, world metres)."""
    cu = bpy.data.curves.new(name, "CURVE")
    cu.dimensions = "3D"
    for pts in polylines_world_m:
        sp = cu.splines.new("POLY")
        sp.points.add(len(pts) - 1)
        co = np.hstack([np.asarray(pts, float), np.ones((len(pts), 1))])
        sp.points.foreach_set("co", co.ravel())
        sp.use_cyclic_u = closed
    obj = bpy.data.objects.new(name, cu)
    for k, v in props.items():
        obj[k] = v
    return link(obj, coll)


def curve_polylines_world(obj) -> list[tuple[np.ndarray, bool]]:
    """Every spline of a curve object as ``((N, 3) world metres, closed)``."""
    m = matrix(obj.matrix_world)
    out = []
    for sp in obj.data.splines:
        pts = sp.bezier_points if sp.type == "BEZIER" else sp.points
        n = len(pts)
        if n < 2:
            continue
        co = np.empty(n * (3 if sp.type == "BEZIER" else 4))
        pts.foreach_get("co", co)
        co = co.reshape(n, -1)[:, :3]
        out.append((co @ m[:3, :3].T + m[:3, 3], bool(sp.use_cyclic_u)))
    return out


def remove_objects(objs) -> None:
    for o in list(objs):
        data = o.data
        bpy.data.objects.remove(o, do_unlink=True)
        if data is not None and data.users == 0:
            if isinstance(data, bpy.types.Mesh):
                bpy.data.meshes.remove(data)
            elif isinstance(data, bpy.types.Curve):
                bpy.data.curves.remove(data)
