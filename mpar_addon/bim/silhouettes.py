"""Silhouettes of BIM elements on the wall: orthographic and through the observer's eye (eq. 4).

Frames (see :mod:`mpar_addon.geometry` and :mod:`mpar_addon.wall`): the wall's 3D frame is in
millimetres, x right along the face, y up, z the face normal *into the room*; hidden things have
z < 0 and ``depth_mm = -z``.  The observer's eye ``eye_mm = (ex, ey, ez)`` is in the same frame
and stands in the room (ez > 0).

Observer-independent (paper §3.2)
    Each element is projected along the wall normal: ``(x, y, z) -> (x, y)``.

Observer-dependent (paper §3.3, equation 4)
    Central projection through the eye onto the wall plane z = 0::

        s [u, v, 1]^T = [[ez, 0, -ex, 0], [0, ez, -ey, 0], [0, 0, -1, ez]] @ [x, y, z, 1]^T

    i.e. ``u = (ez x - ex z) / (ez - z)``, the point where the ray from the eye through
    ``(x, y, z)`` meets the wall.  The paper writes the same map in its own frame: wall plane
    ``Z_w = 0``, objects at ``Z_w > 0`` (behind the wall, away from the observer), observer at
    ``(c_x, c_y, -d)``::

        s [u, v, 1]^T = [[d, 0, c_x, 0], [0, d, c_y, 0], [0, 0, 1, 0]]
                        @ [[1, 0, 0, -c_x], [0, 1, 0, -c_y], [0, 0, 1, d], [0, 0, 0, 1]]
                        @ [X_w, Y_w, Z_w, 1]^T

    The mapping is ``X_w = x, Y_w = y, Z_w = -z`` (depth), ``c_x = ex, c_y = ey, d = ez``: our
    matrix is ``paper_equation4(ex, ey, ez) @ diag(1, 1, -1, 1)`` (tested).  For any wall
    orientation the world points first go through ``WallFrame.wall_from_world``; the result is
    the same as intersecting the world-space ray with the wall plane (tested too).

Edge cases (never NaN): an eye on or behind the wall plane (ez <= 0) raises ``GeometryError``;
points at or behind the eye's depth (z >= ez - near_mm) are clipped away (triangles and
segments are cut at that plane, never projected through infinity); elements entirely in front
of the face (z > 0 everywhere) are excluded with the reason ``"in front of the wall face"``
unless asked for.

Two projectors, as in the paper: a static projector of known pose gives ``projector_from_wall``
directly (:func:`static_projector_from_wall`); a mobile one gets it from the loop's homography
chain (:func:`mobile_projector_from_wall`).  Either way ``projector_from_wall @ M_eye`` is one
3x4 matrix from wall 3D mm to projector pixels (:func:`projector_from_wall3d`).

Outlines come in two forms:

* :func:`silhouettes` gives per-element outline polygons in wall mm.  A closed convex element
  (a straight pipe, duct or conduit) is exact: the convex hull of its projected vertices.  Any
  other is rasterised (union of its projected triangles at ``resolution_mm``, front faces only
  when the mesh is closed) and traced back with ``cv2.findContours``: exact to half a raster
  cell (1 mm at the default 2 mm), well below a projector pixel at 1.5-2.5 m.
* :class:`OutlineRenderer` is the live path: it finds the contour-generator edges (edges
  between a face turned towards the eye and one turned away, plus open boundaries) of all
  meshes for the current eye and draws them straight into projector pixels, for the 60
  updates/s target on a moving eye.
"""

from __future__ import annotations

import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import GeometryError
from ..geometry import chain, normalize_homography
from ..rig import Intrinsics, plane_homography
from ..wall import WallFrame
from .model import ElementInfo, ElementMesh, IfcModel, WallFace

__all__ = [
    "observer_matrix",
    "orthographic_matrix",
    "paper_equation4",
    "PAPER_FROM_WALL3D",
    "check_eye",
    "central_project",
    "central_project_world",
    "static_projector_from_wall",
    "mobile_projector_from_wall",
    "projector_from_wall3d",
    "WallScene",
    "ElementOutline",
    "SilhouetteSet",
    "silhouettes",
    "outline_distance_mm",
    "OutlineRenderer",
]

_SHIFT = 4
_ONE = 1 << _SHIFT
_GUARD_PX = 1.0e5  # beyond this, pixel coordinates are clipped before drawing
_MAX_CELLS = 2048  # raster cells along an element's longer side, at most (see silhouettes())
#: The paper's world frame from ours: X_w = x, Y_w = y, Z_w = -z (depth behind the face).
PAPER_FROM_WALL3D = np.diag([1.0, 1.0, -1.0, 1.0])


# ---------------------------------------------------------------------------------------------
# Projection matrices


def check_eye(eye_mm) -> np.ndarray:
    """``eye_mm`` as a finite ``(3,)`` float64 in front of the wall (z > 0), else ``GeometryError``."""
    e = np.asarray(eye_mm, dtype=np.float64).reshape(-1)
    if e.shape != (3,):
        raise GeometryError(f"eye_mm must be a 3-vector (x, y, z) in wall mm, got shape {np.shape(eye_mm)}")
    if not np.all(np.isfinite(e)):
        raise GeometryError("eye_mm contains NaN or infinite values")
    if e[2] <= 0:
        raise GeometryError(
            f"eye at z = {e[2]:.1f} mm is on or behind the wall plane; the observer must stand in "
            "front of the wall (z > 0 in the wall frame)"
        )
    return e


def observer_matrix(eye_mm) -> np.ndarray:
    """``(3, 4)``: homogeneous wall 3D mm -> wall 2D mm through the eye (equation 4, our frame)."""
    ex, ey, ez = check_eye(eye_mm)
    return np.array([[ez, 0.0, -ex, 0.0], [0.0, ez, -ey, 0.0], [0.0, 0.0, -1.0, ez]])


def orthographic_matrix() -> np.ndarray:
    """``(3, 4)``: homogeneous wall 3D mm -> wall 2D mm along the normal (drop z)."""
    return np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0], [0.0, 0.0, 0.0, 1.0]])


def paper_equation4(c_x: float, c_y: float, d: float) -> np.ndarray:
    """Equation 4 exactly as printed: ``projective @ world_to_observer``, a ``(3, 4)`` matrix.

    The paper's frame: wall plane ``Z_w = 0``, objects at ``Z_w > 0``, observer at
    ``(c_x, c_y, -d)``.  Use ``paper_equation4(...) @ PAPER_FROM_WALL3D`` on our wall 3D points.
    """
    projective = np.array([[d, 0.0, c_x, 0.0], [0.0, d, c_y, 0.0], [0.0, 0.0, 1.0, 0.0]])
    world_to_observer = np.array(
        [[1.0, 0.0, 0.0, -c_x], [0.0, 1.0, 0.0, -c_y], [0.0, 0.0, 1.0, d], [0.0, 0.0, 0.0, 1.0]]
    )
    return projective @ world_to_observer


def _as_points3(points, name: str) -> np.ndarray:
    p = np.asarray(points, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 3:
        raise GeometryError(f"{name} must have shape (N, 3), got {p.shape}")
    if not np.all(np.isfinite(p)):
        raise GeometryError(f"{name} contains NaN or infinite values")
    return p


def central_project(points_mm, eye_mm, near_mm: float = 1.0) -> tuple[np.ndarray, np.ndarray]:
    """Project wall 3D points ``(N, 3)`` mm through the eye onto the wall: ``((N, 2) mm, valid (N,))``.

    A point is valid when it lies farther from the eye than ``near_mm`` along the normal
    (``z < ez - near_mm``); invalid rows are returned as 0 (never NaN) and must be ignored.
    """
    p = _as_points3(points_mm, "points_mm")
    ex, ey, ez = check_eye(eye_mm)
    s = ez - p[:, 2]
    valid = s > near_mm
    safe = np.where(valid, s, 1.0)
    u = np.where(valid, (ez * p[:, 0] - ex * p[:, 2]) / safe, 0.0)
    v = np.where(valid, (ez * p[:, 1] - ey * p[:, 2]) / safe, 0.0)
    return np.stack([u, v], axis=1), valid


def central_project_world(points_world_m, eye_world_m, wall: WallFrame) -> tuple[np.ndarray, np.ndarray]:
    """The general form for any wall orientation: intersect world rays with the wall plane.

    ``points_world_m`` ``(N, 3)`` and ``eye_world_m`` ``(3,)`` in world metres.  Returns the hits
    in wall 2D mm ``(N, 2)`` and ``valid`` ``(N,)`` (the point lies beyond the eye's depth plane,
    so the ray from the eye through it reaches the wall after leaving the eye); invalid rows are 0.
    Independent of :func:`central_project`: it never goes through the wall frame's z.
    """
    p = _as_points3(points_world_m, "points_world_m")
    e = np.asarray(eye_world_m, dtype=np.float64).reshape(3)
    n = wall.normal
    eye_height = float((e - wall.origin_m) @ n)
    if not math.isfinite(eye_height) or eye_height <= 0:
        raise GeometryError("eye is on or behind the wall plane (its height above the face must be > 0)")
    d = p - e
    denom = d @ n  # < 0 when the point is farther from the room than the eye
    valid = denom < -1e-12
    t = np.where(valid, -eye_height / np.where(valid, denom, -1.0), 0.0)
    hit = e + t[:, None] * d
    rel = hit - wall.origin_m
    out = np.stack([rel @ wall.x_axis, rel @ wall.y_axis], axis=1) * 1000.0
    out[~valid] = 0.0
    return out, valid


def static_projector_from_wall(projector: Intrinsics, projector_from_wall3d: np.ndarray) -> np.ndarray:
    """Static projector of known pose (paper §3.3): ``projector_from_wall`` 3x3 from K and [R|t].

    ``projector_from_wall3d``: 4x4 rigid, wall 3D mm -> projector 3D mm (OpenCV device frame).
    """
    return plane_homography(projector, projector_from_wall3d)


def mobile_projector_from_wall(projector_from_camera: np.ndarray, camera_from_wall: np.ndarray) -> np.ndarray:
    """Mobile projector: ``projector_from_wall`` through the loop's chain (equation 2)."""
    _, m = chain([("projector_from_camera", projector_from_camera), ("camera_from_wall", camera_from_wall)])
    return m


def projector_from_wall3d(projector_from_wall: np.ndarray, eye_mm=None) -> np.ndarray:
    """``(3, 4)``: wall 3D mm -> projector pixels, through the eye (or orthographic when ``None``)."""
    h = normalize_homography(projector_from_wall)
    m = orthographic_matrix() if eye_mm is None else observer_matrix(eye_mm)
    return h @ m


# ---------------------------------------------------------------------------------------------
# Meshes in the wall frame


@dataclass
class WallScene:
    """All element meshes of a model expressed in one wall frame (mm), ready to project.

    Arrays (V vertices, F faces, E edges, n elements): ``vertices_mm`` (V, 3) float64,
    ``faces`` (F, 3) int64 into ``vertices_mm``, ``face_element`` (F,) int32, ``face_normals``
    (F, 3) unit outward normals (flipped for inside-out closed meshes), ``face_offsets`` (F,),
    ``edges`` (E, 2), ``edge_faces`` (E, 2) with -1 for a missing second face, ``edge_always``
    (E,) (open or non-manifold edges: always part of the outline), ``edge_element`` (E,).
    Per element: ``face_start``/``vert_start`` offsets (n + 1,), ``depth_min_mm`` (nearest to
    the face), ``depth_max_mm``, ``closed`` and ``convex`` flags.
    """

    wall: WallFrame
    infos: list[ElementInfo]
    vertices_mm: np.ndarray
    faces: np.ndarray
    face_element: np.ndarray
    face_start: np.ndarray
    vert_start: np.ndarray
    face_normals: np.ndarray
    face_offsets: np.ndarray
    edges: np.ndarray
    edge_faces: np.ndarray
    edge_always: np.ndarray
    edge_element: np.ndarray
    depth_min_mm: np.ndarray
    depth_max_mm: np.ndarray
    closed: np.ndarray
    convex: np.ndarray
    window_mm: tuple[float, float, float, float] | None = None

    @property
    def element_count(self) -> int:
        return len(self.infos)

    @property
    def triangle_count(self) -> int:
        return int(self.faces.shape[0])

    def element_vertices(self, i: int) -> np.ndarray:
        return self.vertices_mm[self.vert_start[i] : self.vert_start[i + 1]]

    def element_faces(self, i: int) -> np.ndarray:
        """Faces of element ``i`` indexing :meth:`element_vertices` (local indices)."""
        return self.faces[self.face_start[i] : self.face_start[i + 1]] - self.vert_start[i]

    @classmethod
    def build(
        cls,
        meshes: IfcModel | Sequence[ElementMesh],
        wall: WallFrame | WallFace,
        window_mm: tuple[float, float, float, float] | None = None,
        exclude_global_ids: Sequence[str] = (),
    ) -> WallScene:
        """Express ``meshes`` (world metres) in ``wall``'s frame and analyse their topology.

        ``wall``: a :class:`WallFrame`, or a :class:`WallFace` (then the wall element itself is
        excluded and its face rectangle becomes the default ``window_mm``).  ``window_mm``
        ``(x0, y0, x1, y1)``: the part of the wall outlines are kept in (``None``: everything).
        """
        if isinstance(meshes, IfcModel):
            meshes = meshes.elements
        exclude = set(exclude_global_ids)
        if isinstance(wall, WallFace):
            exclude.add(wall.global_id)
            if window_mm is None:
                window_mm = wall.rect_mm
            frame = wall.frame
        elif isinstance(wall, WallFrame):
            frame = wall
        else:
            raise GeometryError(f"wall must be a WallFrame or WallFace, got {type(wall).__name__}")
        if window_mm is not None:
            x0, y0, x1, y1 = (float(v) for v in window_mm)
            if not (x1 > x0 and y1 > y0) or not all(map(math.isfinite, (x0, y0, x1, y1))):
                raise GeometryError(f"window_mm {window_mm} must be (x0, y0, x1, y1) with x1 > x0, y1 > y0")
            window_mm = (x0, y0, x1, y1)
        kept = [m for m in meshes if m.info.global_id not in exclude and m.triangle_count > 0]
        m4 = frame.wall_from_world
        verts, faces, face_el, vstart, fstart = [], [], [], [0], [0]
        for i, m in enumerate(kept):
            v = m.vertices_m @ m4[:3, :3].T + m4[:3, 3]
            f = m.faces.astype(np.int64)
            # drop degenerate triangles: they have no facing and would fake contour edges
            t = v[f]
            area2 = np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1)
            f = f[area2 > 1e-9]
            verts.append(v)
            faces.append(f + vstart[-1])
            face_el.append(np.full(len(f), i, dtype=np.int32))
            vstart.append(vstart[-1] + len(v))
            fstart.append(fstart[-1] + len(f))
        n = len(kept)
        if n:
            V = np.vstack(verts)
            F = np.vstack(faces)
            FE = np.concatenate(face_el)
        else:
            V, F, FE = np.zeros((0, 3)), np.zeros((0, 3), np.int64), np.zeros(0, np.int32)
        tri = V[F]
        normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        lens = np.linalg.norm(normals, axis=1)
        normals = normals / np.where(lens > 0, lens, 1.0)[:, None]
        edges, edge_faces, always, closed_edge_ok = _edge_topology(F, len(V))
        edge_el = FE[edge_faces[:, 0]] if len(edges) else np.zeros(0, np.int32)
        vstart_a = np.asarray(vstart, dtype=np.int64)
        fstart_a = np.asarray(fstart, dtype=np.int64)
        closed = np.ones(n, dtype=bool)
        if len(edges):
            bad = np.zeros(n, dtype=bool)
            np.logical_or.at(bad, edge_el, ~closed_edge_ok)
            closed = ~bad
        depth_min = np.zeros(n)
        depth_max = np.zeros(n)
        convex = np.zeros(n, dtype=bool)
        for i in range(n):
            vz = V[vstart_a[i] : vstart_a[i + 1], 2]
            depth_min[i] = -float(vz.max())
            depth_max[i] = -float(vz.min())
            fs = slice(fstart_a[i], fstart_a[i + 1])
            if closed[i] and fstart_a[i + 1] > fstart_a[i]:
                # about the element's own centre: world-sized coordinates would cancel badly
                vol = _signed_volume(tri[fs] - V[vstart_a[i] : vstart_a[i + 1]].mean(axis=0))
                if vol < 0:  # inside-out shell: make the normals point outwards
                    normals[fs] *= -1.0
                convex[i] = _is_convex(V[vstart_a[i] : vstart_a[i + 1]], tri[fs, 0], normals[fs])
        offsets = np.einsum("ij,ij->i", normals, tri[:, 0]) if len(F) else np.zeros(0)
        return cls(
            wall=frame,
            infos=[m.info for m in kept],
            vertices_mm=V,
            faces=F,
            face_element=FE,
            face_start=fstart_a,
            vert_start=vstart_a,
            face_normals=normals,
            face_offsets=offsets,
            edges=edges,
            edge_faces=edge_faces,
            edge_always=always,
            edge_element=edge_el.astype(np.int32),
            depth_min_mm=depth_min,
            depth_max_mm=depth_max,
            closed=closed,
            convex=convex,
            window_mm=window_mm,
        )

    def extent_mm(self, mask: np.ndarray | None = None) -> tuple[float, float, float, float] | None:
        """Orthographic bounding box ``(x0, y0, x1, y1)`` of the (masked) elements, or ``None``."""
        idx = np.arange(self.element_count) if mask is None else np.flatnonzero(mask)
        if not len(idx):
            return None
        pts = np.vstack([self.element_vertices(i)[:, :2] for i in idx])
        (x0, y0), (x1, y1) = pts.min(axis=0), pts.max(axis=0)
        return (float(x0), float(y0), float(x1), float(y1))


def _edge_topology(faces: np.ndarray, n_verts: int):
    """Unique undirected edges of a triangle soup and the faces on each side.

    Returns ``edges`` (E, 2), ``edge_faces`` (E, 2) (-1 where there is no second face),
    ``always`` (E,) (not exactly two faces), ``closed_ok`` (E,) (two faces, opposite directions:
    a consistently oriented closed surface).
    """
    if not len(faces):
        z = np.zeros((0, 2), np.int64)
        return z, z.copy(), np.zeros(0, bool), np.zeros(0, bool)
    directed = faces[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2)
    fidx = np.repeat(np.arange(len(faces), dtype=np.int64), 3)
    lo = directed.min(axis=1)
    hi = directed.max(axis=1)
    forward = directed[:, 0] < directed[:, 1]
    key = lo * np.int64(n_verts) + hi
    order = np.argsort(key, kind="stable")
    ks = key[order]
    start = np.flatnonzero(np.r_[True, ks[1:] != ks[:-1]])
    counts = np.diff(np.r_[start, len(ks)])
    first = order[start]
    edges = np.stack([lo[first], hi[first]], axis=1)
    two = counts == 2
    second = np.where(two, order[np.minimum(start + 1, len(ks) - 1)], -1)
    edge_faces = np.stack([fidx[first], np.where(two, fidx[np.maximum(second, 0)], -1)], axis=1)
    closed_ok = two & (forward[first] != forward[np.maximum(second, 0)])
    return edges, edge_faces, ~two, closed_ok


def _signed_volume(tri: np.ndarray) -> float:
    return float(np.einsum("ij,ij->i", tri[:, 0], np.cross(tri[:, 1], tri[:, 2])).sum() / 6.0)


def _is_convex(verts: np.ndarray, p0: np.ndarray, normals: np.ndarray, max_work: int = 20_000_000) -> bool:
    """Every vertex lies on the inner side of every face plane (within 0.5 mm)?"""
    if len(normals) * len(verts) > max_work or len(normals) < 4:
        return False
    tol = 0.5
    offsets = np.einsum("ij,ij->i", normals, p0)
    step = max(1, max_work // max(1, len(verts)) // 8)
    for s in range(0, len(normals), step):
        d = verts @ normals[s : s + step].T - offsets[s : s + step]
        if d.max() > tol:
            return False
    return True


# ---------------------------------------------------------------------------------------------
# Outlines per element


@dataclass
class ElementOutline:
    """One element's silhouette on the wall.

    ``polygons_mm``: outer boundaries, each ``(K, 2)`` float64 wall mm; ``holes_mm``: holes
    inside them.  ``depth_min_mm`` is the depth of the element's point nearest to the face
    (negative if it pokes out into the room), ``depth_max_mm`` the farthest.  ``clipped``: part
    of it was cut by the window or the eye's depth plane.  ``exact``: convex hull (exact) rather
    than rasterised.
    """

    index: int
    info: ElementInfo
    polygons_mm: list[np.ndarray]
    holes_mm: list[np.ndarray] = field(default_factory=list)
    depth_min_mm: float = 0.0
    depth_max_mm: float = 0.0
    clipped: bool = False
    exact: bool = False

    @property
    def global_id(self) -> str:
        return self.info.global_id

    def bounds_mm(self) -> np.ndarray:
        pts = np.vstack(self.polygons_mm)
        return np.array([pts.min(axis=0), pts.max(axis=0)])

    def area_mm2(self) -> float:
        a = sum(abs(_polygon_area(p)) for p in self.polygons_mm)
        return a - sum(abs(_polygon_area(h)) for h in self.holes_mm)

    def to_dict(self) -> dict:
        return {
            "global_id": self.info.global_id,
            "ifc_class": self.info.ifc_class,
            "name": self.info.name,
            "system": self.info.system_label,
            "nominal_size": self.info.nominal_size_label(),
            "depth_min_mm": round(self.depth_min_mm, 2),
            "depth_max_mm": round(self.depth_max_mm, 2),
            "clipped": self.clipped,
            "exact": self.exact,
            "polygons_mm": [np.round(p, 2).tolist() for p in self.polygons_mm],
            "holes_mm": [np.round(h, 2).tolist() for h in self.holes_mm],
        }


@dataclass
class SilhouetteSet:
    """The outlines of a scene for one observer mode.

    ``mode``: ``"orthographic"`` or ``"observer"`` (then ``eye_mm`` is set); ``excluded``:
    ``(global_id, reason)`` of elements that have no outline here; ``elapsed_ms``: time taken.
    """

    mode: str
    eye_mm: np.ndarray | None
    outlines: list[ElementOutline]
    excluded: list[tuple[str, str]]
    resolution_mm: float
    window_mm: tuple[float, float, float, float] | None
    elapsed_ms: float = 0.0

    def by_global_id(self) -> dict[str, ElementOutline]:
        return {o.global_id: o for o in self.outlines}

    def to_dict(self) -> dict:
        return {
            "mode": self.mode,
            "eye_mm": None if self.eye_mm is None else self.eye_mm.tolist(),
            "resolution_mm": self.resolution_mm,
            "window_mm": list(self.window_mm) if self.window_mm else None,
            "elements": [o.to_dict() for o in self.outlines],
            "excluded": [{"global_id": g, "reason": r} for g, r in self.excluded],
        }


def outline_distance_mm(a: ElementOutline, b: ElementOutline, step_mm: float = 1.0) -> float:
    """Symmetric Hausdorff distance (mm) between the boundaries (outer rings and holes) of two
    outlines, sampled every ``step_mm`` along each ring: how far apart two outlines of one
    element are (e.g. from two ways of meshing it)."""

    def rings(o: ElementOutline) -> list[np.ndarray]:
        return [np.asarray(r, dtype=np.float64) for r in [*o.polygons_mm, *o.holes_mm]]

    def samples(rs: list[np.ndarray]) -> np.ndarray:
        out = []
        for r in rs:
            q = np.roll(r, -1, axis=0)
            n = np.maximum(1, np.ceil(np.linalg.norm(q - r, axis=1) / step_mm)).astype(np.int64)
            k = np.repeat(np.arange(len(r)), n)
            t = (np.arange(int(n.sum())) - np.repeat(np.cumsum(n) - n, n)) / np.repeat(n, n)
            out.append(r[k] + t[:, None] * (q - r)[k])
        return np.vstack(out)

    def to_edges(p: np.ndarray, rs: list[np.ndarray]) -> float:
        s0 = np.vstack(rs)
        d = np.vstack([np.roll(r, -1, axis=0) for r in rs]) - s0
        dd = np.maximum((d * d).sum(axis=1), 1e-24)
        worst = 0.0
        for i in range(0, len(p), 2048):
            c = p[i : i + 2048, None, :]
            t = np.clip(((c - s0) * d).sum(axis=2) / dd, 0.0, 1.0)
            worst = max(worst, float(np.linalg.norm(c - (s0 + t[..., None] * d), axis=2).min(axis=1).max()))
        return worst

    if not (step_mm > 0 and math.isfinite(step_mm)):
        raise GeometryError(f"step_mm must be positive, got {step_mm}")
    ra, rb = rings(a), rings(b)
    if not ra or not rb:
        raise GeometryError("outline_distance_mm needs two outlines with at least one ring each")
    return max(to_edges(samples(ra), rb), to_edges(samples(rb), ra))


def _polygon_area(p: np.ndarray) -> float:
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def _clip_convex_to_rect(poly: np.ndarray, rect) -> np.ndarray:
    """Sutherland-Hodgman: a polygon ``(K, 2)`` clipped to ``rect`` (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = rect
    out = poly
    for axis, bound, keep_less in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        if not len(out):
            break
        inp = out
        res = []
        for i in range(len(inp)):
            a, b = inp[i - 1], inp[i]
            ina = (a[axis] <= bound) if keep_less else (a[axis] >= bound)
            inb = (b[axis] <= bound) if keep_less else (b[axis] >= bound)
            if inb:
                if not ina:
                    t = (bound - a[axis]) / (b[axis] - a[axis])
                    res.append(a + t * (b - a))
                res.append(b)
            elif ina:
                t = (bound - a[axis]) / (b[axis] - a[axis])
                res.append(a + t * (b - a))
        out = np.array(res) if res else np.zeros((0, 2))
    return out


def _clip_triangles_to_plane(tri3: np.ndarray, z_max: float) -> list[np.ndarray]:
    """Triangles ``(T, 3, 3)`` cut to ``z < z_max``: convex polygons (3 or 4 vertices, 3D)."""
    out = []
    for t in tri3:
        poly = []
        for i in range(3):
            a, b = t[i - 1], t[i]
            ina, inb = a[2] < z_max, b[2] < z_max
            if inb:
                if not ina:
                    s = (z_max - a[2]) / (b[2] - a[2])
                    poly.append(a + s * (b - a))
                poly.append(b)
            elif ina:
                s = (z_max - a[2]) / (b[2] - a[2])
                poly.append(a + s * (b - a))
        if len(poly) >= 3:
            out.append(np.array(poly))
    return out


def _project2(points3: np.ndarray, eye: np.ndarray | None) -> np.ndarray:
    if eye is None:
        return points3[:, :2].copy()
    ex, ey, ez = eye
    s = ez - points3[:, 2]
    return np.stack(
        [(ez * points3[:, 0] - ex * points3[:, 2]) / s, (ez * points3[:, 1] - ey * points3[:, 2]) / s], 1
    )


def _raster_union(
    polys2: list[np.ndarray] | np.ndarray,
    window,
    resolution_mm: float,
    max_cells: int = _MAX_CELLS,
) -> tuple[list[np.ndarray], list[np.ndarray], bool]:
    """Union of convex polygons (wall mm) traced back to outlines: (outers, holes, clipped).

    One ``cv2.fillConvexPoly`` per polygon: OpenCV's ``fillPoly`` on many polygons uses the
    even-odd rule, which punches holes where triangles overlap (a bend seen along its axis, two
    solids of one fitting), so the union has to be built polygon by polygon.
    """
    if isinstance(polys2, np.ndarray):
        allp = polys2.reshape(-1, 2)
    else:
        allp = np.vstack(polys2)
    lo, hi = allp.min(axis=0), allp.max(axis=0)
    clipped = False
    if window is not None:
        wx0, wy0, wx1, wy1 = window
        if lo[0] < wx0 or lo[1] < wy0 or hi[0] > wx1 or hi[1] > wy1:
            clipped = True
        lo = np.maximum(lo, (wx0, wy0))
        hi = np.minimum(hi, (wx1, wy1))
        if np.any(hi <= lo):
            return [], [], True
    r = max(resolution_mm, float((hi - lo).max()) / max_cells)
    pad = 2
    x0, y1 = lo[0] - pad * r, hi[1] + pad * r
    w = int(math.ceil((hi[0] - lo[0]) / r)) + 2 * pad + 1
    h = int(math.ceil((hi[1] - lo[1]) / r)) + 2 * pad + 1
    mask = np.zeros((h, w), np.uint8)
    guard = float(1 << 20)

    def to_px(p: np.ndarray) -> np.ndarray:
        return np.stack([(p[..., 0] - x0) / r - 0.5, (y1 - p[..., 1]) / r - 0.5], axis=-1)

    if isinstance(polys2, np.ndarray):  # (T, 3, 2) triangles: one conversion for all
        px = to_px(polys2)
        bad = np.abs(px).reshape(len(px), -1).max(axis=1) > guard
        fixed = np.round(px * _ONE).astype(np.int32)
        for i in np.flatnonzero(~bad):
            cv2.fillConvexPoly(mask, fixed[i], 255, cv2.LINE_8, _SHIFT)
        rest = [polys2[i] for i in np.flatnonzero(bad)]
    else:
        rest = list(polys2)
    if window is not None:
        rect = (x0, lo[1] - pad * r, x0 + w * r, y1)
    for p in rest:
        q = to_px(p)
        if np.abs(q).max() > guard:
            if window is None:
                continue
            p = _clip_convex_to_rect(p, rect)
            if len(p) < 3:
                continue
            q = to_px(p)
        cv2.fillConvexPoly(mask, np.round(q * _ONE).astype(np.int32), 255, cv2.LINE_8, _SHIFT)
    if window is not None:
        # cut to the window exactly (the mask may extend a padding beyond it)
        cx0 = int(math.floor((window[0] - x0) / r))
        cx1 = int(math.ceil((window[2] - x0) / r))
        cy0 = int(math.floor((y1 - window[3]) / r))
        cy1 = int(math.ceil((y1 - window[1]) / r))
        mask[:, : max(0, cx0)] = 0
        mask[:, max(0, cx1) :] = 0
        mask[: max(0, cy0), :] = 0
        mask[max(0, cy1) :, :] = 0
    contours, hierarchy = cv2.findContours(mask, cv2.RETR_CCOMP, cv2.CHAIN_APPROX_SIMPLE)
    outers, holes = [], []
    if hierarchy is None:
        return outers, holes, clipped
    for c, hrow in zip(contours, hierarchy[0], strict=True):
        if len(c) < 3:
            # a sliver one cell wide: keep it as a thin box so it still shows
            c = cv2.boxPoints(cv2.minAreaRect(c)).reshape(-1, 1, 2)
        c = cv2.approxPolyDP(c.astype(np.float32), 0.5, True).reshape(-1, 2)
        if len(c) < 3:
            continue
        pts = np.stack([x0 + (c[:, 0] + 0.5) * r, y1 - (c[:, 1] + 0.5) * r], axis=1)
        (holes if hrow[3] >= 0 else outers).append(pts.astype(np.float64))
    return outers, holes, clipped


def silhouettes(
    scene: WallScene,
    eye_mm=None,
    resolution_mm: float = 2.0,
    window_mm: tuple[float, float, float, float] | None = None,
    near_mm: float = 10.0,
    include_in_front: bool = False,
    max_depth_mm: float | None = None,
) -> SilhouetteSet:
    """Per-element outlines in wall mm: orthographic (``eye_mm=None``) or through the eye (eq. 4).

    Args:
        scene: meshes in the wall frame (:meth:`WallScene.build`).
        eye_mm: ``(3,)`` eye in wall mm (z > 0), or ``None`` for the orthographic projection.
        resolution_mm: raster cell for non-convex elements (outline error <= half of it).
        window_mm: keep outlines inside ``(x0, y0, x1, y1)``; default the scene's window.
        near_mm: geometry closer than this to the eye's depth plane is clipped away.
        include_in_front: also outline elements entirely in front of the face (z > 0).
        max_depth_mm: leave out elements whose nearest point is deeper than this.

    Returns:
        :class:`SilhouetteSet`; elements without an outline are in ``excluded`` with a reason.
    """
    t0 = time.perf_counter()
    if not (resolution_mm > 0 and math.isfinite(resolution_mm)):
        raise GeometryError(f"resolution_mm must be positive, got {resolution_mm}")
    eye = None if eye_mm is None else check_eye(eye_mm)
    window = scene.window_mm if window_mm is None else tuple(float(v) for v in window_mm)
    outlines: list[ElementOutline] = []
    excluded: list[tuple[str, str]] = []
    z_cut = None if eye is None else float(eye[2] - near_mm)
    for i, info in enumerate(scene.infos):
        dmin, dmax = float(scene.depth_min_mm[i]), float(scene.depth_max_mm[i])
        if dmax <= 0 and not include_in_front:
            excluded.append((info.global_id, "in front of the wall face"))
            continue
        if max_depth_mm is not None and dmin > max_depth_mm:
            excluded.append((info.global_id, f"deeper than {max_depth_mm:g} mm"))
            continue
        v = scene.element_vertices(i)
        f = scene.element_faces(i)
        if not len(f):
            excluded.append((info.global_id, "degenerate geometry (no triangle has an area)"))
            continue
        straddles = False
        if z_cut is not None:
            zmax = v[:, 2].max()
            if v[:, 2].min() >= z_cut:
                excluded.append((info.global_id, "at or behind the eye's depth"))
                continue
            straddles = bool(zmax >= z_cut)
        outers: list[np.ndarray]
        holes: list[np.ndarray] = []
        clipped = straddles
        exact = False
        if scene.convex[i]:
            pts3 = v if not straddles else _convex_clip_points(v, f, z_cut)
            p2 = _project2(pts3, eye)
            hull = cv2.convexHull(p2.astype(np.float64).astype(np.float32)).reshape(-1, 2)
            # hull on float32 for OpenCV, then snap back to the exact float64 vertices
            hull = _snap(hull, p2)
            outers = [hull]
            exact = True
            if window is not None:
                lo, hi = hull.min(axis=0), hull.max(axis=0)
                if lo[0] < window[0] or lo[1] < window[1] or hi[0] > window[2] or hi[1] > window[3]:
                    cut = _clip_convex_to_rect(hull, window)
                    clipped = True
                    outers = [cut] if len(cut) >= 3 else []
        else:
            if straddles:
                polys3 = _clip_triangles_to_plane(v[f], z_cut)
                polys2: list[np.ndarray] | np.ndarray = [_project2(p, eye) for p in polys3]
                if not polys2:
                    excluded.append((info.global_id, "at or behind the eye's depth"))
                    continue
            else:
                ff = f
                if scene.closed[i]:
                    # a closed surface: its front faces alone cover its silhouette
                    fs = slice(scene.face_start[i], scene.face_start[i + 1])
                    n = scene.face_normals[fs]
                    if eye is None:
                        front = n[:, 2] > 1e-9
                    else:
                        front = (n @ eye - scene.face_offsets[fs]) > 1e-9
                    if front.any():
                        ff = f[front]
                p2 = _project2(v, eye)
                polys2 = p2[ff]
            outers, holes, c2 = _raster_union(polys2, window, resolution_mm)
            clipped = clipped or c2
        if not outers:
            excluded.append((info.global_id, "outside the window"))
            continue
        outlines.append(ElementOutline(i, info, outers, holes, dmin, dmax, clipped, exact))
    return SilhouetteSet(
        mode="orthographic" if eye is None else "observer",
        eye_mm=eye,
        outlines=outlines,
        excluded=excluded,
        resolution_mm=float(resolution_mm),
        window_mm=window,
        elapsed_ms=(time.perf_counter() - t0) * 1e3,
    )


def _snap(hull32: np.ndarray, p2: np.ndarray) -> np.ndarray:
    """Replace float32 hull vertices by the nearest original float64 points."""
    d = ((p2[None, :, :] - hull32[:, None, :].astype(np.float64)) ** 2).sum(axis=2)
    return p2[d.argmin(axis=1)]


def _convex_clip_points(v: np.ndarray, f: np.ndarray, z_cut: float) -> np.ndarray:
    """Vertices of a convex mesh cut to z < z_cut: the inside vertices plus edge/plane crossings."""
    inside = v[v[:, 2] < z_cut]
    e = np.unique(np.sort(f[:, [0, 1, 1, 2, 2, 0]].reshape(-1, 2), axis=1), axis=0)
    a, b = v[e[:, 0]], v[e[:, 1]]
    cross = (a[:, 2] < z_cut) != (b[:, 2] < z_cut)
    a, b = a[cross], b[cross]
    s = (z_cut - a[:, 2]) / (b[:, 2] - a[:, 2])
    return np.vstack([inside, a + s[:, None] * (b - a)])


# ---------------------------------------------------------------------------------------------
# The live path: contour edges straight into projector pixels


class OutlineRenderer:
    """Draws the outlines of a :class:`WallScene` straight into projector pixels, fast.

    For the current eye it keeps the contour-generator edges (between a face turned towards the
    eye and one turned away) and the open edges, maps them with the one 3x4 matrix
    ``projector_from_wall @ M_eye`` and draws them.  What makes it fast enough for a moving eye
    on a 100k-triangle model (measured in ``bench/bench_ifc.py``):

    * float32 arrays, one matrix-vector product for the facing of all faces, one gather, one
      ``cv2.transform``; edges inside flat faces (triangulation diagonals) are dropped up front;
    * clipping (at the eye's depth plane, behind the projector, far outside the image) only when
      some geometry needs it, found by a cheap test first;
    * segments up to 8 px long (most contour edges of finely tessellated parts at projector
      resolution) are rasterised together by a vectorised DDA and set with one numpy index per
      colour; OpenCV's ``polylines`` costs ~0.5 us per polyline however short, so only the longer
      ones go to it (one call per colour, whole-pixel ends);
    * everything is drawn 1 px thin on a scratch layer that is dilated to the requested
      thickness (OpenCV's thick lines cost 10x more).

    Args:
        scene: the meshes in the wall frame.
        colors: ``(n,)`` BGR tuples, one per element of the scene (default white).
        element_mask: ``(n,)`` bool, elements to draw (default: all that are not entirely in
            front of the face).
        near_mm: geometry closer than this to the eye's depth plane is cut away.
    """

    def __init__(
        self,
        scene: WallScene,
        colors: Sequence[tuple[int, int, int]] | None = None,
        element_mask: np.ndarray | None = None,
        near_mm: float = 10.0,
    ):
        self.scene = scene
        n = scene.element_count
        if colors is None:
            colors = [(255, 255, 255)] * n
        if len(colors) != n:
            raise GeometryError(f"colors must have one entry per element ({n}), got {len(colors)}")
        if element_mask is None:
            element_mask = scene.depth_max_mm > 0
        element_mask = np.asarray(element_mask, dtype=bool)
        if element_mask.shape != (n,):
            raise GeometryError(f"element_mask must have shape ({n},), got {element_mask.shape}")
        self.near_mm = float(near_mm)
        palette = sorted(set(map(tuple, colors)))
        group_of_color = {c: g for g, c in enumerate(palette)}
        el_group = np.array([group_of_color[tuple(c)] for c in colors], dtype=np.int32)
        keep = element_mask[scene.edge_element] if len(scene.edges) else np.zeros(0, bool)
        if len(scene.edges):
            # an edge inside a flat face (the diagonal of a triangulated quad) is never an outline
            ef = scene.edge_faces
            two = ef[:, 1] >= 0
            n0 = scene.face_normals[ef[:, 0]]
            n1 = scene.face_normals[np.where(two, ef[:, 1], ef[:, 0])]
            flat = two & (np.einsum("ij,ij->i", n0, n1) > 1.0 - 1e-9)
            keep &= ~flat
        # edges sorted by colour group, so each group stays one contiguous run after selection
        idx = np.flatnonzero(keep)
        groups = el_group[scene.edge_element[idx]] if len(idx) else np.zeros(0, np.int32)
        order = np.argsort(groups, kind="stable")
        idx = idx[order]
        self._groups = groups[order]
        self._palette = [tuple(int(c) for c in p) for p in palette]
        self._palette_arr = np.array(self._palette, dtype=np.uint8).reshape(-1, 3)
        v = scene.vertices_mm.astype(np.float32)
        e = scene.edges[idx]
        self._ab = np.ascontiguousarray(v[e])  # (E, 2, 3) float32 wall mm, both ends of each edge
        self._zmax = float(self._ab[:, :, 2].max()) if len(e) else -np.inf
        ef = scene.edge_faces[idx]
        self._f0 = ef[:, 0].astype(np.int32)
        self._f1 = np.where(ef[:, 1] >= 0, ef[:, 1], ef[:, 0]).astype(np.int32)
        self._always = scene.edge_always[idx]
        self._normals = scene.face_normals.astype(np.float32)
        self._offsets = scene.face_offsets.astype(np.float32)
        self._ortho_idx = np.flatnonzero(self._contour_mask(None))
        self._layer: np.ndarray | None = None
        self.last_stats: dict[str, float] = {}

    @property
    def edge_count(self) -> int:
        return int(len(self._ab))

    def _contour_mask(self, eye: np.ndarray | None) -> np.ndarray:
        if eye is None:
            facing = self._normals[:, 2] > 1e-6
        else:
            facing = (self._normals @ eye.astype(np.float32) - self._offsets) > 1e-3
        return (facing[self._f0] != facing[self._f1]) | self._always

    def segments_px(self, projector_from_wall: np.ndarray, eye_mm=None, size: tuple[int, int] | None = None):
        """The visible outline segments in projector pixels: ``((K, 2, 2) float32, group (K,))``.

        ``size`` ``(width, height)``: also clip the segments to the image (2 px margin); without
        it only segments reaching absurdly far (> 1e5 px) are clipped.
        """
        eye = None if eye_mm is None else check_eye(eye_mm)
        m = projector_from_wall3d(projector_from_wall, eye)
        idx = self._ortho_idx if eye is None else np.flatnonzero(self._contour_mask(eye))
        ab, grp = self._ab[idx], self._groups[idx]
        if eye is not None and self._zmax >= eye[2] - self.near_mm:
            # cut at the eye's depth plane: keep z < ez - near (linear in the point)
            lim = np.float32(eye[2] - self.near_mm)
            a, b, keep = _clip_segments(ab[:, 0], ab[:, 1], lim - ab[:, 0, 2], lim - ab[:, 1, 2])
            ab, grp = np.stack([a, b], axis=1), grp[keep]
        m32 = m.astype(np.float32)
        hom = cv2.transform(ab.reshape(-1, 1, 3), m32).reshape(-1, 2, 3)  # (K, 2, 3) homogeneous px
        eps = np.float32(1e-7 * max(1.0, float(np.abs(m[2]).max())))
        if not hom[:, :, 2].min(initial=1.0) > eps:
            # some of it is behind the projector (w <= 0): cut there, in homogeneous coordinates
            ha, hb, keep = _clip_segments(hom[:, 0], hom[:, 1], hom[:, 0, 2] - eps, hom[:, 1, 2] - eps)
            hom, grp = np.stack([ha, hb], axis=1), grp[keep]
        segs = hom[:, :, :2] / hom[:, :, 2:3]
        lo = np.minimum(segs[:, 0], segs[:, 1])  # (K, 2) per-segment bounding box
        hi = np.maximum(segs[:, 0], segs[:, 1])
        keep = None
        if size is not None:
            # segments entirely off one side of the image are dropped (cheap, order kept)
            keep = (
                (hi[:, 0] >= -2.0)
                & (hi[:, 1] >= -2.0)
                & (lo[:, 0] <= size[0] + 1.0)
                & (lo[:, 1] <= size[1] + 1.0)
            )
        if lo.min(initial=0.0) < -_GUARD_PX or hi.max(initial=0.0) > _GUARD_PX:
            # pixel coordinates OpenCV could not hold: clip those few exactly, in place
            far = (lo.min(axis=1) < -_GUARD_PX) | (hi.max(axis=1) > _GUARD_PX)
            ca, cb, ok = _clip_segments_rect(
                segs[far, 0].astype(np.float64),
                segs[far, 1].astype(np.float64),
                (-_GUARD_PX,) * 2 + (_GUARD_PX,) * 2,
            )
            fi = np.flatnonzero(far)
            segs[fi[ok], 0] = ca
            segs[fi[ok], 1] = cb
            keep = np.ones(len(segs), bool) if keep is None else keep
            keep[fi[~ok]] = False
        if keep is not None and not keep.all():
            segs, grp = segs[keep], grp[keep]
        return segs, grp

    def draw(
        self,
        canvas: np.ndarray,
        projector_from_wall: np.ndarray,
        eye_mm=None,
        thickness_px: int = 2,
    ) -> np.ndarray:
        """Draw the outlines for ``eye_mm`` (``None``: orthographic) onto ``canvas`` (BGR uint8).

        Content already on ``canvas`` is kept (the outlines are combined with ``max``).
        """
        if canvas.ndim != 3 or canvas.shape[2] != 3 or canvas.dtype != np.uint8:
            raise GeometryError(f"canvas must be (H, W, 3) uint8, got {canvas.shape} {canvas.dtype}")
        t0 = time.perf_counter()
        h, w = canvas.shape[:2]
        segs, grp = self.segments_px(projector_from_wall, eye_mm, (w, h))
        t1 = time.perf_counter()
        thickness_px = max(1, int(thickness_px))
        if self._layer is None or self._layer.shape != canvas.shape:
            self._layer = np.zeros_like(canvas)
        layer = self._layer
        layer[:] = 0
        n_lines = _draw_segments(layer, segs, grp, self._palette)
        if thickness_px > 1:
            k = cv2.getStructuringElement(cv2.MORPH_RECT, (thickness_px, thickness_px))
            cv2.dilate(layer, k, dst=layer)
        np.maximum(canvas, layer, out=canvas)
        t2 = time.perf_counter()
        self.last_stats = {
            "segments": float(len(segs)),
            "cv_lines": float(n_lines),
            "geometry_ms": (t1 - t0) * 1e3,
            "draw_ms": (t2 - t1) * 1e3,
        }
        return canvas


def _clip_segments(a: np.ndarray, b: np.ndarray, fa: np.ndarray, fb: np.ndarray):
    """Keep the parts of segments a-b where a linear function f >= 0 (f given at both ends)."""
    ina, inb = fa >= 0, fb >= 0
    keep = ina | inb
    a, b, fa, fb = a[keep], b[keep], fa[keep], fb[keep]
    ina, inb = ina[keep], inb[keep]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(ina != inb, fa / (fa - fb), 0.0)
    cut = a + t[:, None] * (b - a)
    a = np.where(ina[:, None], a, cut)
    b = np.where(inb[:, None], b, cut)
    return a, b, keep


def _clip_segments_rect(a: np.ndarray, b: np.ndarray, rect):
    """Liang-Barsky, vectorised: segments ``(K, 2)`` clipped to ``rect`` (x0, y0, x1, y1)."""
    x0, y0, x1, y1 = rect
    d = b - a
    t0 = np.zeros(len(a))
    t1 = np.ones(len(a))
    ok = np.ones(len(a), dtype=bool)
    for p, q in (
        (-d[:, 0], a[:, 0] - x0),
        (d[:, 0], x1 - a[:, 0]),
        (-d[:, 1], a[:, 1] - y0),
        (d[:, 1], y1 - a[:, 1]),
    ):
        parallel = p == 0
        ok &= ~(parallel & (q < 0))
        with np.errstate(divide="ignore", invalid="ignore"):
            r = np.where(parallel, 0.0, q / np.where(parallel, 1.0, p))
        t0 = np.where(~parallel & (p < 0), np.maximum(t0, r), t0)
        t1 = np.where(~parallel & (p > 0), np.minimum(t1, r), t1)
    ok &= t0 <= t1
    na = a + t0[:, None] * d
    nb = a + t1[:, None] * d
    return na[ok], nb[ok], ok


_DDA_MAX_PX = 8  # longer segments are few; OpenCV draws them (measured: the best split)


def _draw_segments(layer: np.ndarray, segs: np.ndarray, grp: np.ndarray, palette) -> int:
    """Draw 1 px segments ``(K, 2, 2)`` (px, grouped by colour in ``grp``) onto ``layer``.

    ``cv2.polylines`` spends ~0.5 us per polyline however short, and a 100k-triangle model
    has tens of thousands of short contour edges.  So segments up to ``_DDA_MAX_PX`` long are
    rasterised here, all at once: a segment within one pixel step is its two end pixels; a
    longer one gets a DDA with ``n + 1`` samples (``n`` = its length along the major axis),
    rounded to pixels; all pixels of one colour are set with one flat numpy index.  The same
    pixels as an 8-connected line.  Longer segments go to ``cv2.polylines``.
    Returns the number of segments drawn by OpenCV.
    """
    h, w = layer.shape[:2]
    if not len(segs):
        return 0
    flat = layer.reshape(-1, 3)
    pa = segs[:, 0]
    dv = segs[:, 1] - pa
    n = np.ceil(np.maximum(np.abs(dv[:, 0]), np.abs(dv[:, 1])))
    ends = n <= 1.0
    mid = (n > 1.0) & (n <= _DDA_MAX_PX)
    pieces = []  # (pixel indices, group of each) per kind of segment
    if ends.any():
        pts = np.rint(segs[ends]).astype(np.int32).reshape(-1, 2)
        pieces.append((pts, np.repeat(grp[ends], 2)))
    if mid.any():
        nm = n[mid].astype(np.int64)
        cnt = nm + 1
        seg = np.repeat(np.arange(len(nm)), cnt)
        first = np.cumsum(cnt) - cnt
        t = ((np.arange(int(cnt.sum())) - first[seg]) / nm[seg]).astype(np.float32)
        pts = np.rint(pa[mid][seg] + t[:, None] * dv[mid][seg]).astype(np.int32)
        pieces.append((pts, grp[mid][seg]))
    for pts, g in pieces:
        ok = (pts[:, 0].astype(np.uint32) < w) & (pts[:, 1].astype(np.uint32) < h)  # negatives wrap
        idx = pts[:, 1] * w + pts[:, 0]
        bounds = np.searchsorted(g, np.arange(len(palette) + 1))
        for gi, color in enumerate(palette):
            s, e = bounds[gi], bounds[gi + 1]
            if e > s:
                flat[idx[s:e][ok[s:e]]] = color
    longs = n > _DDA_MAX_PX
    if not longs.any():
        return 0
    # whole pixels (no fractional bits): a 1 px LINE_8 line cannot show a sub-pixel end anyway,
    # and OpenCV draws integer lines a third faster
    ends_px = np.rint(segs[longs]).astype(np.int32)
    g = grp[longs]
    bounds = np.searchsorted(g, np.arange(len(palette) + 1))
    for gi, color in enumerate(palette):
        s, e = bounds[gi], bounds[gi + 1]
        if e > s:
            cv2.polylines(layer, ends_px[s:e], False, color, 1, cv2.LINE_8)
    return int(longs.sum())
