"""The meshes of a model in one wall frame (mm), with the topology the outlines need.

:class:`WallScene` holds every element's triangles in the wall's 3D frame (x right along the
face, y up, z the normal into the room, hidden things at z < 0; see
:mod:`mpar_addon.bim.projection`), their outward normals, the edges with the faces on either
side, and per element its depth range and whether it is closed and convex.  Outlines are made
from it by :mod:`mpar_addon.bim.silhouettes` and :mod:`mpar_addon.bim.outline_renderer`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError
from ..wall import WallFrame
from .model import ElementInfo, ElementMesh, IfcModel
from .wall_face import WallFace

__all__ = ["WallScene"]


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
