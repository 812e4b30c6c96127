"""Projection surfaces from the BIM model: the face of an IFC wall, slab or column that faces the room.

An element's mesh (world metres) is expressed in the room frame (the main wall's 3D frame, mm:
:mod:`mpar_addon.surfaces`); its triangles are grouped by plane; the face is the plane group
turned most squarely to a point in the room (largest area x cosine), and its outline the convex
hull of that group (openings in it are not cut out).  An element without usable geometry (not in
the file, no placement or body, no face turned to the room) gives one line saying so and no
surface: nothing is drawn there.
"""

from __future__ import annotations

from collections.abc import Sequence

import cv2
import numpy as np

from ..errors import GeometryError, IfcError
from ..surfaces import Surface
from ..wall import WallFrame
from .extract import _geom_settings, default_kernel
from .model import ElementMesh

__all__ = [
    "SURFACE_CLASSES",
    "surface_from_mesh",
    "surfaces_from_ifc",
    "resolve_scene_surfaces",
    "room_point_mm",
]

#: IFC classes whose faces make projection surfaces (subtypes included: IfcWallStandardCase...).
SURFACE_CLASSES = ("IfcWall", "IfcSlab", "IfcColumn", "IfcCovering", "IfcPlate", "IfcBeam")
_PLANE_COS = 0.9995  # triangles within ~1.8 degrees ...
_PLANE_MM = 2.0  # ... and 2 mm of each other are one face


def room_point_mm(layout_centre_mm, distance_mm: float = 1500.0) -> np.ndarray:
    """``(3,)`` room mm: a point in the room, ``distance_mm`` in front of the tags' centre (where
    a rig and its audience stand), that faces are turned to."""
    c = np.asarray(layout_centre_mm, dtype=np.float64).reshape(2)
    return np.array([c[0], c[1], float(distance_mm)])


def surface_from_mesh(
    name: str,
    mesh: ElementMesh,
    room3d_from_world: np.ndarray,
    room_point: np.ndarray,
    min_area_mm2: float = 1e4,
) -> Surface:
    """The face of ``mesh`` turned to ``room_point`` (room mm) as a :class:`Surface` named ``name``.

    ``room3d_from_world``: 4x4, world metres -> room mm (``WallFrame.wall_from_world``).
    Raises ``GeometryError`` when no face of at least ``min_area_mm2`` faces the point.
    """
    m = np.asarray(room3d_from_world, dtype=np.float64)
    if m.shape != (4, 4):
        raise GeometryError(f"room3d_from_world must be 4x4, got {m.shape}")
    gid = mesh.info.global_id
    v = mesh.vertices_m @ m[:3, :3].T + m[:3, 3]
    tri = v[mesh.faces]
    cross = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    area = 0.5 * np.linalg.norm(cross, axis=1)
    keep = area > 1e-6
    if not keep.any():
        raise GeometryError(f"element {gid} has no faces")
    tri, cross, area = tri[keep], cross[keep], area[keep]
    normal = cross / (2.0 * area[:, None])
    offset = np.einsum("ij,ij->i", normal, tri[:, 0])
    group = np.full(len(tri), -1)
    planes = []  # (normal, offset) of each group, from its largest triangle
    for i in np.argsort(-area):
        for g, (n, d) in enumerate(planes):
            if normal[i] @ n > _PLANE_COS and abs(offset[i] - d) < _PLANE_MM:
                group[i] = g
                break
        else:
            group[i] = len(planes)
            planes.append((normal[i], offset[i]))
    best, best_score = -1, 0.0
    for g, (n, _) in enumerate(planes):
        sel = group == g
        a = float(area[sel].sum())
        centre = (tri[sel].mean(axis=1) * area[sel, None]).sum(axis=0) / a
        to_room = room_point - centre
        dist = np.linalg.norm(to_room)
        cos = float(n @ to_room) / dist if dist > 0 else 0.0
        if a >= min_area_mm2 and cos > 0.05 and a * cos > best_score:
            best, best_score = g, a * cos
    if best < 0:
        raise GeometryError(f"element {gid} has no face turned to the room")
    n = planes[best][0]
    pts = tri[group == best].reshape(-1, 3)
    x = np.cross((0.0, 1.0, 0.0), n)
    if np.linalg.norm(x) < 1e-6:  # a ceiling or floor: x along the room's x
        x = np.array([1.0, 0.0, 0.0]) - n * n[0]
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    local = pts @ np.column_stack([x, y])
    hull = cv2.convexHull(local.astype(np.float32)).reshape(-1, 2).astype(np.float64)
    if len(hull) < 3:
        raise GeometryError(f"element {gid}: its face has no area")
    lo = hull.min(axis=0)
    origin = x * lo[0] + y * lo[1] + n * float(np.mean(pts @ n))
    return Surface.from_frame(name, origin, x, n, hull - lo, gid)


def surfaces_from_ifc(
    f,
    wanted: Sequence[tuple[str, str]],
    wall: WallFrame,
    room_point: np.ndarray,
    kernel: str | None = None,
) -> tuple[list[Surface], list[str]]:
    """Surfaces for ``wanted`` = ``[(surface name, GlobalId), ...]`` elements of the open IFC
    file ``f``, in the room frame of ``wall`` (the main wall's frame).

    Returns ``(surfaces, notes)``: one line in ``notes`` per element that gave no surface (and
    why); nothing is drawn there.
    """
    import ifcopenshell.geom

    surfaces, notes = [], []
    room3d_from_world = wall.wall_from_world
    for name, gid in wanted:
        where = f"surface {name!r} (IFC element {gid})"
        try:
            element = f.by_guid(gid)
        except RuntimeError:
            notes.append(f"{where}: not in the file; nothing drawn there")
            continue
        if not any(element.is_a(c) for c in SURFACE_CLASSES):
            notes.append(f"{where}: an {element.is_a()} is not a wall, slab or column; nothing drawn there")
            continue
        if getattr(element, "Representation", None) is None:
            notes.append(f"{where}: has no body geometry; nothing drawn there")
            continue
        try:
            shape = ifcopenshell.geom.create_shape(
                _geom_settings(), element, geometry_library=kernel or default_kernel()
            )
            verts = np.frombuffer(shape.geometry.verts_buffer, dtype=np.float64).reshape(-1, 3)
            faces = np.frombuffer(shape.geometry.faces_buffer, dtype=np.int32).reshape(-1, 3)
        except Exception as e:  # ifcopenshell raises bare RuntimeErrors from its kernels
            notes.append(
                f"{where}: its geometry failed ({str(e).strip() or type(e).__name__}); nothing drawn there"
            )
            continue
        try:
            from .model import ElementInfo

            mesh = ElementMesh(ElementInfo(gid, element.is_a(), element.Name), verts, faces)
            surfaces.append(surface_from_mesh(name, mesh, room3d_from_world, room_point))
        except GeometryError as e:
            notes.append(f"{where}: {e}; nothing drawn there")
    return surfaces, notes


def resolve_scene_surfaces(scene, f=None, kernel: str | None = None) -> list[str]:
    """Fill in the geometry of the scene's surfaces that only name an IFC element (in place) from
    the scene's IFC model (or the open file ``f``).  Returns one line per surface left without
    geometry; those are dropped from ``scene.surfaces`` (nothing is drawn there)."""
    pending = [s for s in scene.surfaces if s.surface is None]
    if not pending:
        return []
    notes: list[str] = []
    if scene.wall is None:
        notes = [
            f"surface {s.name!r}: the scene has no wall frame to place IFC element {s.ifc_global_id} in; nothing drawn there"
            for s in pending
        ]
    else:
        if f is None:
            if not scene.ifc or not scene.ifc.get("path"):
                notes = [
                    f"surface {s.name!r}: the scene names no IFC model to read element {s.ifc_global_id} from; nothing drawn there"
                    for s in pending
                ]
            else:
                from .model import open_ifc

                try:
                    f = open_ifc(scene.ifc["path"])
                except IfcError as e:
                    notes = [f"surface {s.name!r}: {e}; nothing drawn there" for s in pending]
        if f is not None:
            found, notes = surfaces_from_ifc(
                f,
                [(s.name, s.ifc_global_id) for s in pending],
                scene.wall,
                room_point_mm(scene.layout.center_mm),
                kernel,
            )
            by_name = {s.name: s for s in found}
            for s in pending:
                s.surface = by_name.get(s.name)
    scene.surfaces = [s for s in scene.surfaces if s.surface is not None]
    return notes
