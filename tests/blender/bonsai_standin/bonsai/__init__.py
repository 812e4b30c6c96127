"""A stand-in for Bonsai (IfcOpenShell's Blender extension) in MPAR's bpy tests.

Bonsai ships as a Blender extension outside the package registries (PyPI's ``bonsai`` is an
unrelated library), so the tests put this small package on ``sys.path`` instead.  It offers only
what MPAR uses of Bonsai's ``bonsai.tool.Ifc`` interface — ``get()``, ``get_path()``,
``get_entity(obj)``, ``get_object(element)``, ``link(element, obj)``, ``run(command, **kw)``,
``Ifc.Operator`` — behaving as Bonsai's does: one in-memory ``ifcopenshell.file`` (the open
project, edits not saved yet included), Blender objects linked to entities by
``BIMObjectProperties.ifc_definition_id``, ``run`` = ``ifcopenshell.api.run`` on that file, and
Bonsai's IFC undo: ``Ifc.Operator.execute`` runs the operator's ``_execute`` inside a transaction
recorded in ``bonsai.bim.ifc.IfcStore``'s history, keyed in ``scene.BIMProperties
.last_transaction``, and the ``undo_post`` / ``redo_post`` handlers registered on Blender's
(:mod:`bonsai.bim.handler`) roll it back and forward when Blender's undo restores the scene.
:func:`load_project` plays Bonsai's project import (one mesh object per element with a body, in
object coordinates placed by its matrix), :func:`save_project` its save.  None of Bonsai's code
is in it.
"""

from __future__ import annotations

import bpy

from . import tool
from .bim import handler

__all__ = ["tool", "load_project", "save_project", "close_project", "register", "unregister"]


class BIMObjectProperties(bpy.types.PropertyGroup):
    ifc_definition_id: bpy.props.IntProperty(name="IFC Definition ID", default=0)


class BIMProperties(bpy.types.PropertyGroup):
    # scene data, so Blender's undo restores it: the key of Bonsai's last IFC transaction
    last_transaction: bpy.props.StringProperty(name="Last Transaction")
    is_dirty: bpy.props.BoolProperty(name="Is Dirty", default=False)


def register() -> None:
    bpy.utils.register_class(BIMObjectProperties)
    bpy.utils.register_class(BIMProperties)
    bpy.types.Object.BIMObjectProperties = bpy.props.PointerProperty(type=BIMObjectProperties)
    bpy.types.Scene.BIMProperties = bpy.props.PointerProperty(type=BIMProperties)
    bpy.app.handlers.undo_post.append(handler.undo_post)
    bpy.app.handlers.redo_post.append(handler.redo_post)


def unregister() -> None:
    close_project()
    bpy.app.handlers.undo_post.remove(handler.undo_post)
    bpy.app.handlers.redo_post.remove(handler.redo_post)
    del bpy.types.Scene.BIMProperties
    del bpy.types.Object.BIMObjectProperties
    bpy.utils.unregister_class(BIMProperties)
    bpy.utils.unregister_class(BIMObjectProperties)


def save_project(path: str | None = None) -> None:
    """Bonsai's save: the project's file as it is in memory, to its path (or ``path``)."""
    tool.IfcStore.file.write(path or tool.IfcStore.path)
    bpy.context.scene.BIMProperties.is_dirty = False


def load_project(path: str, classes=("IfcElement",)) -> list:
    """Open ``path`` as the project and make a linked mesh object per element of ``classes``
    (openings left out) that has a body; returns the objects."""
    import ifcopenshell
    import ifcopenshell.geom
    import numpy as np

    f = ifcopenshell.open(path)
    tool.IfcStore.purge()
    tool.IfcStore.file, tool.IfcStore.path = f, path
    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    coll = bpy.data.collections.new("IfcProject/stand-in")
    bpy.context.scene.collection.children.link(coll)
    objs = []
    elements = [e for c in classes for e in f.by_type(c) if not e.is_a("IfcOpeningElement")]
    for e in elements:
        if e.Representation is None:
            continue
        try:
            shape = ifcopenshell.geom.create_shape(settings, e)
        except RuntimeError:
            continue
        v = np.asarray(shape.geometry.verts, float).reshape(-1, 3)
        faces = np.asarray(shape.geometry.faces, int).reshape(-1, 3)
        if not len(faces):
            continue
        centre = v.mean(axis=0)  # object coordinates around the element, placed by the matrix
        mesh = bpy.data.meshes.new(f"{e.is_a()}/{e.Name or e.GlobalId}")
        mesh.from_pydata((v - centre).tolist(), [], faces.tolist())
        obj = bpy.data.objects.new(mesh.name, mesh)
        obj.location = centre.tolist()
        coll.objects.link(obj)
        tool.Ifc.link(e, obj)
        objs.append(obj)
    return objs


def close_project() -> None:
    for obj in list(tool.IfcStore.id_map.values()):
        try:
            bpy.data.objects.remove(obj, do_unlink=True)
        except ReferenceError:
            pass
    for c in [c for c in bpy.data.collections if c.name.startswith("IfcProject/")]:
        bpy.data.collections.remove(c)
    tool.IfcStore.purge()
