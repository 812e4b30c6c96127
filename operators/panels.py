"""Sidebar panels of the 3D View, tab "MPAR".  They draw settings and operator buttons only; every
number they show is a stored property, never computed here."""

import bpy

from . import conventions as cv


class _MparPanel:
    bl_space_type = "VIEW_3D"
    bl_region_type = "UI"
    bl_category = "MPAR"

    @classmethod
    def poll(cls, context):
        return context.scene is not None and hasattr(context.scene, "mpar")


class MPAR_PT_wall(_MparPanel, bpy.types.Panel):
    bl_label = "Wall and Tags"

    def draw(self, context):
        p = context.scene.mpar
        col = self.layout.column(align=True)
        row = col.row(align=True)
        row.prop(p, "wall_width_m")
        row.prop(p, "wall_height_m")
        col.operator("mpar.add_wall", icon="MESH_PLANE")
        col.separator()
        col.prop(p, "tag_id")
        col.prop(p, "tag_size_mm")
        col.operator("mpar.add_tag", icon="IMAGE_PLANE")
        col.operator("mpar.place_tag", icon="RESTRICT_SELECT_OFF")
        box = col.box().column(align=True)
        row = box.row(align=True)
        row.prop(p, "grid_cols")
        row.prop(p, "grid_rows")
        box.prop(p, "grid_pitch_mm")
        row = box.row(align=True)
        row.prop(p, "grid_origin_x_mm")
        row.prop(p, "grid_origin_y_mm")
        box.operator("mpar.add_tag_grid", icon="MESH_GRID")
        obj = context.active_object
        if obj is not None and obj.get(cv.ROLE) == cv.ROLE_TAG:
            col.label(
                text=f"Tag {obj.get(cv.TAG_ID)}: {obj.get(cv.TAG_SIZE_MM, 0):g} mm, {obj.get(cv.TAG_FAMILY, '')}"
            )


class MPAR_PT_ifc(_MparPanel, bpy.types.Panel):
    bl_label = "IFC Model and Silhouettes"

    def draw(self, context):
        p = context.scene.mpar
        col = self.layout.column(align=True)
        col.prop(p, "ifc_path", text="")
        col.operator("mpar.list_ifc", icon="OUTLINER")
        if len(p.ifc_classes):
            box = col.box().column(align=True)
            box.label(text="Classes")
            for item in p.ifc_classes:
                box.prop(item, "use", text=f"{item.label} ({item.count})")
            if len(p.ifc_systems):
                box.label(text="Systems (none ticked: all)")
                for item in p.ifc_systems:
                    box.prop(item, "use", text=f"{item.label} ({item.count})")
        col.operator("mpar.import_ifc", icon="IMPORT")
        col.operator("mpar.add_wall_from_ifc", icon="MOD_BUILD")
        col.operator("mpar.add_surface", icon="MOD_BUILD")
        col.operator("mpar.record_pipe", icon="ADD")
        col.separator()
        col.prop(p, "silhouette_mode", expand=True)
        col.prop(p, "observer")
        col.prop(p, "max_depth_mm")
        col.operator("mpar.compute_silhouettes", icon="MOD_OUTLINE")
        obj = context.active_object
        if obj is not None and obj.get(cv.ROLE) == cv.ROLE_IFC:
            col.label(text=f"{obj.get(cv.IFC_CLASS, '')} {obj.get(cv.IFC_GLOBAL_ID, '')}")
            col.label(text=f"System: {obj.get(cv.IFC_SYSTEM, '') or '-'}")


class MPAR_PT_rig(_MparPanel, bpy.types.Panel):
    bl_label = "Rig and Observers"

    def draw(self, context):
        p = context.scene.mpar
        col = self.layout.column(align=True)
        col.operator("mpar.add_rig", icon="LIGHT_SPOT")
        col.prop(p, "show_projector")
        col.operator("mpar.add_observer", icon="USER")
        col.separator()
        row = col.row(align=True)
        row.prop(p, "sim_samples")
        row.prop(p, "sim_frames")
        col.prop(p, "projector_image_path", text="Frame")
        col.operator("mpar.simulate_rig", icon="RENDER_STILL")
        col.prop(p, "preview_percent")
        col.operator("mpar.preview_observer", icon="HIDE_OFF")


class MPAR_PT_output(_MparPanel, bpy.types.Panel):
    bl_label = "Output"

    def draw(self, context):
        p = context.scene.mpar
        col = self.layout.column(align=True)
        col.prop(p, "output_dir", text="")
        row = col.row(align=True)
        row.prop(p, "sheet_page", text="")
        row.prop(p, "sheet_dpi")
        row.prop(p, "sheet_pdf")
        col.operator("mpar.print_tag_sheet", icon="FILE_IMAGE")
        col.separator()
        col.prop(p, "scene_path", text="")
        col.operator("mpar.export_scene", icon="EXPORT")


CLASSES = (MPAR_PT_wall, MPAR_PT_ifc, MPAR_PT_rig, MPAR_PT_output)
