"""MPAR Blender extension entry point: registers the Blender layer in ``operators/``, nothing else.

Importing this package where ``bpy`` is absent (the core's tests, a plain interpreter) must not
fail, so the Blender layer is imported only inside :func:`register`.
"""


def register():
    from . import operators

    operators.register()


def unregister():
    from . import operators

    operators.unregister()
