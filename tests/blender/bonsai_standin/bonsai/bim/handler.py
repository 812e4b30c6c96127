"""The stand-in's ``bonsai.bim.handler``: Blender's ``undo_post`` / ``redo_post`` drive Bonsai's
IFC history.  As Bonsai's: Blender's undo restores the scene, and with it
``scene.BIMProperties.last_transaction``; when that differs from the store's, the store is rolled
back (or forward) to that step, then the entity-object maps are rebuilt from the objects."""

from __future__ import annotations

import bpy
from bpy.app.handlers import persistent

from .ifc import IfcStore


def rebuild_element_maps() -> None:
    IfcStore.id_map, IfcStore.guid_map = {}, {}
    f = IfcStore.file
    if f is None:
        return
    for obj in bpy.data.objects:
        props = getattr(obj, "BIMObjectProperties", None)
        if props is None or not props.ifc_definition_id:
            continue
        try:
            element = f.by_id(props.ifc_definition_id)
        except RuntimeError:
            continue
        IfcStore.id_map[element.id()] = obj
        if getattr(element, "GlobalId", None):
            IfcStore.guid_map[element.GlobalId] = obj


@persistent
def undo_post(scene, *_args) -> None:
    props = bpy.context.scene.BIMProperties
    if IfcStore.last_transaction != props.last_transaction:
        IfcStore.last_transaction = props.last_transaction
        IfcStore.undo(until_key=props.last_transaction)
    rebuild_element_maps()


@persistent
def redo_post(scene, *_args) -> None:
    props = bpy.context.scene.BIMProperties
    if IfcStore.last_transaction != props.last_transaction:
        IfcStore.last_transaction = props.last_transaction
        IfcStore.redo(until_key=props.last_transaction)
    rebuild_element_maps()
