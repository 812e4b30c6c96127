"""The bpy-free core, imported the same way whether this package is the installed extension's
``operators`` subpackage (core at ``..mpar_addon``) or the repository's top-level ``operators``
(core at top-level ``mpar_addon``, as the worker and the tests import it).

The always-needed core modules are attributes here.  The heavier ones (the IFC modules, the
session, the scene file, the simulator) are imported on first use by their accessor below, so
registering the extension stays cheap; a missing one is one ``MparError`` line naming it.
"""

try:
    from .. import mpar_addon as _package  # the installed extension: the core beside this package
except ImportError:  # the repository's top-level package: the relative import goes beyond it
    _package = None

if _package is not None:
    from ..mpar_addon import errors, fileio, geometry, overlay, rig, tag_sheet, tags, wall
    from ..mpar_addon.sim import blender_optics
else:
    from mpar_addon import errors, fileio, geometry, overlay, rig, tag_sheet, tags, wall
    from mpar_addon.sim import blender_optics

#: Which copy of the core this package uses (``mpar_addon`` from the repository, else the
#: extension's ``<extension>.mpar_addon``).
IN_EXTENSION = _package is not None

MparError = errors.MparError
ConfigError = errors.ConfigError
GeometryError = errors.GeometryError
IfcError = errors.IfcError

__all__ = [
    "errors",
    "fileio",
    "geometry",
    "overlay",
    "rig",
    "tags",
    "wall",
    "tag_sheet",
    "blender_optics",
    "MparError",
    "ConfigError",
    "GeometryError",
    "IfcError",
    "bim_model",
    "bim_wall_face",
    "bim_wall_scene",
    "bim_surfaces",
    "bim_silhouettes",
    "bim_provenance",
    "bim_writeback",
    "evaluate",
    "bim_projector_view",
    "scene",
    "session",
    "sim_rig",
]


def _unavailable(what: str, module: str, e: ImportError) -> MparError:
    return MparError(f"{what} is not available (mpar_addon.{module}: {e})")


def bim_model():
    """``mpar_addon.bim.model``: IFC files, their elements and meshes (ifcopenshell)."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import model
        else:
            from mpar_addon.bim import model
    except ImportError as e:
        raise _unavailable("the IFC core", "bim.model", e) from None
    return model


def bim_wall_face():
    """``mpar_addon.bim.wall_face``: the room-side face of an ``IfcWall`` as a wall frame."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import wall_face
        else:
            from mpar_addon.bim import wall_face
    except ImportError as e:
        raise _unavailable("the IFC core", "bim.wall_face", e) from None
    return wall_face


def bim_surfaces():
    """``mpar_addon.bim.surfaces``: projection surfaces from IFC walls, slabs and columns."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import surfaces
        else:
            from mpar_addon.bim import surfaces
    except ImportError as e:
        raise _unavailable("the IFC core", "bim.surfaces", e) from None
    return surfaces


def bim_wall_scene():
    """``mpar_addon.bim.wall_scene``: element meshes in the wall frame."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import wall_scene
        else:
            from mpar_addon.bim import wall_scene
    except ImportError as e:
        raise _unavailable("the silhouette core", "bim.wall_scene", e) from None
    return wall_scene


def bim_silhouettes():
    """``mpar_addon.bim.silhouettes``: per-element outlines on the wall."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import silhouettes
        else:
            from mpar_addon.bim import silhouettes
    except ImportError as e:
        raise _unavailable("the silhouette core", "bim.silhouettes", e) from None
    return silhouettes


def bim_projector_view():
    """``mpar_addon.bim.projector_view``: the projector's frustum and picture on the wall."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import projector_view
        else:
            from mpar_addon.bim import projector_view
    except ImportError as e:
        raise _unavailable("the projector view core", "bim.projector_view", e) from None
    return projector_view


def evaluate():
    """``mpar_addon.evaluate``: registration error on the wall against ground truth."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon import evaluate as evaluate_mod
        else:
            from mpar_addon import evaluate as evaluate_mod
    except ImportError as e:
        raise _unavailable("the evaluation core", "evaluate", e) from None
    return evaluate_mod


def bim_writeback():
    """``mpar_addon.bim.writeback``: detected elements recorded into the IFC model."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import writeback
        else:
            from mpar_addon.bim import writeback
    except ImportError as e:
        raise _unavailable("the IFC write-back", "bim.writeback", e) from None
    return writeback


def bim_provenance():
    """``mpar_addon.bim.provenance``: digests of what derived content came from."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.bim import provenance
        else:
            from mpar_addon.bim import provenance
    except ImportError as e:
        raise _unavailable("the provenance core", "bim.provenance", e) from None
    return provenance


def scene():
    """``mpar_addon.scene``: the projection scene file (imports the session)."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon import scene as scene_mod
        else:
            from mpar_addon import scene as scene_mod
    except ImportError as e:
        raise _unavailable("the scene file module", "scene", e) from None
    return scene_mod


def session():
    """``mpar_addon.session``: the projection loop."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon import session as session_mod
        else:
            from mpar_addon import session as session_mod
    except ImportError as e:
        raise _unavailable("the projection session", "session", e) from None
    return session_mod


def sim_rig():
    """``mpar_addon.sim.rig``: the simulated rig (poses, the picture on the wall, ground truth)."""
    try:
        if IN_EXTENSION:
            from ..mpar_addon.sim import rig as sim_rig_mod
        else:
            from mpar_addon.sim import rig as sim_rig_mod
    except ImportError as e:
        raise _unavailable("the rig simulator", "sim.rig", e) from None
    return sim_rig_mod
