"""Silhouettes of BIM elements on the wall: per-element outline polygons in wall mm.

Orthographic (paper §3.2) or through the observer's eye (§3.3, equation 4; the projection and its
frames are :mod:`mpar_addon.bim.projection`), from a :class:`~mpar_addon.bim.wall_scene.WallScene`.
A closed convex element (a straight pipe, duct or conduit) is exact: the convex hull of its
projected vertices.  Any other is rasterised (union of its projected triangles at
``resolution_mm``, front faces only when the mesh is closed) and traced back with
``cv2.findContours``: exact to half a raster cell (1 mm at the default 2 mm), well below a
projector pixel at 1.5-2.5 m.

Edge cases (never NaN): points at or behind the eye's depth (z >= ez - near_mm) are clipped away
(triangles are cut at that plane, never projected through infinity); elements entirely in front
of the face (z > 0 everywhere) are excluded with the reason ``"in front of the wall face"``
unless asked for.  The live path, straight into projector pixels, is
:class:`mpar_addon.bim.outline_renderer.OutlineRenderer`.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import GeometryError
from .model import ElementInfo
from .projection import check_eye
from .wall_scene import WallScene

__all__ = ["ElementOutline", "SilhouetteSet", "silhouettes", "outline_distance_mm"]

_SHIFT = 4
_ONE = 1 << _SHIFT
_MAX_CELLS = 2048  # raster cells along an element's longer side, at most (see silhouettes())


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
