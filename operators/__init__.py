"""MPAR's Blender layer: operators, the scene property group, sidebar panels.

``register`` adds every class in :data:`CLASSES` and the ``Scene.mpar`` pointer; ``unregister``
removes exactly those (no handlers are used).  The modules the worker needs without the UI
(:mod:`.blend_scene`, :mod:`.rig_sim`, :mod:`.adapters`) import only ``bpy``.
"""

import bpy

from . import ops, panels, props

CLASSES = (*props.CLASSES, *ops.CLASSES, *panels.CLASSES)

_register_classes, _unregister_classes = bpy.utils.register_classes_factory(CLASSES)
_registered = False


def register():
    global _registered
    if _registered:
        return
    _register_classes()
    props.register_props()
    _registered = True


def unregister():
    global _registered
    if not _registered:
        return
    props.unregister_props()
    _unregister_classes()
    _registered = False
