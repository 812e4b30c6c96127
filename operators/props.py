"""MPAR settings: one property group on the scene (``scene.mpar``), read by operators and panels.

These are UI settings only.  What the worker needs (wall, tags, rig, observers, overlay) lives on
the objects as plain ID properties (:mod:`.conventions`), so a .blend is readable without the
extension registered.
"""

import bpy
from bpy.props import (
    BoolProperty,
    CollectionProperty,
    EnumProperty,
    FloatProperty,
    IntProperty,
    PointerProperty,
    StringProperty,
)

from . import conventions as cv
from .op_base import BLEND_RELATIVE


def _is_observer(_self, obj):
    return obj.get(cv.ROLE) == cv.ROLE_OBSERVER


class MparIfcChoice(bpy.types.PropertyGroup):
    """One class or system of the IFC file, to import or not (``name``: the IFC class, or the
    system's GlobalId; ``label``: what the list shows)."""

    label: StringProperty(name="Label")
    count: IntProperty(name="Elements", min=0)
    use: BoolProperty(name="Import", default=False)


class MparSceneProps(bpy.types.PropertyGroup):
    # wall
    wall_width_m: FloatProperty(name="Width", default=4.4, min=0.1, soft_max=20.0, unit="LENGTH")
    wall_height_m: FloatProperty(name="Height", default=2.8, min=0.1, soft_max=10.0, unit="LENGTH")
    # tags
    tag_id: IntProperty(name="Tag Id", default=0, min=0, max=586, description="Id of the next tag added")
    tag_size_mm: FloatProperty(
        name="Tag Size (mm)", default=120.0, min=10.0, max=2000.0, description="Edge of the black square"
    )
    grid_cols: IntProperty(name="Columns", default=10, min=1, max=40)
    grid_rows: IntProperty(name="Rows", default=6, min=1, max=40)
    grid_pitch_mm: FloatProperty(name="Pitch (mm)", default=400.0, min=20.0, max=5000.0)
    grid_origin_x_mm: FloatProperty(name="First X (mm)", default=300.0)
    grid_origin_y_mm: FloatProperty(name="First Y (mm)", default=300.0)
    # IFC and silhouettes
    ifc_path: StringProperty(name="IFC File", subtype="FILE_PATH", default="", options=BLEND_RELATIVE)
    ifc_classes: CollectionProperty(type=MparIfcChoice, name="IFC Classes")
    ifc_systems: CollectionProperty(type=MparIfcChoice, name="IFC Systems")
    ifc_contents_path: StringProperty(
        name="Listed IFC File", default="", description="The file the class and system lists are of"
    )
    silhouette_mode: EnumProperty(
        name="Silhouettes",
        items=[
            (
                "OBSERVER",
                "Observer",
                "Outlines seen from the active observer's eye through the wall (paper eq. 4)",
            ),
            ("ORTHOGRAPHIC", "Orthographic", "Outlines projected straight onto the wall, for everyone"),
        ],
        default="ORTHOGRAPHIC",
    )
    observer: PointerProperty(name="Observer", type=bpy.types.Object, poll=_is_observer)
    max_depth_mm: FloatProperty(
        name="Max Depth (mm)",
        default=1000.0,
        min=1.0,
        description="Elements deeper behind the face are ignored",
    )
    show_projector: BoolProperty(
        name="Show Projector",
        default=True,
        description="Draw the rig's frustum, its picture on the wall and the overlay it projects, in the 3D view",
    )
    # output
    output_dir: StringProperty(
        name="Output", subtype="DIR_PATH", default="//mpar_out/", options=BLEND_RELATIVE
    )
    scene_path: StringProperty(
        name="Scene File", subtype="FILE_PATH", default="//mpar_scene.json", options=BLEND_RELATIVE
    )
    sheet_page: EnumProperty(
        name="Page", items=[("A4", "A4", ""), ("A3", "A3", ""), ("LETTER", "Letter", "")], default="A4"
    )
    sheet_dpi: IntProperty(name="DPI", default=300, min=72, max=1200)
    sheet_pdf: BoolProperty(name="PDF", default=True, description="Write a PDF beside the PNG pages")
    # rendering
    sim_samples: IntProperty(name="Samples", default=8, min=1, max=4096)
    sim_frames: IntProperty(name="Frames", default=1, min=1, max=10000)
    preview_percent: IntProperty(name="Preview Size %", default=50, min=5, max=100, subtype="PERCENTAGE")
    projector_image_path: StringProperty(
        name="Projector Frame",
        subtype="FILE_PATH",
        default="",
        options=BLEND_RELATIVE,
        description="Image the simulated projector shows; empty: the overlay drawn at the rig's true pose",
    )


CLASSES = (MparIfcChoice, MparSceneProps)


def register_props():
    bpy.types.Scene.mpar = PointerProperty(type=MparSceneProps)


def unregister_props():
    del bpy.types.Scene.mpar
