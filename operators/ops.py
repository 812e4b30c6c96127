"""MPAR operators (``mpar.*``): gather inputs, call the core or a tool function, write back, report.

Every operator validates everything it needs *before* changing anything, so a bad input (an IFC
that fails to load, a wall without tags, a tag id used twice, an observer behind the wall) ends
in one error report and an unchanged scene.  Errors are turned into reports in one place,
:class:`.op_base.MparOperatorMixin`.
"""

from __future__ import annotations

import json
from pathlib import Path

import bpy
import numpy as np
from bpy.props import BoolProperty, EnumProperty, FloatProperty, FloatVectorProperty, StringProperty

from . import _core as core
from . import adapters, blend_scene, ifc_bridge, rig_sim
from . import blender_tools as tools
from . import conventions as cv
from ._core import blender_optics as optics
from ._core import tag_sheet
from .op_base import (
    BLEND_RELATIVE,
    ONE_WALL,
    MparOperatorMixin,
    Progress,
    active_observer,
    has_role,
    input_file,
    out_dir,
    output_dir,
    output_file,
    poll_absent,
    poll_ifc_model,
    poll_needs,
)

SIL_COLORS = {"orthographic": "#00e0ff", "observer": "#ffb000"}


# -- IFC ------------------------------------------------------------------------------------------


class MPAR_OT_import_ifc(MparOperatorMixin, bpy.types.Operator):
    """Import the IFC model's elements as meshes (GlobalId, class and system as custom properties);
    with Bonsai loaded, its open IFC file is used instead of a second copy"""

    bl_idname = "mpar.import_ifc"
    bl_label = "Import IFC"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH", default="", options=BLEND_RELATIVE)
    filter_glob: StringProperty(default="*.ifc;*.ifczip", options={"HIDDEN"})
    classes: StringProperty(
        name="Classes",
        default="",
        options={"SKIP_SAVE"},
        description="IFC classes to import, comma-separated; empty: those ticked in the panel's list, else the building services",
    )
    systems: StringProperty(
        name="Systems",
        default="",
        options={"SKIP_SAVE"},
        description="Systems (names or GlobalIds), comma-separated; empty: those ticked in the panel's list, else every system",
    )

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context)

    def invoke(self, context, event):
        if ifc_bridge.bonsai_ifc_path() is not None:
            return self.execute(context)
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def run(self, context):
        props = context.scene.mpar
        # Bonsai's open project unless another file is asked for explicitly; never its disk copy
        bonsai_file = ifc_bridge.bonsai_file_for(bpy.path.abspath(self.filepath) if self.filepath else "")
        if bonsai_file is not None:
            path = ifc_bridge.bonsai_ifc_path()
        else:
            path = str(input_file(self.filepath or props.ifc_path, "IFC file", core.IfcError))
        # the operator's own lists (scripts) before the panel's ticks, before the core's defaults
        classes = _names(self.classes) or ifc_bridge.chosen_classes(props, path)
        systems = _names(self.systems) or ifc_bridge.chosen_systems(props, path)
        with Progress(context) as progress:
            model = ifc_bridge.load_model(path, classes, systems, bonsai_file, progress)  # before any change
        elements = model.elements
        if not elements:
            raise core.IfcError(ifc_bridge.nothing_loaded(model))
        ifc_bridge.remove_element_objects(context.scene)
        objs = ifc_bridge.add_element_objects(context.scene, elements, bonsai_file)
        props.ifc_path = path
        if model.file is not None:
            ifc_bridge.list_contents(props, model.file, path)
        shown = ", ".join(model.classes) if len(model.classes) <= 4 else f"{len(model.classes)} classes"
        if bonsai_file is None:
            return f"imported {len(elements)} IFC elements ({shown})"
        shared = sum(1 for o in objs if o.get(cv.IFC_FROM_BONSAI))
        return (
            f"imported {len(elements)} IFC elements ({shown}) from Bonsai's open project, "
            f"{shared} of them Bonsai's own objects"
        )


def _names(raw: str) -> list[str]:
    return [n.strip() for n in raw.split(",") if n.strip()]


class MPAR_OT_list_ifc(MparOperatorMixin, bpy.types.Operator):
    """List the classes and systems the IFC file holds, with their element counts, to tick what
    Import IFC loads"""

    bl_idname = "mpar.list_ifc"
    bl_label = "List Classes and Systems"
    bl_options = {"REGISTER"}

    filepath: StringProperty(subtype="FILE_PATH", default="", options={"SKIP_SAVE", *BLEND_RELATIVE})

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context)

    def run(self, context):
        props = context.scene.mpar
        f = ifc_bridge.bonsai_file_for(bpy.path.abspath(self.filepath) if self.filepath else "")
        if f is not None:
            path = ifc_bridge.bonsai_ifc_path()
        else:
            path = str(input_file(self.filepath or props.ifc_path, "IFC file", core.IfcError))
            f = core.bim_model().open_ifc(path)
        ifc_bridge.list_contents(props, f, path)
        props.ifc_path = path
        return f"{Path(path).name}: {len(props.ifc_classes)} classes, {len(props.ifc_systems)} systems"


class MPAR_OT_record_pipe(MparOperatorMixin, bpy.types.Operator):
    """Record a pipe found behind the wall (e.g. by the RF scanner) into the IFC model: into
    Bonsai's open project when there is one (saved with it), else into the imported file"""

    bl_idname = "mpar.record_pipe"
    bl_label = "Record Detected Pipe"
    bl_options = {"REGISTER", "UNDO"}

    start_m: FloatVectorProperty(name="Start", size=3, subtype="XYZ", unit="LENGTH")
    end_m: FloatVectorProperty(name="End", size=3, subtype="XYZ", unit="LENGTH", default=(1.0, 0.0, 0.0))
    diameter_mm: FloatProperty(name="Diameter (mm)", default=50.0, min=1.0, max=4999.0)
    confidence: FloatProperty(name="Confidence", default=1.0, min=0.0, max=1.0)
    source: StringProperty(name="Source", default="RF scanner")
    system: StringProperty(name="System", default="", description="Name or GlobalId of a system to join")

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context) and poll_ifc_model(cls, context)

    def run(self, context):
        props = context.scene.mpar
        wb = core.bim_writeback()
        detection = wb.Detection(
            tuple(self.start_m),
            tuple(self.end_m),
            self.diameter_mm,
            self.confidence,
            self.source,
            system=self.system or None,
        ).checked()  # raises before anything is written
        bonsai_operator = None
        if ifc_bridge.bonsai_file_for(props.ifc_path) is not None:
            path = props.ifc_path
            bonsai_operator = ifc_bridge.bonsai_operator()
        else:
            path = str(input_file(props.ifc_path, "IFC file", core.IfcError))
        self._pending = (context.scene, path, detection)
        if bonsai_operator is not None:
            # as Bonsai's own IFC operators: its execute runs _execute inside a transaction of
            # Bonsai's undo history, so Blender's undo and redo take the entity out and put it
            # back (through Bonsai's undo_post / redo_post handlers)
            bonsai_operator.execute(self, context)
        else:
            self._execute(context)
        gid, obj, where = self._result
        return f"recorded {obj.name} ({gid}) into {where}"

    # Bonsai's transaction writes these on the operator (its tool.Ifc.Operator declares them)
    transaction_key = ""
    transaction_data = None

    def _execute(self, context) -> None:
        """The IFC edit itself (Bonsai's ``_execute`` convention)."""
        self._result = ifc_bridge.record_detection(*self._pending)


# -- wall, tags, rig, observers -------------------------------------------------------------------


class MPAR_OT_add_wall(MparOperatorMixin, bpy.types.Operator):
    """Add the wall: a plane whose face is the projection plane (origin = wall mm 0, 0 at its
    bottom-left corner, normal into the room), at the 3D cursor"""

    bl_idname = "mpar.add_wall"
    bl_label = "Add Wall"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context) and poll_absent(cls, context, cv.ROLE_WALL, ONE_WALL)

    def run(self, context):
        p = context.scene.mpar
        obj = tools.make_wall(
            context.scene, p.wall_width_m, p.wall_height_m, tuple(context.scene.cursor.location), 0.0
        )
        context.view_layer.objects.active = obj
        return f"added wall {p.wall_width_m:.2f} x {p.wall_height_m:.2f} m"


class MPAR_OT_load_layout(MparOperatorMixin, bpy.types.Operator):
    """Add the tags of a layout file (JSON, e.g. samples/demo_layout.json) to the wall; without a
    wall, first make one covering the tags at the 3D cursor (or at the file's wall frame)"""

    bl_idname = "mpar.load_layout"
    bl_label = "Load Layout"
    bl_options = {"REGISTER", "UNDO"}

    filepath: StringProperty(subtype="FILE_PATH", default="", options=BLEND_RELATIVE)
    filter_glob: StringProperty(default="*.json", options={"HIDDEN"})

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context)

    def invoke(self, context, event):
        context.window_manager.fileselect_add(self)
        return {"RUNNING_MODAL"}

    def run(self, context):

        path = Path(bpy.path.abspath(self.filepath))
        layout = core.tags.load_layout(path)  # raises ConfigError on a bad file, before any change
        if not layout.tags:
            raise core.ConfigError(f"{path} has no tags")
        scene = context.scene
        if has_role(context, cv.ROLE_WALL):
            _check_tags(scene, layout.tags)  # a clash with the wall's tags, or off it: refused here
        else:
            core.tags.check_tags_on_wall(layout)  # overlaps in the file: refused before the wall
            data = json.loads(path.read_text())
            raw = (data.get("wall_frame") or data.get("wall")) if isinstance(data, dict) else None
            frame = core.wall.WallFrame.from_dict(raw) if isinstance(raw, dict) and "normal" in raw else None
            lo, hi = layout.wall_extent_mm()
            size = (hi - lo) / 1000.0
            obj = tools.make_wall(scene, float(size[0]), float(size[1]), tuple(scene.cursor.location), 0.0)
            tools.offset_wall_mesh(obj, lo / 1000.0)  # the mesh covers the tags; the origin stays wall (0, 0)
            if frame is not None:
                obj.matrix_world = tools.to_blender_matrix(tools.wall_object_matrix(frame))
            context.view_layer.update()
        _add_tags(context, layout.tags)
        scene.mpar.tag_id = min(max(layout.ids()) + 1, core.tags.MAX_ID)
        return f"loaded {len(layout.tags)} tags from {path.name}"


def _wall_items(self, context):
    path = context.scene.mpar.ifc_path if context is not None and context.scene is not None else ""
    return ifc_bridge.wall_items(bpy.path.abspath(path)) if path else ifc_bridge.wall_items("")


def _selected_wall(context) -> str:
    """The GlobalId of the active object when it is an imported IFC wall, else ""; an active
    IFC element of another class is a ``ConfigError`` (the user meant it)."""
    obj = context.active_object
    if obj is None or obj.get(cv.ROLE) != cv.ROLE_IFC:
        return ""
    cls = str(obj.get(cv.IFC_CLASS, ""))
    if not cls.startswith("IfcWall"):
        raise core.ConfigError(f"the active object {obj.name!r} is an {cls or 'element'}, not an IfcWall")
    return str(obj.get(cv.IFC_GLOBAL_ID, ""))


class MPAR_OT_add_wall_from_ifc(MparOperatorMixin, bpy.types.Operator):
    """Add the wall at the room-side face of an IfcWall of the model, the size of that face: the
    active object if it is an imported wall, else the wall chosen by name (the file's only
    wall needs no choice)"""

    bl_idname = "mpar.add_wall_from_ifc"
    bl_label = "Wall from IFC"
    bl_options = {"REGISTER", "UNDO"}

    wall: EnumProperty(name="Wall", items=_wall_items, description="The file's walls by name")
    global_id: StringProperty(name="Wall GlobalId", default="", options={"SKIP_SAVE"})

    @classmethod
    def poll(cls, context):
        return (
            poll_needs(cls, context)
            and poll_absent(cls, context, cv.ROLE_WALL, ONE_WALL)
            and poll_ifc_model(cls, context)
        )

    def invoke(self, context, event):
        # The wall is known (given, selected, the only one): go; else offer the walls by name.
        try:
            known = bool(self.global_id or _selected_wall(context))
        except core.MparError:
            known = True  # execute reports it
        if known or len(_wall_items(self, context)) <= 2:
            return self.execute(context)
        return context.window_manager.invoke_props_dialog(self)

    def draw(self, context):
        self.layout.prop(self, "wall")

    def run(self, context):
        scene = context.scene
        if ifc_bridge.bonsai_file_for(scene.mpar.ifc_path) is not None:
            path = scene.mpar.ifc_path or ifc_bridge.bonsai_ifc_path()  # Bonsai's model in memory
        else:
            path = input_file(scene.mpar.ifc_path, "IFC file", core.IfcError)
        wall = self.global_id or _selected_wall(context) or (self.wall if self.wall != "NONE" else "")
        face = ifc_bridge.wall_face(str(path), wall)
        obj = tools.make_wall(scene, face.length_mm / 1000.0, face.height_mm / 1000.0, (0.0, 0.0, 0.0), 0.0)
        obj.matrix_world = tools.to_blender_matrix(tools.wall_object_matrix(face.frame))
        obj["ifc_global_id"] = face.global_id
        return f"added the wall at the room face of {face.name or face.global_id}"


def _check_tags(scene, new_tags: list) -> None:
    """Refuse ``new_tags`` on the wall (``ConfigError``): an id the wall has, reserved or out of
    range, a bad size, a tag off the wall's face or overlapping another (mpar_addon.tags)."""
    wall_obj = adapters.the_wall(scene)
    wall = adapters.wall_frame(wall_obj)
    existing = adapters.tag_layout(scene, wall).tags if adapters.tags_of(scene) else []
    for t in new_tags:
        clash = next((e for e in existing if e.id == t.id), None)
        if clash is not None:
            raise core.ConfigError(f"tag id {t.id} is used twice: the wall already has it")
    layout = core.tags.TagLayout(existing + new_tags)  # ids in range, not reserved, unique, sizes valid
    core.tags.check_tags_on_wall(layout, adapters.wall_window_mm(wall_obj, wall))


def _add_tags(context, new_tags: list) -> list:
    """Check the wall's layout with ``new_tags`` added (:func:`_check_tags`), then create them.
    Nothing is created when the check fails."""
    _check_tags(context.scene, new_tags)
    wall_obj = adapters.the_wall(context.scene)
    return [tools.make_tag(context.scene, wall_obj, t, core.tags.FAMILY) for t in new_tags]


class MPAR_OT_add_tag(MparOperatorMixin, bpy.types.Operator):
    """Add one tag anchor on the wall where the 3D cursor projects onto it"""

    bl_idname = "mpar.add_tag"
    bl_label = "Add Tag"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL)

    def run(self, context):
        p = context.scene.mpar
        wall = adapters.wall_frame(adapters.the_wall(context.scene))
        at = wall.to_wall_mm(np.array([tuple(context.scene.cursor.location)]))[0]
        tag = core.tags.Tag(int(p.tag_id), float(p.tag_size_mm), (float(at[0]), float(at[1])))
        _add_tags(context, [tag])
        p.tag_id = min(p.tag_id + 1, core.tags.MAX_ID)
        return f"added tag {tag.id} at ({at[0]:.0f}, {at[1]:.0f}) mm"


def tag_at_ray(context, origin_world_m, direction_world, snap_mm: float = 10.0):
    """The next tag (``scene.mpar`` id and size) where a view ray meets the wall plane, snapped
    to ``snap_mm``; ``None`` when the ray misses the wall.  Checked (on the wall, no overlap,
    id free) but not added."""
    scene = context.scene
    wall = adapters.wall_frame(adapters.the_wall(scene))
    m = wall.wall_from_world
    origin = wall.to_wall_mm(np.asarray([origin_world_m], dtype=np.float64))[0]
    direction = m[:3, :3] @ np.asarray(direction_world, dtype=np.float64)
    at = core.bim_projector_view().ray_on_wall(origin, direction, snap_mm)
    if at is None:
        return None
    p = scene.mpar
    tag = core.tags.Tag(int(p.tag_id), float(p.tag_size_mm), (float(at[0]), float(at[1])))
    _check_tags(scene, [tag])
    return tag


class MPAR_OT_place_tag(bpy.types.Operator):
    """Place tags by clicking on the wall: the pointer's ray meets the wall plane (snapped to
    10 mm); click to add the next tag there, Esc or right-click to stop"""

    bl_idname = "mpar.place_tag"
    bl_label = "Place Tags by Clicking"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        if not poll_needs(cls, context, cv.ROLE_WALL):
            return False
        if context.area is None or context.area.type != "VIEW_3D":
            cls.poll_message_set("Run it from the 3D View")
            return False
        return True

    def invoke(self, context, event):
        context.window_manager.modal_handler_add(self)
        context.workspace.status_text_set("MPAR: click on the wall to add a tag, Esc / right-click to stop")
        self.added = 0
        return {"RUNNING_MODAL"}

    def _ray(self, context, event):
        from bpy_extras import view3d_utils

        region, rv3d = context.region, context.region_data
        xy = (event.mouse_region_x, event.mouse_region_y)
        origin = view3d_utils.region_2d_to_origin_3d(region, rv3d, xy)
        direction = view3d_utils.region_2d_to_vector_3d(region, rv3d, xy)
        return tuple(origin), tuple(direction)

    def modal(self, context, event):
        if event.type in {"ESC", "RIGHTMOUSE"} and event.value == "PRESS":
            context.workspace.status_text_set(None)
            context.area.header_text_set(None)
            self.report({"INFO"}, f"placed {self.added} tag(s)")
            return {"FINISHED"} if self.added else {"CANCELLED"}
        if event.type == "MOUSEMOVE" and context.region_data is not None:
            try:
                tag = tag_at_ray(context, *self._ray(context, event))
                text = (
                    "off the wall"
                    if tag is None
                    else f"tag {tag.id} at ({tag.center_mm[0]:.0f}, {tag.center_mm[1]:.0f}) mm"
                )
            except core.MparError as e:
                text = str(e)
            context.area.header_text_set(f"MPAR: {text}")
            return {"RUNNING_MODAL"}
        if event.type == "LEFTMOUSE" and event.value == "PRESS" and context.region_data is not None:
            try:
                tag = tag_at_ray(context, *self._ray(context, event))
                if tag is not None:
                    _add_tags(context, [tag])
                    context.scene.mpar.tag_id = min(tag.id + 1, core.tags.MAX_ID)
                    self.added += 1
            except core.MparError as e:
                self.report({"WARNING"}, str(e))  # one refused click; placing goes on
            return {"RUNNING_MODAL"}
        return {"PASS_THROUGH"}


class MPAR_OT_add_tag_grid(MparOperatorMixin, bpy.types.Operator):
    """Lay out a grid of tags on the wall (ids row by row from the bottom-left)"""

    bl_idname = "mpar.add_tag_grid"
    bl_label = "Tag Grid"
    bl_options = {"REGISTER", "UNDO"}

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL)

    def run(self, context):
        p = context.scene.mpar
        grid = core.tags.TagLayout.grid(
            p.grid_cols,
            p.grid_rows,
            p.grid_pitch_mm,
            p.tag_size_mm,
            (p.grid_origin_x_mm, p.grid_origin_y_mm),
            p.tag_id,
        )
        _add_tags(context, grid.tags)
        p.tag_id = min(grid.tags[-1].id + 1, core.tags.MAX_ID)
        return f"added {len(grid.tags)} tags, ids {grid.tags[0].id}..{grid.tags[-1].id}"


class MPAR_OT_add_rig(MparOperatorMixin, bpy.types.Operator):
    """Add the projector rig (the built-in camera-on-projector model) in front of the wall's
    tagged area, facing it, its picture centred on the tags"""

    bl_idname = "mpar.add_rig"
    bl_label = "Add Rig"
    bl_options = {"REGISTER", "UNDO"}

    distance_m: FloatProperty(name="Distance", default=2.0, min=0.3, max=20.0, unit="LENGTH")

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL) and poll_absent(
            cls, context, cv.ROLE_RIG, "The scene has a rig already"
        )

    def run(self, context):
        scene = context.scene
        wall = adapters.wall_frame(adapters.the_wall(scene))
        sim = core.sim_rig()
        model = core.rig.RigModel.default()
        if adapters.tags_of(scene):
            target = adapters.tag_layout(scene, wall).center_mm
        else:
            target = np.array([scene.mpar.wall_width_m, scene.mpar.wall_height_m]) * 500.0
        pose = sim.pose_facing_wall([target[0], target[1], self.distance_m * 1000.0])
        sim.centre_picture(model, pose, target)  # centre the picture on the tags
        tools.make_rig(scene, model, optics.local_from_device(pose, wall))
        return f"added the projector rig {self.distance_m:.2f} m from the wall"


class MPAR_OT_add_observer(MparOperatorMixin, bpy.types.Operator):
    """Add an observer (an empty at eye height above the wall's base) where the 3D cursor
    stands; it must stand in front of the wall"""

    bl_idname = "mpar.add_observer"
    bl_label = "Add Observer"
    bl_options = {"REGISTER", "UNDO"}

    eye_height_m: FloatProperty(
        name="Eye Height",
        default=cv.EYE_HEIGHT_M,
        min=0.3,
        max=3.0,
        unit="LENGTH",
        description="Height of the eye above the wall's base (a child, a seated or a standing person)",
    )

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL)

    def run(self, context):
        scene = context.scene
        wall_obj = adapters.the_wall(scene)
        wall = adapters.wall_frame(wall_obj)
        x, y, _ = scene.cursor.location
        floor_z = float(tools.matrix(wall_obj.matrix_world)[2, 3])
        loc = (x, y, floor_z + self.eye_height_m)
        eye = wall.to_wall_mm(np.array([loc]))[0]
        if not eye[2] > 0:
            raise core.ConfigError(
                f"an observer at the 3D cursor would stand on the wrong side of the wall ({-eye[2]:.0f} mm behind its face)"
            )
        n = len(tools.objects_with_role(scene, cv.ROLE_OBSERVER)) + 1
        obj = tools.make_observer(scene, loc, f"Observer {n}")
        scene.mpar.observer = obj
        return f"added {obj.name} {eye[2] / 1000.0:.2f} m in front of the wall"


# -- silhouettes ----------------------------------------------------------------------------------


class MPAR_OT_compute_silhouettes(MparOperatorMixin, bpy.types.Operator):
    """Outline the IFC elements behind the wall as curves on the wall plane: orthographic, or as
    the active observer sees them through the wall (paper equation 4)"""

    bl_idname = "mpar.compute_silhouettes"
    bl_label = "Compute Silhouettes"
    bl_options = {"REGISTER", "UNDO"}

    mode: EnumProperty(
        name="Mode",
        items=[
            ("SCENE", "From Settings", ""),
            ("ORTHOGRAPHIC", "Orthographic", ""),
            ("OBSERVER", "Observer", ""),
        ],
        default="SCENE",
    )

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL, cv.ROLE_IFC)

    def run(self, context):
        scene = context.scene
        mode = scene.mpar.silhouette_mode if self.mode == "SCENE" else self.mode
        wall_obj = adapters.the_wall(scene)
        wall = adapters.wall_frame(wall_obj)
        kind = mode.lower()
        observer = active_observer(context) if mode == "OBSERVER" else None
        eye = adapters.eye_mm(observer, wall) if observer is not None else None
        result, source = ifc_bridge.silhouettes_stamped(scene, wall_obj, eye, scene.mpar.max_depth_mm)
        old = [o for o in adapters.overlay_curves(scene) if o.get(cv.OVERLAY_KIND) == kind]
        if observer is not None:
            old = [o for o in old if o.get(cv.OVERLAY_OBSERVER) == observer.name]
        tools.remove_objects(old)
        coll = tools.ensure_collection(scene, cv.COLLECTION_OVERLAY)
        made = 0
        lift = np.array([0.0, 0.0, 2 * cv.TAG_LIFT_M * 1000.0])
        for meta, outlines in result:
            if not outlines:
                continue
            world = [wall.to_world_m(np.hstack([o, np.zeros((len(o), 1))]) + lift) for o in outlines]
            props = {
                cv.ROLE: cv.ROLE_OVERLAY,
                cv.OVERLAY_KIND: kind,
                cv.OVERLAY_COLOR: SIL_COLORS[kind],
                cv.OVERLAY_WIDTH_MM: 6.0,
                cv.IFC_GLOBAL_ID: meta.get("global_id", ""),
                cv.IFC_CLASS: meta.get("ifc_class", ""),
                cv.OVERLAY_SOURCE: json.dumps(source, sort_keys=True),
            }
            if eye is not None:
                props[cv.OVERLAY_OBSERVER] = observer.name
                props[cv.OVERLAY_EYE_MM] = str([round(float(v), 3) for v in eye])
            suffix = f" @ {observer.name}" if observer is not None else ""
            tools.make_polyline_curves(
                coll,
                f"Silhouette {meta.get('ifc_class', '')} {meta.get('global_id', '')}{suffix}",
                world,
                props,
            )
            made += 1
        return f"{made} {kind} silhouettes" + (f" for {observer.name}" if observer is not None else "")


# -- outputs --------------------------------------------------------------------------------------


class MPAR_OT_print_tag_sheet(MparOperatorMixin, bpy.types.Operator):
    """Write the wall's tags as printable pages at true scale (PNG with DPI, and a PDF), each with
    a 100 mm scale bar to check the print"""

    bl_idname = "mpar.print_tag_sheet"
    bl_label = "Print Tag Sheet"
    bl_options = {"REGISTER"}

    directory: StringProperty(subtype="DIR_PATH", default="", options={"SKIP_SAVE", *BLEND_RELATIVE})

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL, cv.ROLE_TAG)

    def run(self, context):
        p = context.scene.mpar
        layout = adapters.tag_layout(context.scene)
        out = output_dir(self.directory, "tag sheet folder") if self.directory else out_dir(context)
        with Progress(context) as progress:
            paths = tag_sheet.write_sheets(layout, out, p.sheet_page, p.sheet_dpi, p.sheet_pdf, progress)
        return f"wrote {len(paths)} files to {out}"


class MPAR_OT_export_scene(MparOperatorMixin, bpy.types.Operator):
    """Export the projection scene (wall, tags, rig, observers, orthographic overlay) as the JSON
    file the worker reads"""

    bl_idname = "mpar.export_scene"
    bl_label = "Export Scene"
    bl_options = {"REGISTER"}

    filepath: StringProperty(subtype="FILE_PATH", default="", options={"SKIP_SAVE", *BLEND_RELATIVE})

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL, cv.ROLE_TAG)

    def run(self, context):
        path = output_file(self.filepath or context.scene.mpar.scene_path, "scene file")
        ifc_bridge.refuse_stale(context.scene, ("orthographic",))  # the overlay the worker projects
        data = blend_scene.scene_dict(context.scene)
        path = blend_scene.save_scene_file(data, path)
        return f"exported the scene to {path}"


def _ideal_projector_frame(scene, wall, overlay) -> tuple[np.ndarray, object]:
    """The overlay drawn at the rig's true pose: what a perfectly registered projector shows."""
    rig_obj = adapters.the_rig(scene)
    model = adapters.rig_model(rig_obj)
    pose = adapters.rig_pose(rig_obj, wall)
    projector_from_wall = core.rig.plane_homography(model.projector, core.rig.invert_rigid(pose))
    w, h = model.projector.size
    canvas = np.zeros((h, w, 3), np.uint8)
    return core.overlay.draw_overlay(overlay, projector_from_wall, canvas), model


def _observer_overlay(scene, wall_obj, wall, eye) -> core.overlay.Overlay:
    """What the observer-dependent system projects for this eye: the IFC outlines seen from it
    (computed now), else the overlay curves already in the scene."""
    if any(o.get(cv.ROLE) == cv.ROLE_IFC for o in scene.objects):
        prims = []
        color = core.overlay.parse_color(SIL_COLORS["observer"])
        for _meta, outlines in ifc_bridge.silhouettes(scene, wall_obj, eye, scene.mpar.max_depth_mm):
            prims += [core.overlay.Polyline(o, color, 6.0, True) for o in outlines]
        return core.overlay.Overlay(prims, "observer silhouettes")
    return adapters.overlay_from_curves(scene, wall)


class MPAR_OT_preview_observer(MparOperatorMixin, bpy.types.Operator):
    """Render the wall from the active observer's eye with the projector showing the overlay for
    that eye (Cycles; the wall drawn see-through so the hidden elements show behind it)"""

    bl_idname = "mpar.preview_observer"
    bl_label = "Preview Observer View"
    bl_options = {"REGISTER", "UNDO"}

    xray: BoolProperty(name="See-through Wall", default=True)
    filepath: StringProperty(subtype="FILE_PATH", default="", options={"SKIP_SAVE", *BLEND_RELATIVE})

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL, cv.ROLE_TAG, cv.ROLE_RIG, cv.ROLE_OBSERVER)

    def run(self, context):
        scene = context.scene
        p = scene.mpar
        wall_obj = adapters.the_wall(scene)
        wall = adapters.wall_frame(wall_obj)
        observer = active_observer(context)
        eye = adapters.eye_mm(observer, wall)
        overlay = _observer_overlay(scene, wall_obj, wall, eye)
        frame, model = _ideal_projector_frame(scene, wall, overlay)
        out = (
            output_file(self.filepath, "preview image")
            if self.filepath
            else out_dir(context) / f"preview_{bpy.path.clean_name(observer.name)}.png"
        )
        bounds = overlay.bounds_mm()
        if bounds is None:
            centre = adapters.tag_layout(scene, wall).center_mm
        else:
            centre = (np.min(bounds, axis=0) + np.max(bounds, axis=0)) / 2.0
        target = np.append(centre, 0.0)
        size = (1280 * p.preview_percent // 100, 720 * p.preview_percent // 100)
        eye_intr = core.rig.Intrinsics.from_hfov(size[0], size[1], 70.0)
        cam_local = optics.local_from_device(core.rig.look_at(eye, target), wall)
        rig_obj = adapters.the_rig(scene)
        distance_m = adapters.rig_pose(rig_obj, wall)[2, 3] / 1000.0
        # as bright on the wall as at the 2 m the default power is set for: a readable preview
        _light, _cam, img = rig_sim.ensure_sim_rig(
            rig_obj, rig_sim.DEFAULT_ENERGY_W * max(1.0, distance_m / 2.0) ** 2
        )
        rig_sim.set_projector_frame(img, frame)
        out.parent.mkdir(parents=True, exist_ok=True)
        with (
            Progress(context) as progress,
            rig_sim.eye_camera(scene, cam_local, eye_intr) as cam,
            rig_sim.xray_wall(wall_obj, enabled=self.xray),
        ):
            progress(0, 1)
            with rig_sim.render_settings(scene, cam, size, max(p.sim_samples, 16), rig_sim.DEFAULT_AMBIENT):
                rig_sim.render_to_array(scene, out)
            progress(1, 1)
        name = f"MPAR Preview {observer.name}"
        old = bpy.data.images.get(name)
        if old is not None:
            bpy.data.images.remove(old)
        bpy.data.images.load(str(out)).name = name
        return f"rendered {observer.name}'s view to {out}"


class MPAR_OT_simulate_rig(MparOperatorMixin, bpy.types.Operator):
    """Render a short sequence of the rig camera in Cycles, the projector a spot light showing
    what the projection session itself shows (its markers, then the overlay at the pose it
    measured), and save it for the worker: camera frames in <folder>/camera, the projector
    frames that lit them in <folder>/projector.  From the UI one frame per step, Esc stops"""

    bl_idname = "mpar.simulate_rig"
    bl_label = "Simulate Rig"
    bl_options = {"REGISTER", "UNDO"}

    directory: StringProperty(subtype="DIR_PATH", default="", options={"SKIP_SAVE", *BLEND_RELATIVE})

    @classmethod
    def poll(cls, context):
        return poll_needs(cls, context, cv.ROLE_WALL, cv.ROLE_TAG, cv.ROLE_RIG)

    def _start(self, context):
        """Check everything, then the frame generator and what the report needs."""
        import cv2

        scene = context.scene
        p = scene.mpar
        wall = adapters.wall_frame(adapters.the_wall(scene))
        out = (
            output_dir(self.directory, "camera frame folder") if self.directory else out_dir(context) / "rig"
        )
        self.cam_dir, self.proj_dir = out / "camera", out / "projector"
        self.tags = adapters.tag_layout(scene, wall)
        self.n, self.frames, self.holder = p.sim_frames, [], []
        if p.projector_image_path:  # a picture of the user's own, shown unchanged on every frame
            path = str(input_file(p.projector_image_path, "projector frame image"))
            frame = cv2.imread(path, cv2.IMREAD_COLOR)
            if frame is None:
                raise core.ConfigError(f"cannot read the projector frame image {path}")
            size = adapters.rig_model(adapters.the_rig(scene)).projector.size
            if frame.shape[1::-1] != size:
                frame = cv2.resize(frame, size, interpolation=cv2.INTER_AREA)
            source = rig_sim.BlenderRigSource(
                scene, self.n, samples=p.sim_samples, save_dir=self.cam_dir, projector_dir=self.proj_dir
            )
            source.observe_output(frame)
            self.holder.append(source)
            self.fixed = Path(path).name
            return ({"state": None} for _ in source)
        self.fixed = None
        ifc_bridge.refuse_stale(scene, ("orthographic",))  # the overlay the session projects
        overlay = adapters.overlay_from_curves(scene, wall, ("orthographic",))
        return rig_sim.iter_session(
            scene,
            self.n,
            samples=p.sim_samples,
            overlay=overlay,
            save_dir=self.cam_dir,
            projector_dir=self.proj_dir,
            source_out=self.holder,
        )

    def _summary(self, stopped: bool = False) -> str:
        source = self.holder[0]
        each = f"{np.median(source.render_s):.1f} s each" if source.render_s else "none rendered"
        done = f"{len(self.frames)} of {self.n}" if stopped else f"{len(self.frames)}"
        if self.fixed is not None:
            return f"rendered {done} camera frame(s) lit by {self.fixed} to {self.cam_dir} ({each})"
        states = [f["state"] for f in self.frames]
        errors = rig_sim.registration_errors_mm(self.frames, self.tags, source.model.projector.size)
        error = (
            f", {float(np.sqrt(np.mean(errors**2))):.2f} mm RMS against the rig's true pose"
            if errors.size
            else ""
        )
        return (
            f"rendered {done} camera frame(s) to {self.cam_dir} (projector frames in {self.proj_dir}): "
            f"{states.count('fresh')} fresh{error}, {each}"
        )

    def run(self, context):
        frames = self._start(context)
        with Progress(context) as progress:
            for f in frames:
                self.frames.append(f)
                progress(len(self.frames), self.n)
        return self._summary()

    # From the UI: one frame per timer tick, so Blender stays responsive and Esc can stop it.
    def invoke(self, context, event):
        try:
            self.gen = self._start(context)
        except core.MparError as e:
            return self._fail(str(e))
        wm = context.window_manager
        self.timer = wm.event_timer_add(0.05, window=context.window)
        wm.modal_handler_add(self)
        wm.progress_begin(0, self.n)
        context.workspace.status_text_set("MPAR: simulating the rig, Esc to stop")
        return {"RUNNING_MODAL"}

    def _finish(self, context, stopped: bool):
        wm = context.window_manager
        wm.event_timer_remove(self.timer)
        wm.progress_end()
        context.workspace.status_text_set(None)
        self.gen.close()  # restores the render settings when stopped early
        self.report({"WARNING" if stopped else "INFO"}, self._summary(stopped))
        return {"FINISHED"} if self.frames else {"CANCELLED"}

    def modal(self, context, event):
        if event.type == "ESC":
            return self._finish(context, stopped=True)
        if event.type != "TIMER":
            return {"PASS_THROUGH"}
        try:
            self.frames.append(next(self.gen))
        except StopIteration:
            return self._finish(context, stopped=False)
        except core.MparError as e:
            self.report({"ERROR"}, " ".join(str(e).split()))
            return self._finish(context, stopped=True)
        context.window_manager.progress_update(len(self.frames))
        return {"RUNNING_MODAL"}


CLASSES = (
    MPAR_OT_import_ifc,
    MPAR_OT_list_ifc,
    MPAR_OT_record_pipe,
    MPAR_OT_add_wall,
    MPAR_OT_load_layout,
    MPAR_OT_add_wall_from_ifc,
    MPAR_OT_add_tag,
    MPAR_OT_place_tag,
    MPAR_OT_add_tag_grid,
    MPAR_OT_add_rig,
    MPAR_OT_add_observer,
    MPAR_OT_compute_silhouettes,
    MPAR_OT_print_tag_sheet,
    MPAR_OT_export_scene,
    MPAR_OT_preview_observer,
    MPAR_OT_simulate_rig,
)
