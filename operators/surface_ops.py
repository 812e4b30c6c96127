"""Projection surfaces in Blender: name the model's walls, slabs and columns the content goes on.

The scene's surfaces are a list of ``{"name", "ifc_global_id"}`` in the scene's ID property
:data:`.conventions.SURFACES` (JSON; readable without the extension).  Adding one computes its
face at once (``mpar_addon.bim.surfaces``), so an element without usable geometry is refused
there; the scene export writes each surface's face (frame and outline) into the scene file.
"""

from __future__ import annotations

import json

import bpy
from bpy.props import StringProperty

from . import _core as core
from . import adapters, ifc_bridge
from . import conventions as cv
from .op_base import MparOperatorMixin, input_file, poll_ifc_model, poll_needs


def surface_entries(scene) -> list[dict]:
    """The scene's projection surfaces: ``[{"name", "ifc_global_id"}, ...]``."""
    raw = scene.get(cv.SURFACES, "")
    try:
        entries = json.loads(raw) if raw else []
    except (TypeError, ValueError):
        raise core.ConfigError(f"the scene's {cv.SURFACES} property is not valid JSON") from None
    if not isinstance(entries, list) or not all(isinstance(e, dict) and e.get("name") for e in entries):
        raise core.ConfigError(f"the scene's {cv.SURFACES} property is not a list of named surfaces")
    return entries


def ifc_surfaces(scene, entries: list[dict]) -> tuple[list, list[str]]:
    """The ``mpar_addon.surfaces.Surface`` of each entry, from the scene's IFC file and wall:
    ``(surfaces, one line per entry without usable geometry)``."""
    if not entries:
        return [], []
    wall_obj = adapters.the_wall(scene)
    wall = adapters.wall_frame(wall_obj)
    x0, y0, x1, y1 = adapters.wall_window_mm(wall_obj, wall)
    path = scene.mpar.ifc_path or ifc_bridge.bonsai_ifc_path() or ""
    f = ifc_bridge.bonsai_file_for(path) or ifc_bridge.open_file(
        str(input_file(path, "IFC file", core.IfcError))
    )
    surf = core.bim_surfaces()
    room_point = surf.room_point_mm(((x0 + x1) / 2.0, (y0 + y1) / 2.0))
    return surf.surfaces_from_ifc(f, [(e["name"], e["ifc_global_id"]) for e in entries], wall, room_point)


class MPAR_OT_add_surface(MparOperatorMixin, bpy.types.Operator):
    """Add an IFC wall, slab or column as a projection surface (the active imported element, or
    the one whose GlobalId is given): its face turned to the room, exported into the scene file"""

    bl_idname = "mpar.add_surface"
    bl_label = "Add Projection Surface"
    bl_options = {"REGISTER", "UNDO"}

    global_id: StringProperty(name="GlobalId", default="", options={"SKIP_SAVE"})
    surface_name: StringProperty(name="Name", default="", options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL) and poll_ifc_model(cls, context)

    def run(self, context):
        scene = context.scene
        obj = context.active_object
        gid, name = self.global_id, self.surface_name
        if not gid:
            if obj is None or obj.get(cv.ROLE) != cv.ROLE_IFC:
                raise core.ConfigError("select an imported IFC wall, slab or column, or give its GlobalId")
            gid, name = str(obj.get(cv.IFC_GLOBAL_ID, "")), name or obj.name
        name = name or gid
        entries = [e for e in surface_entries(scene) if e["name"] != name]
        if any(e["ifc_global_id"] == gid for e in entries):
            raise core.ConfigError(f"the element {gid} is already a projection surface")
        surfaces, notes = ifc_surfaces(scene, [{"name": name, "ifc_global_id": gid}])
        if notes:
            raise core.GeometryError(notes[0])
        scene[cv.SURFACES] = json.dumps(entries + [{"name": name, "ifc_global_id": gid}])
        return f"added the projection surface {name!r} ({len(surfaces[0].polygon_mm)}-corner face of {gid})"


class MPAR_OT_clear_surfaces(MparOperatorMixin, bpy.types.Operator):
    """Remove every projection surface from the scene (the IFC elements stay)"""

    bl_idname = "mpar.clear_surfaces"
    bl_label = "Clear Projection Surfaces"
    bl_options = {"REGISTER", "UNDO"}

    def run(self, context):
        n = len(surface_entries(context.scene))
        if cv.SURFACES in context.scene:
            del context.scene[cv.SURFACES]
        return f"removed {n} projection surface(s)"


CLASSES = (MPAR_OT_add_surface, MPAR_OT_clear_surfaces)
