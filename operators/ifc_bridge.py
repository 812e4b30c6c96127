"""Between Blender and the IFC core: the open IFC file (Bonsai's when Bonsai has one), element
meshes in and out of Blender, silhouettes of the element objects on the wall.

Bonsai (IfcOpenShell's authoring extension) is used through its ``bonsai.tool.Ifc`` interface
only: ``get()`` (the project's in-memory ``ifcopenshell.file``, unsaved edits included),
``get_path()``, ``get_object(entity)`` / ``get_entity(obj)`` (its Blender objects and their
entities) and ``link(entity, obj)``.  With a project open and no other file asked for, MPAR
reads that file, never the disk; elements Bonsai already shows get MPAR's properties on Bonsai's
own objects (no second mesh; ``mpar_bonsai`` marks them, so a new import only takes the
properties off again), the others get MPAR meshes.

Element objects carry ``ifc_global_id``, ``ifc_class``, ``ifc_system`` (:mod:`.conventions`);
their meshes are in world metres.  Silhouettes are computed by ``mpar_addon.bim.silhouettes`` from
the objects' *current* meshes (a user may have moved one), in wall millimetres.
"""

from __future__ import annotations

import json
import sys

import numpy as np

from . import _core as core
from . import adapters
from . import blender_tools as tools
from . import conventions as cv

#: The name an unsaved Bonsai project is listed under (it has no path yet).
BONSAI_UNSAVED = "<Bonsai project>"


def bonsai_tool():
    """Bonsai's ``bonsai.tool`` module when Bonsai is loaded with a project open, else None."""
    mod = sys.modules.get("bonsai.tool")
    if mod is None:
        return None
    try:
        return mod if mod.Ifc.get() is not None else None
    except Exception:  # Bonsai present but not in a state to hand out its file
        return None


def bonsai_operator():
    """Bonsai's ``tool.Ifc.Operator`` -- the base of its operators that edit IFC data: its
    ``execute`` runs the operator's ``_execute`` inside a transaction of Bonsai's IFC undo
    history -- when Bonsai has a project open and offers it, else None."""
    tool = bonsai_tool()
    return getattr(tool.Ifc, "Operator", None) if tool is not None else None


def bonsai_ifc_path() -> str | None:
    """The path of the IFC project Bonsai has open (:data:`BONSAI_UNSAVED` before its first
    save), or None (Bonsai not loaded / nothing open)."""
    tool = bonsai_tool()
    if tool is None:
        return None
    try:
        return tool.Ifc.get_path() or BONSAI_UNSAVED
    except Exception:
        return BONSAI_UNSAVED


def _same_file(a: str, b: str) -> bool:
    import os

    try:
        return os.path.samefile(a, b)
    except OSError:
        return os.path.abspath(a) == os.path.abspath(b)


def bonsai_file_for(path: str):
    """Bonsai's in-memory file when ``path`` is empty or the file of Bonsai's open project,
    else None (read ``path`` from the disk)."""
    bonsai_path = bonsai_ifc_path()
    if bonsai_path is None:
        return None
    if not path or path == bonsai_path or (bonsai_path != BONSAI_UNSAVED and _same_file(path, bonsai_path)):
        return bonsai_tool().Ifc.get()
    return None


def open_file(path: str):
    """The ``ifcopenshell.file`` of ``path``: Bonsai's in-memory one when it is Bonsai's project."""
    f = bonsai_file_for(path)
    return f if f is not None else core.bim_model().open_ifc(path)


def load_model(path: str, classes=None, systems=None, file=None, progress=None):
    """The ``mpar_addon.bim.model.IfcModel`` of ``path``, or of the open ``file`` (Bonsai's):
    ``classes`` (None: the core's defaults) and ``systems`` (None: every system) as in
    ``mpar_addon.bim.model.load_model``; ``progress(done, total)`` as the elements are meshed.

    Raises ``IfcError`` (missing, empty, truncated or unreadable file, an unknown class or
    system) before anything changes.  The geometry runs in this process: a worker process would
    re-run the ``__main__`` that imported bpy (a script, or Blender itself), where bpy cannot start.
    """
    return core.bim_model().load_model(path, classes, systems, processes=1, progress=progress, file=file)


def list_contents(props, f, path: str) -> None:
    """Fill ``props.ifc_classes`` / ``ifc_systems`` (``scene.mpar``) with what the open file
    ``f`` holds, with counts.  For the file already listed, the choices are kept; for another,
    the core's default classes are ticked and no system (no system ticked: every system)."""
    contents = core.bim_model().file_contents(f)
    same = props.ifc_contents_path == path
    kept = {c.name: c.use for c in props.ifc_classes} if same else {}
    kept_sys = {c.name: c.use for c in props.ifc_systems} if same else {}
    props.ifc_classes.clear()
    for cls, count, default in contents.classes:
        item = props.ifc_classes.add()
        item.name, item.label, item.count = cls, cls, count
        item.use = kept.get(cls, default and not same)
    props.ifc_systems.clear()
    for gid, label, count in contents.systems:
        item = props.ifc_systems.add()
        item.name, item.label, item.count = gid, label, count
        item.use = kept_sys.get(gid, False)
    props.ifc_contents_path = path


def chosen_classes(props, path: str) -> list[str] | None:
    """The classes ticked in the list of ``path`` (``None``: that file is not listed).  A listed
    file with no class ticked is a ``ConfigError``."""
    if props.ifc_contents_path != path or not len(props.ifc_classes):
        return None
    classes = [c.name for c in props.ifc_classes if c.use]
    if not classes:
        raise core.ConfigError("no IFC class is ticked to import (IFC Model panel, Classes)")
    return classes


def chosen_systems(props, path: str) -> list[str] | None:
    """The GlobalIds of the systems ticked in the list of ``path`` (``None``: every system)."""
    if props.ifc_contents_path != path:
        return None
    return [c.name for c in props.ifc_systems if c.use] or None


_WALLS: dict = {}  # (path, mtime, size) -> enum items; Blender needs the strings kept alive


def wall_items(path: str) -> list[tuple[str, str, str]]:
    """Enum items ``(GlobalId, name, description)`` of the file's ``IfcWall`` elements, by name,
    after a first ``("NONE", ...)`` item; ``[]``-like (only NONE) for a file that cannot be read."""
    import os

    none = ("NONE", "Choose a wall", "The wall whose room-side face becomes the projection wall")
    f = bonsai_file_for(path) if path else None
    if f is not None:  # Bonsai's model in memory: it changes without the disk knowing
        key = ("bonsai", id(f), tuple(w.id() for w in f.by_type("IfcWall")))
    else:
        try:
            st = os.stat(path)
            key = (path, st.st_mtime_ns, st.st_size)
        except OSError:
            return [none]
    if key not in _WALLS:
        try:
            f = f if f is not None else core.bim_model().open_ifc(path)
        except core.MparError:
            return [none]
        walls = sorted(f.by_type("IfcWall"), key=lambda w: ((w.Name or "").lower(), w.GlobalId))
        names = [w.Name or "(unnamed)" for w in walls]
        items = [none]
        for w, name in zip(walls, names, strict=True):
            label = f"{name} [{w.GlobalId[:8]}]" if names.count(name) > 1 else name
            items.append((w.GlobalId, label, f"{w.is_a()} {w.GlobalId}"))
        _WALLS.clear()
        _WALLS[key] = items
    return _WALLS[key]


def nothing_loaded(model) -> str:
    """Why ``model`` (an ``IfcModel`` without elements) gave nothing: one line for the report."""
    name = model.path.name
    classes = ", ".join(model.classes)
    present = sum(c["by_type"] - c["never"] for c in model.counts.values())
    if not present:
        return (
            f"{name} has no elements of the classes imported ({classes}): no building services in this model?"
        )
    if not model.skipped:
        return f"{name} has no elements of {classes} in the chosen systems"
    reasons = sorted({s.reason for s in model.skipped})
    return (
        f"{name}: none of its {len(model.skipped)} elements of {classes} has geometry ({'; '.join(reasons)})"
    )


_MPAR_KEYS = (cv.ROLE, cv.IFC_GLOBAL_ID, cv.IFC_CLASS, cv.IFC_SYSTEM, cv.IFC_FROM_BONSAI)


def _bonsai_object(tool, f, global_id: str):
    """Bonsai's mesh object of the element ``global_id`` of its file ``f``, or None."""
    try:
        obj = tool.Ifc.get_object(f.by_guid(global_id))
    except (RuntimeError, AttributeError, ReferenceError):
        return None
    if obj is None or getattr(obj, "type", None) != "MESH" or not len(obj.data.polygons):
        return None
    return obj


def add_element_objects(scene, elements, bonsai_file=None) -> list:
    """An object per element with MPAR's properties: Bonsai's own mesh object when
    ``bonsai_file`` is Bonsai's open file and it shows the element, else a new MPAR mesh."""
    tool = bonsai_tool() if bonsai_file is not None else None
    coll = None
    objs = []
    for el in elements:
        info = el.info
        props = {
            cv.ROLE: cv.ROLE_IFC,
            cv.IFC_GLOBAL_ID: info.global_id,
            cv.IFC_CLASS: info.ifc_class,
            cv.IFC_SYSTEM: info.system_label or "",
        }
        obj = _bonsai_object(tool, bonsai_file, info.global_id) if tool is not None else None
        if obj is not None:
            for k, v in props.items():
                obj[k] = v
            obj[cv.IFC_FROM_BONSAI] = True
            objs.append(obj)
            continue
        coll = coll or tools.ensure_collection(scene, cv.COLLECTION_IFC)
        objs.append(tools.make_mesh_object(coll, info.label, el.vertices_m, el.faces, props))
    return objs


def record_detection(scene, path: str, detection):
    """Write ``detection`` (``mpar_addon.bim.writeback.Detection``) into the model and add its
    element object; returns ``(GlobalId, object, where)``.

    With Bonsai's project (``path`` empty or its file): into Bonsai's in-memory file, so its
    save writes it, and the new object is linked to the entity (``tool.Ifc.link``) and left to
    Bonsai like its own; the operator calling this runs it as Bonsai's IFC operators run their
    edits (:func:`bonsai_operator`), so that Bonsai's undo sees it.  Else into the file at
    ``path`` on disk (atomic save).
    """
    wb = core.bim_writeback()
    f = bonsai_file_for(path)
    in_bonsai = f is not None
    if in_bonsai:
        element = wb.add_detected_pipe(f, detection)
        where = "Bonsai's project (saved with it)"
    else:
        gid = wb.record_detection(path, detection)
        f = core.bim_model().open_ifc(path)
        element = f.by_guid(gid)
        where = path
    mesh = _element_mesh(f, element)
    (obj,) = add_element_objects(scene, [mesh])
    if in_bonsai:
        bonsai_tool().Ifc.link(element, obj)
        obj[cv.IFC_FROM_BONSAI] = True
    return element.GlobalId, obj, where


def _element_mesh(f, element):
    """``ElementMesh`` (world metres) of one element of the open file ``f``."""
    import ifcopenshell.geom
    import ifcopenshell.util.unit as uu

    model = core.bim_model()
    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    try:
        shape = ifcopenshell.geom.create_shape(settings, element)
    except RuntimeError as e:
        raise core.IfcError(f"the recorded element {element.GlobalId} has no shape: {e}") from None
    v = np.asarray(shape.geometry.verts, dtype=np.float64).reshape(-1, 3)
    faces = np.asarray(shape.geometry.faces, dtype=np.int64).reshape(-1, 3)
    info = model.element_info(element, float(uu.calculate_unit_scale(f)))
    return model.ElementMesh(info, v, faces)


def remove_element_objects(scene) -> None:
    """Take the element objects out: MPAR's meshes deleted, Bonsai's objects left to Bonsai with
    MPAR's properties taken off."""
    objs = tools.objects_with_role(scene, cv.ROLE_IFC)
    for obj in objs:
        if obj.get(cv.IFC_FROM_BONSAI):
            for k in _MPAR_KEYS:
                if k in obj:
                    del obj[k]
    tools.remove_objects([o for o in objs if cv.ROLE in o])


def element_meshes(scene) -> list:
    """Every IFC element object as an ``mpar_addon.bim.model.ElementMesh`` (current mesh, world metres)."""
    ifc_model = core.bim_model()
    out = []
    for obj in tools.objects_with_role(scene, cv.ROLE_IFC):
        if obj.type != "MESH":
            continue
        me = obj.data
        me.calc_loop_triangles()
        n = len(me.vertices)
        co = np.empty(n * 3)
        me.vertices.foreach_get("co", co)
        m = tools.matrix(obj.matrix_world)
        verts = co.reshape(n, 3) @ m[:3, :3].T + m[:3, 3]
        tris = np.empty(len(me.loop_triangles) * 3, dtype=np.int64)
        me.loop_triangles.foreach_get("vertices", tris)
        system = obj.get(cv.IFC_SYSTEM, "")
        info = ifc_model.ElementInfo(
            global_id=str(obj.get(cv.IFC_GLOBAL_ID, obj.name)),
            ifc_class=str(obj.get(cv.IFC_CLASS, "")),
            name=obj.name,
            systems=(ifc_model.SystemRef("", system),) if system else (),
        )
        out.append(ifc_model.ElementMesh(info, verts, tris.reshape(-1, 3)))
    return out


def silhouettes(scene, wall_obj, eye_mm: np.ndarray | None, max_depth_mm: float):
    """``[(meta, [(N, 2) wall-mm outline, ...]), ...]`` of the element objects behind the wall
    object's face (inside its extent): orthographic when ``eye_mm`` is None, else as seen from
    the eye through the wall (paper equation 4)."""
    return silhouettes_stamped(scene, wall_obj, eye_mm, max_depth_mm)[0]


def silhouettes_stamped(scene, wall_obj, eye_mm: np.ndarray | None, max_depth_mm: float):
    """``(silhouettes(...), stamp)``: the outlines and the :func:`stamp` of their inputs."""
    meshes = element_meshes(scene)
    if not meshes:
        raise core.ConfigError("no IFC elements in the scene (import an IFC first)")
    wall = adapters.wall_frame(wall_obj)
    window = adapters.wall_window_mm(wall_obj, wall)
    ws = core.bim_wall_scene().WallScene.build(meshes, wall, window_mm=window)
    result = core.bim_silhouettes().silhouettes(ws, eye_mm=eye_mm, max_depth_mm=max_depth_mm)
    out = [
        (
            {"global_id": o.global_id, "ifc_class": o.info.ifc_class, "name": o.info.name or o.global_id},
            list(o.polygons_mm),
        )
        for o in result.outlines
    ]
    return out, stamp(meshes, wall, window, eye_mm, max_depth_mm)


def stamp(meshes, wall, window_mm, eye_mm, max_depth_mm: float) -> dict[str, str]:
    """The digests (``mpar_addon.bim.provenance``) of a silhouette computation's inputs."""
    prov = core.bim_provenance()
    out = {
        "model": prov.meshes_digest(meshes),
        "wall": prov.wall_digest(wall.origin_m, wall.x_axis, wall.normal, window_mm),
        "depth": f"{float(max_depth_mm):.3f}",
    }
    if eye_mm is not None:
        out["eye"] = prov.eye_digest(eye_mm)
    return out


def stale_silhouettes(scene, kinds=("orthographic", "observer")) -> list[tuple[object, list[str]]]:
    """``[(curve object, [what changed, ...]), ...]`` of the computed silhouette curves of
    ``kinds`` whose inputs differ from now: the element objects' meshes, the wall, the depth
    limit, their observer's eye (a deleted observer or wall counts as changed)."""
    curves = [
        o
        for o in adapters.overlay_curves(scene)
        if o.get(cv.OVERLAY_SOURCE) and o.get(cv.OVERLAY_KIND, "orthographic") in kinds
    ]
    if not curves:
        return []
    prov = core.bim_provenance()
    try:
        wall_obj = adapters.the_wall(scene)
    except core.ConfigError as e:
        return [(o, [str(e)]) for o in curves]
    wall = adapters.wall_frame(wall_obj)
    window = adapters.wall_window_mm(wall_obj, wall)
    base = stamp(element_meshes(scene), wall, window, None, scene.mpar.max_depth_mm)
    out = []
    for o in curves:
        try:
            stored = json.loads(o[cv.OVERLAY_SOURCE])
        except (TypeError, ValueError):
            out.append((o, ["its source record is unreadable"]))
            continue
        current = dict(base)
        name = o.get(cv.OVERLAY_OBSERVER)
        if "eye" in stored or name:
            obs = scene.objects.get(name or "")
            if obs is None or obs.get(cv.ROLE) != cv.ROLE_OBSERVER:
                out.append((o, [f"its observer {name!r} is gone"]))
                continue
            current["eye"] = prov.eye_digest(adapters.eye_mm(obs, wall))
        reasons = prov.stale_reasons(stored, current)
        if reasons:
            out.append((o, reasons))
    return out


def refuse_stale(scene, kinds=("orthographic",)) -> None:
    """``ConfigError`` naming what changed when computed silhouettes of ``kinds`` are stale."""
    stale = stale_silhouettes(scene, kinds)
    if stale:
        reasons = sorted({r for _, rs in stale for r in rs})
        raise core.ConfigError(
            f"{len(stale)} silhouette curve(s) are stale ({'; '.join(reasons)}): "
            "compute the silhouettes again, or delete them"
        )


def wall_face(path: str, global_id: str = ""):
    """``mpar_addon.bim.wall_face.WallFace`` of the file's ``IfcWall`` ``global_id`` (or its only wall)."""
    f = open_file(path)
    if not global_id:
        walls = f.by_type("IfcWall")
        if len(walls) != 1:
            raise core.IfcError(
                f"{path} has {len(walls)} IfcWall elements: select the wall's object (import the class "
                "IfcWall) or choose the wall by name"
            )
        global_id = walls[0].GlobalId
    return core.bim_wall_face().wall_face_from_file(f, global_id)
