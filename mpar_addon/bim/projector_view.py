"""What the projector throws, as geometry to draw: its frustum, its picture on the wall, and the
overlay clipped to that picture (what a registered rig shows there).

Frames: the wall's 3D frame (mm, z out of the wall into the room; :mod:`mpar_addon.wall`), the
projector's OpenCV frame (x right, y down, z forward; :mod:`mpar_addon.rig`).  The pose is
``wall3d_from_projector3d`` (4x4, mm).  The picture's corners are the outer corners of the
corner pixels: OpenCV pixel coordinates ``(-0.5, -0.5)`` to ``(w - 0.5, h - 0.5)``.  Points are
rows: ``(N, 2)`` / ``(N, 3)`` float64 mm.  The Blender layer only converts these to world metres
and draws them.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import GeometryError
from ..overlay import Overlay, Polygon, Polyline

__all__ = [
    "ProjectorView",
    "picture_corners_px",
    "picture_on_wall",
    "projector_view",
    "clip_polyline",
    "ray_on_wall",
]


def _pose(wall3d_from_projector3d) -> np.ndarray:
    m = np.asarray(wall3d_from_projector3d, dtype=np.float64)
    if m.shape != (4, 4):
        raise ValueError(f"wall3d_from_projector3d must be (4, 4), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise GeometryError("wall3d_from_projector3d has NaN or inf")
    return m


def picture_corners_px(width: int, height: int) -> np.ndarray:
    """``(4, 2)`` the picture's outer corners in OpenCV pixels: TL, TR, BR, BL."""
    w, h = float(width), float(height)
    return np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])


def _rays(intrinsics, pose: np.ndarray, px: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Centre ``(3,)`` and ray directions ``(N, 3)`` in wall mm of pixels ``px`` ``(N, 2)``."""
    hom = np.hstack([px, np.ones((len(px), 1))])
    d = (np.linalg.inv(intrinsics.K) @ hom.T).T @ pose[:3, :3].T
    return pose[:3, 3].copy(), d


def picture_on_wall(intrinsics, wall3d_from_projector3d) -> np.ndarray:
    """``(4, 2)`` wall mm where the picture's corners land (TL, TR, BR, BL of the image).

    Raises ``GeometryError`` when the projector is not in front of the wall (z <= 0) or a
    corner's ray does not reach the wall (the picture is not a quadrilateral on it).
    """
    pose = _pose(wall3d_from_projector3d)
    c, d = _rays(intrinsics, pose, picture_corners_px(*intrinsics.size))
    if not c[2] > 0:
        raise GeometryError(f"the projector is not in front of the wall (z = {c[2]:.1f} mm)")
    if not np.all(d[:, 2] < 0):
        raise GeometryError("the projector's picture does not land on the wall: a corner's ray misses it")
    t = -c[2] / d[:, 2]
    return (c + t[:, None] * d)[:, :2]


@dataclass(frozen=True)
class ProjectorView:
    """Geometry of one projector pose, wall mm.

    ``apex_mm`` ``(3,)``: the projection centre; ``picture_mm`` ``(4, 2)``: the picture's corners
    on the wall (TL, TR, BR, BL); ``frustum_mm`` ``(8, 2, 3)``: line segments, the four edges
    from the apex to the corners and the four edges of the picture on the wall (z = 0);
    ``overlay`` ``[(points (N, 2), bgr, closed), ...]``: the overlay's lines inside the picture,
    in their colours (BGR, as :mod:`mpar_addon.overlay` holds them in memory).
    """

    apex_mm: np.ndarray
    picture_mm: np.ndarray
    frustum_mm: np.ndarray
    overlay: list


def projector_view(intrinsics, wall3d_from_projector3d, overlay: Overlay | None = None) -> ProjectorView:
    """:class:`ProjectorView` of the projector ``intrinsics`` at ``wall3d_from_projector3d``,
    with ``overlay``'s polylines and polygon outlines clipped to the picture."""
    pose = _pose(wall3d_from_projector3d)
    quad = picture_on_wall(intrinsics, pose)
    apex = pose[:3, 3].copy()
    on_wall = np.hstack([quad, np.zeros((4, 1))])
    segments = [np.array([apex, p]) for p in on_wall]
    segments += [np.array([on_wall[i], on_wall[(i + 1) % 4]]) for i in range(4)]
    lines = []
    for prim in overlay.primitives if overlay is not None else ():
        if isinstance(prim, Polyline):
            pts, closed, bgr = prim.points_mm, prim.closed, prim.color
        elif isinstance(prim, Polygon):
            pts, closed, bgr = prim.points_mm, True, prim.outline or prim.color
        else:
            continue  # text and markers: not drawn in the viewport
        for piece in clip_polyline(pts, quad, closed):
            lines.append((piece, tuple(int(c) for c in bgr), False))
    return ProjectorView(apex, quad, np.array(segments), lines)


def clip_polyline(points_mm, polygon_mm, closed: bool = False) -> list[np.ndarray]:
    """The pieces ``[(M, 2), ...]`` of a polyline inside a convex polygon (either winding);
    ``closed`` adds the segment from the last point back to the first.  Cyrus-Beck per segment;
    consecutive inside segments are joined into one piece."""
    pts = np.asarray(points_mm, dtype=np.float64)
    poly = np.asarray(polygon_mm, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise ValueError(f"points_mm must be (N, 2), got {pts.shape}")
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        raise ValueError(f"polygon_mm must be (K >= 3, 2), got {poly.shape}")
    if len(pts) < 2:
        return []
    if closed:
        pts = np.vstack([pts, pts[:1]])
    edges = np.roll(poly, -1, axis=0) - poly
    area2 = float(np.sum(poly[:, 0] * np.roll(poly[:, 1], -1) - np.roll(poly[:, 0], -1) * poly[:, 1]))
    if abs(area2) < 1e-12:
        raise GeometryError("the clipping polygon has no area")
    # inward normals: left of each edge for a counter-clockwise polygon
    normals = np.stack([-edges[:, 1], edges[:, 0]], axis=1) * np.sign(area2)
    pieces: list[list[np.ndarray]] = []
    current: list[np.ndarray] | None = None
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        d = b - a
        t0, t1, inside = 0.0, 1.0, True
        for p0, n in zip(poly, normals, strict=True):
            num = float(n @ (a - p0))
            den = float(n @ d)
            if abs(den) < 1e-15:
                if num < 0:
                    inside = False
                    break
                continue
            t = -num / den
            if den > 0:
                t0 = max(t0, t)
            else:
                t1 = min(t1, t)
            if t0 > t1:
                inside = False
                break
        if not inside:
            current = None
            continue
        s, e = a + t0 * d, a + t1 * d
        if current is not None and t0 == 0.0 and np.allclose(current[-1], s):
            current.append(e)
        else:
            current = [s, e]
            pieces.append(current)
        if t1 < 1.0:
            current = None
    return [np.array(p) for p in pieces if len(p) >= 2]


def ray_on_wall(origin_mm, direction, snap_mm: float = 0.0) -> np.ndarray | None:
    """Where a ray (``origin_mm`` ``(3,)`` and ``direction`` ``(3,)``, wall 3D frame) meets the
    wall plane z = 0 in front of its origin: ``(2,)`` wall mm, rounded to the nearest multiple of
    ``snap_mm`` when it is > 0; ``None`` when the ray runs parallel to the wall or away from it
    (what a mouse pointed above the horizon gives)."""
    o = np.asarray(origin_mm, dtype=np.float64)
    d = np.asarray(direction, dtype=np.float64)
    if o.shape != (3,) or d.shape != (3,):
        raise ValueError(f"origin_mm and direction must be (3,), got {o.shape} and {d.shape}")
    if not (np.all(np.isfinite(o)) and np.all(np.isfinite(d))):
        raise GeometryError("the ray has NaN or inf")
    if abs(d[2]) < 1e-12:
        return None
    t = -o[2] / d[2]
    if t <= 0:
        return None
    hit = (o + t * d)[:2]
    if snap_mm > 0:
        hit = np.round(hit / snap_mm) * snap_mm
    return hit
