"""MPAR's Blender layer: operators, the scene property group, sidebar panels.

``register`` adds every class in :data:`CLASSES`, the ``Scene.mpar`` pointer and the viewport's
draw and depsgraph handlers (:mod:`.viewport`); ``unregister`` removes exactly those.  The modules the worker needs without the UI
(:mod:`.blend_scene`, :mod:`.rig_sim`, :mod:`.adapters`) import only ``bpy``.
"""

import bpy

from . import ops, panels, props, surface_ops, viewport

CLASSES = (*props.CLASSES, *ops.CLASSES, *surface_ops.CLASSES, *panels.CLASSES)

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)
_registered = False


def register():
    global _registered
    if _registered:
        return
    _register_classes()
    props.register_props()
    viewport.register()
    _registered = True


def unregister():
    global _registered
    if not _registered:
        return
    viewport.unregister()
    props.unregister_props()
    _unregister_classes()
    _registered = False
