"""How MPAR marks things in a Blender scene (bpy-free constants; docs/BLENDER.md explains them).

Every MPAR object carries the ID custom property ``mpar_role``; the other keys depend on the role.
They are plain ID properties, not RNA properties of the extension, so a ``.blend`` stays readable
by the worker (``python run_projection.py scene.blend``) without the extension being registered.

Units: Blender metres, Z up.  The wall object's local frame *is* the wall frame scaled by 1000:
local X = wall x (right), local Y = wall y (up), local +Z = face normal into the room, origin =
wall mm (0, 0).  Tags and observers are children of the wall; their positions are read from world
matrices, so parenting is a convenience, not a requirement.
"""

ROLE = "mpar_role"
ROLE_WALL = "wall"
ROLE_TAG = "tag"
ROLE_RIG = "rig"  # the projector; its camera is a child with ROLE_RIG_CAMERA
ROLE_RIG_CAMERA = "rig_camera"
ROLE_OBSERVER = "observer"
ROLE_IFC = "ifc_element"
ROLE_OVERLAY = "overlay"  # silhouette curves on the wall plane

TAG_ID = "mpar_tag_id"
TAG_FAMILY = "mpar_tag_family"
TAG_SIZE_MM = "mpar_tag_size_mm"  # black square edge

# the rig object: intrinsics and offset as JSON strings (what mpar_addon.rig.RigModel.to_dict gives)
RIG_MODEL_JSON = "mpar_rig_model"
RIG_FRAME_IMAGE = "mpar_projector_image"  # name of the bpy.data image the spot light projects

IFC_GLOBAL_ID = "ifc_global_id"
IFC_CLASS = "ifc_class"
IFC_SYSTEM = "ifc_system"
IFC_DEPTH_MM = "ifc_depth_mm"
IFC_FROM_BONSAI = "mpar_bonsai"  # True on Bonsai's own objects MPAR uses (never deleted by MPAR)

OVERLAY_COLOR = "mpar_color"  # "#rrggbb"
OVERLAY_WIDTH_MM = "mpar_width_mm"
OVERLAY_KIND = "mpar_kind"  # "orthographic" | "observer"
OVERLAY_EYE_MM = "mpar_eye_mm"  # JSON [x, y, z] for observer silhouettes
OVERLAY_OBSERVER = "mpar_observer"  # the observer object's name, for observer silhouettes
#: JSON {"model", "wall", "depth"[, "eye"]: digest} of what computed silhouettes came from
#: (mpar_addon.bim.provenance); curves without it are the user's own and never stale
OVERLAY_SOURCE = "mpar_source"

COLLECTION_IFC = "MPAR IFC"
COLLECTION_OVERLAY = "MPAR Overlay"
COLLECTION_TAGS = "MPAR Tags"
COLLECTION_RIG = "MPAR Rig"

EYE_HEIGHT_M = 1.6
#: offset of a tag's printed plane in front of the wall face, so renders never z-fight
TAG_LIFT_M = 0.0002

#: the scene's projection surfaces besides the wall: JSON ``[{"name", "ifc_global_id"}, ...]``
SURFACES = "mpar_surfaces"
