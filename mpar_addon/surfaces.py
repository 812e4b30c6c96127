"""Known surfaces in the room: planar polygons the projector can put content on.

Frames (millimetres throughout):

* the **room frame** (``room3d``) is the main wall's 3D frame (:mod:`mpar_addon.wall`): x right
  along the main wall, y up, z its normal into the room.  Tags without a ``surface`` lie on its
  ``z = 0`` plane, so a single-wall scene is a room with one surface.
* each :class:`Surface` has its own **content frame** (``surface3d``): x right and y up on its
  face as seen from the room, z its normal into the room; its content (overlays, tags) is in
  2D surface millimetres ``(x, y)`` on ``z = 0``.  ``room3d_from_surface3d`` is rigid (4x4).
* a device (camera, projector) is a pinhole in OpenCV's frame (:mod:`mpar_addon.rig`); its pose
  is ``device3d_from_room3d``.  A surface's points reach its pixels through the plane homography
  ``device_px_from_surface = K [r1 r2 t]`` of ``device3d_from_surface3d``.

Visibility is per pixel: :func:`surface_id_map` says, for each pixel of a device, which surface
its ray meets first (the nearest along the ray, among the surfaces whose face is turned to the
device and whose polygon the ray passes through).  Inverse depth on a plane is an affine function
of the pixel, so the nearest-surface test costs one multiply-add per pixel and surface.

Degenerate input (a polygon without area, crossing itself, points off their plane) raises
:class:`~mpar_addon.errors.GeometryError` naming the surface.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import GeometryError
from .rig import Intrinsics, rigid
from .tags import MAX_WALL_MM, TagLayout

__all__ = [
    "Surface",
    "main_wall",
    "tag_corners_room_mm",
    "device_px_from_surface",
    "surface_labels",
    "surface_id_map",
    "cast_rays",
    "landing_errors_mm",
    "PLANARITY_TOLERANCE_MM",
]

#: How far (mm) a corner given in 3D may lie off the plane through the others: a surveyed or
#: modelled face is flat to a few millimetres; more is a bent or mis-typed polygon.
PLANARITY_TOLERANCE_MM = 3.0
MIN_AREA_MM2 = 100.0  # a 1 cm x 1 cm face: anything smaller is a typo, not a projection surface
_NEAR_MM = 1.0  # polygons are clipped this far in front of a device's centre before projecting


def _vec3(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise GeometryError(f"{name} must be a finite 3-vector, got shape {np.shape(v)}")
    return a


def _segments_cross(p: np.ndarray) -> bool:
    """Whether two non-adjacent edges of the closed polygon ``p`` ``(N, 2)`` intersect."""
    n = len(p)
    a, b = p, np.roll(p, -1, axis=0)

    def orient(o, q, r):
        return (q[..., 0] - o[..., 0]) * (r[..., 1] - o[..., 1]) - (q[..., 1] - o[..., 1]) * (
            r[..., 0] - o[..., 0]
        )

    for i in range(n):
        j = np.arange(i + 2, n)
        if i == 0:
            j = j[j != n - 1]  # the last edge shares vertex 0 with the first
        if not len(j):
            continue
        d1 = orient(a[i], b[i], a[j])
        d2 = orient(a[i], b[i], b[j])
        d3 = orient(a[j], b[j], a[i][None])
        d4 = orient(a[j], b[j], b[i][None])
        if np.any((d1 * d2 < 0) & (d3 * d4 < 0)):
            return True
    return False


@dataclass(frozen=True)
class Surface:
    """A named planar polygon in the room.

    Attributes:
        name: how scenes, tags and content refer to it.
        room3d_from_surface3d: ``(4, 4)`` float64 rigid transform, surface mm -> room mm.
        polygon_mm: ``(N, 2)`` float64, N >= 3, the face's outline in surface mm (counter-
            clockwise seen from the room; any winding is accepted and made so).
        ifc_global_id: the IFC element it came from (an ``IfcWall``, ``IfcSlab``...), if any.
    """

    name: str
    room3d_from_surface3d: np.ndarray
    polygon_mm: np.ndarray
    ifc_global_id: str | None = None

    def __post_init__(self):
        if not isinstance(self.name, str) or not self.name.strip():
            raise GeometryError(f"a surface needs a non-empty name, got {self.name!r}")
        m = np.asarray(self.room3d_from_surface3d, dtype=np.float64)
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise GeometryError(
                f"surface {self.name!r}: room3d_from_surface3d must be a finite (4, 4) matrix, got {m.shape}"
            )
        r = m[:3, :3]
        if np.abs(r.T @ r - np.eye(3)).max() > 1e-6 or np.linalg.det(r) < 0 or np.any(m[3] != [0, 0, 0, 1]):
            raise GeometryError(f"surface {self.name!r}: room3d_from_surface3d is not a rigid transform")
        if np.abs(m[:3, 3]).max() > MAX_WALL_MM:
            raise GeometryError(f"surface {self.name!r}: its origin is more than {MAX_WALL_MM:g} mm away")
        p = np.asarray(self.polygon_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 2:
            raise GeometryError(f"surface {self.name!r}: polygon_mm must have shape (N, 2), got {p.shape}")
        if not np.all(np.isfinite(p)) or np.abs(p).max(initial=0) > MAX_WALL_MM:
            raise GeometryError(
                f"surface {self.name!r}: polygon_mm must be finite and within +-{MAX_WALL_MM:g} mm"
            )
        keep = np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1) > 1e-6  # repeated vertices
        p = p[keep] if keep.any() else p[:1]
        if len(p) < 3:
            raise GeometryError(
                f"surface {self.name!r}: its polygon needs at least 3 distinct corners, got {len(p)}"
            )
        if _segments_cross(p):
            raise GeometryError(f"surface {self.name!r}: its polygon crosses itself")
        area = 0.5 * float(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))
        if abs(area) < MIN_AREA_MM2:
            raise GeometryError(
                f"surface {self.name!r}: its polygon has no area ({abs(area):.3g} mm^2: corners collinear or coincident)"
            )
        if area < 0:
            p = p[::-1].copy()
        m = m.copy()
        m[:3, :3] = _orthonormal(r)
        m.flags.writeable = False
        p.flags.writeable = False
        object.__setattr__(self, "room3d_from_surface3d", m)
        object.__setattr__(self, "polygon_mm", p)

    # -- construction -------------------------------------------------------------------------

    @classmethod
    def from_frame(
        cls, name: str, origin_mm, x_axis, normal, polygon_mm, ifc_global_id: str | None = None
    ) -> Surface:
        """From the content frame's origin (room mm), its x axis and normal (room directions;
        x is made perpendicular to the normal, y = normal x x) and the polygon (surface mm)."""
        o = _vec3(origin_mm, f"surface {name!r}: origin_mm")
        n = _vec3(normal, f"surface {name!r}: normal")
        x = _vec3(x_axis, f"surface {name!r}: x_axis")
        if np.linalg.norm(n) < 1e-12:
            raise GeometryError(f"surface {name!r}: normal has zero length")
        n = n / np.linalg.norm(n)
        x = x - n * (x @ n)
        if np.linalg.norm(x) < 1e-9 * max(1.0, np.linalg.norm(x_axis)):
            raise GeometryError(f"surface {name!r}: x_axis is parallel to the normal (or zero)")
        x = x / np.linalg.norm(x)
        return cls(name, rigid(np.column_stack([x, np.cross(n, x), n]), o), polygon_mm, ifc_global_id)

    @classmethod
    def from_points3d(
        cls,
        name: str,
        points_room_mm,
        up=(0.0, 1.0, 0.0),
        ifc_global_id: str | None = None,
        tolerance_mm: float = PLANARITY_TOLERANCE_MM,
    ) -> Surface:
        """From a face's corners in room mm ``(N, 3)``, counter-clockwise seen from the room.

        The normal follows the winding (Newell's method); non-planar corners (one further than
        ``tolerance_mm`` from the best-fit plane) are refused.  The content frame: y is ``up``
        projected onto the face (for a face square to ``up``, a ceiling or floor, x is the room's
        x instead), x = y x normal, the origin the polygon's bottom-left bounding corner.
        """
        pts = np.asarray(points_room_mm, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 3:
            raise GeometryError(
                f"surface {name!r}: points_room_mm must have shape (N >= 3, 3), got {pts.shape}"
            )
        if not np.all(np.isfinite(pts)):
            raise GeometryError(f"surface {name!r}: points_room_mm contains NaN or infinite values")
        nxt = np.roll(pts, -1, axis=0)
        newell = np.array(
            [
                np.sum((pts[:, 1] - nxt[:, 1]) * (pts[:, 2] + nxt[:, 2])),
                np.sum((pts[:, 2] - nxt[:, 2]) * (pts[:, 0] + nxt[:, 0])),
                np.sum((pts[:, 0] - nxt[:, 0]) * (pts[:, 1] + nxt[:, 1])),
            ]
        )
        if np.linalg.norm(newell) < 2 * MIN_AREA_MM2:
            raise GeometryError(f"surface {name!r}: its corners enclose no area (collinear or coincident)")
        n = newell / np.linalg.norm(newell)
        centre = pts.mean(axis=0)
        off = np.abs((pts - centre) @ n)
        if off.max() > tolerance_mm:
            k = int(np.argmax(off))
            raise GeometryError(
                f"surface {name!r} is not planar: corner {k} lies {off[k]:.1f} mm off its best-fit plane "
                f"(tolerance {tolerance_mm:g} mm)"
            )
        upv = _vec3(up, "up")
        y = upv - n * (upv @ n)
        if np.linalg.norm(y) < 1e-6 * np.linalg.norm(upv):
            x = np.array([1.0, 0.0, 0.0]) - n * n[0]
            if np.linalg.norm(x) < 1e-6:
                x = np.array([0.0, 0.0, 1.0]) - n * n[2]
            x /= np.linalg.norm(x)
        else:
            y /= np.linalg.norm(y)
            x = np.cross(y, n)
        y = np.cross(n, x)
        local = (pts - centre) @ np.column_stack([x, y])
        lo = local.min(axis=0)
        origin = centre + x * lo[0] + y * lo[1] + n * float(np.mean((pts - centre) @ n))
        return cls.from_frame(name, origin, x, n, local - lo, ifc_global_id)

    # -- geometry -----------------------------------------------------------------------------

    @property
    def normal_room(self) -> np.ndarray:
        """``(3,)`` unit normal into the room, room frame."""
        return self.room3d_from_surface3d[:3, 2].copy()

    @property
    def origin_room_mm(self) -> np.ndarray:
        return self.room3d_from_surface3d[:3, 3].copy()

    def to_room_mm(self, points_mm) -> np.ndarray:
        """``(N, 2)`` surface mm (or ``(N, 3)`` with z off the face) -> ``(N, 3)`` room mm."""
        p = np.asarray(points_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise GeometryError(f"points_mm must have shape (N, 2) or (N, 3), got {p.shape}")
        if p.shape[1] == 2:
            p = np.hstack([p, np.zeros((len(p), 1))])
        m = self.room3d_from_surface3d
        return p @ m[:3, :3].T + m[:3, 3]

    def to_surface_mm(self, points_room_mm) -> np.ndarray:
        """``(N, 3)`` room mm -> ``(N, 3)`` surface mm (x, y on the face, z off it)."""
        p = np.asarray(points_room_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise GeometryError(f"points_room_mm must have shape (N, 3), got {p.shape}")
        m = self.room3d_from_surface3d
        return (p - m[:3, 3]) @ m[:3, :3]

    def polygon_room_mm(self) -> np.ndarray:
        """``(N, 3)`` the outline in room mm."""
        return self.to_room_mm(self.polygon_mm)

    def contains(self, points_mm) -> np.ndarray:
        """``(N,)`` bool: surface-mm points ``(N, 2)`` inside (or on) the polygon."""
        p = np.asarray(points_mm, dtype=np.float64).reshape(-1, 2)
        poly = self.polygon_mm
        inside = np.zeros(len(p), bool)
        x, y = p[:, 0], p[:, 1]
        for (x0, y0), (x1, y1) in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            crosses = (y0 > y) != (y1 > y)
            with np.errstate(divide="ignore", invalid="ignore"):
                xc = x0 + (y - y0) * (x1 - x0) / (y1 - y0)
            inside ^= crosses & (x < xc)
        return inside

    # -- files --------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        m = self.room3d_from_surface3d
        d = {
            "name": self.name,
            "origin_mm": m[:3, 3].tolist(),
            "x_axis": m[:3, 0].tolist(),
            "normal": m[:3, 2].tolist(),
            "polygon_mm": self.polygon_mm.tolist(),
        }
        if self.ifc_global_id:
            d["ifc_global_id"] = self.ifc_global_id
        return d

    @classmethod
    def from_dict(cls, d: Mapping) -> Surface:
        """The inverse of :meth:`to_dict`; without ``origin_mm`` / ``x_axis`` / ``normal`` the
        surface is on the main wall (:func:`main_wall`)."""
        name = str(d.get("name", ""))
        if "polygon_mm" not in d:
            raise GeometryError(f"surface {name!r}: missing 'polygon_mm'")
        frame_keys = [k for k in ("origin_mm", "x_axis", "normal") if k in d]
        if not frame_keys:
            return main_wall(name, d["polygon_mm"], d.get("ifc_global_id"))
        if len(frame_keys) != 3:
            missing = sorted({"origin_mm", "x_axis", "normal"} - set(frame_keys))
            raise GeometryError(
                f"surface {name!r}: its frame needs origin_mm, x_axis and normal (missing {', '.join(missing)})"
            )
        return cls.from_frame(
            name, d["origin_mm"], d["x_axis"], d["normal"], d["polygon_mm"], d.get("ifc_global_id")
        )


def _orthonormal(r: np.ndarray) -> np.ndarray:
    u, _, vt = np.linalg.svd(r)
    return u @ vt


def main_wall(name: str, polygon_mm, ifc_global_id: str | None = None) -> Surface:
    """The main wall as a surface: its content frame is the room frame."""
    return Surface(name, np.eye(4), polygon_mm, ifc_global_id)


def tag_corners_room_mm(layout: TagLayout, surfaces: Sequence[Surface] = ()) -> dict[int, np.ndarray]:
    """``{tag id: (4, 3) corners in room mm}``: each tag's corners (OpenCV order) on its surface.

    A tag without ``surface`` lies on the main wall (the room frame's ``z = 0``); one naming a
    surface that is not in ``surfaces`` raises ``GeometryError``.
    """
    by_name = {s.name: s for s in surfaces}
    out = {}
    for t in layout.tags:
        c = t.corners_mm()
        if not t.surface:
            out[t.id] = np.hstack([c, np.zeros((4, 1))])
            continue
        s = by_name.get(t.surface)
        if s is None:
            known = ", ".join(sorted(by_name)) or "none"
            raise GeometryError(
                f"tag {t.id} lies on surface {t.surface!r}, which the scene does not list (known: {known})"
            )
        out[t.id] = s.to_room_mm(c)
    return out


def _device_from_surface(device3d_from_room3d: np.ndarray, surface: Surface) -> np.ndarray:
    m = np.asarray(device3d_from_room3d, dtype=np.float64)
    if m.shape != (4, 4) or not np.all(np.isfinite(m)):
        raise GeometryError(f"device3d_from_room3d must be a finite (4, 4) matrix, got {m.shape}")
    return m @ surface.room3d_from_surface3d


def device_px_from_surface(
    intrinsics: Intrinsics, device3d_from_room3d: np.ndarray, surface: Surface
) -> np.ndarray:
    """``(3, 3)`` homography surface mm -> device pixels, ``K [r1 r2 t]`` scaled by a positive
    number only, so its third row is a positive multiple of depth: ``w > 0`` exactly where the
    surface's plane lies in front of the device (what drawing code clips on).  Not normalised to
    ``H[2, 2] == 1``: the surface's origin may lie on the device's focal plane."""
    m = _device_from_surface(device3d_from_room3d, surface)
    h = intrinsics.K @ np.column_stack([m[:3, 0], m[:3, 1], m[:3, 3]])
    return h / np.abs(h).max()


def _clip_near(points: np.ndarray, near: float) -> np.ndarray:
    """Sutherland-Hodgman: the closed 3D polygon ``(N, 3)`` (device frame) where ``z >= near``."""
    out = []
    n = len(points)
    for i in range(n):
        a, b = points[i - 1], points[i]
        ain, bin_ = a[2] >= near, b[2] >= near
        if ain != bin_:
            t = (near - a[2]) / (b[2] - a[2])
            out.append(a + t * (b - a))
        if bin_:
            out.append(b)
    return np.array(out).reshape(-1, 3)


def _clip_rect(poly: np.ndarray, x0: float, y0: float, x1: float, y1: float) -> np.ndarray:
    for axis, bound, keep_less in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        if not len(poly):
            break
        out = []
        for i in range(len(poly)):
            a, b = poly[i - 1], poly[i]
            ain = a[axis] <= bound if keep_less else a[axis] >= bound
            bin_ = b[axis] <= bound if keep_less else b[axis] >= bound
            if ain != bin_:
                t = (bound - a[axis]) / (b[axis] - a[axis])
                out.append(a + t * (b - a))
            if bin_:
                out.append(b)
        poly = np.array(out).reshape(-1, 2)
    return poly


def _polygon_px_fixed(k: np.ndarray, size: tuple[int, int], poly_device_mm: np.ndarray) -> np.ndarray | None:
    """The polygon's image as fillPoly's 4-bit fixed-point ``(K, 1, 2)`` int32 points (clipped to
    just in front of the device and to a generous box around the picture), or ``None``."""
    w, h = size
    front = _clip_near(poly_device_mm, _NEAR_MM)
    if len(front) < 3:
        return None
    px = front[:, :2] / front[:, 2:] * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]
    px = _clip_rect(px, -2.0 * w, -2.0 * h, 3.0 * w, 3.0 * h)  # keeps fixed-point drawing in range
    if len(px) < 3:
        return None
    return np.round(px * 16).astype(np.int32).reshape(-1, 1, 2)


MAX_SURFACES = 254  # labels are uint8, 0 = no surface


def surface_labels(
    intrinsics: Intrinsics,
    device3d_from_room3d: np.ndarray,
    surfaces: Sequence[Surface],
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """``(H, W)`` uint8: for each pixel (centre) of the device, 1 + the index into ``surfaces`` of
    the surface its ray meets first, 0 where it meets none.

    A surface counts where its face is turned to the device (the device on its normal's side:
    back faces get nothing) and the ray passes inside its polygon in front of the device; where
    several polygons' images overlap, the nearest along the ray wins (inverse depth is affine in
    the pixel, so only the overlap's box is tested).  ``size``: ``(W, H)`` (default: the
    intrinsics' image size; another one for a scaled ``K``).
    """
    if len(surfaces) > MAX_SURFACES:
        raise GeometryError(f"at most {MAX_SURFACES} surfaces, got {len(surfaces)}")
    w, h = size or intrinsics.size
    k = intrinsics.K
    k_inv = np.linalg.inv(k)
    labels = np.zeros((h, w), np.uint8)
    count = np.zeros((h, w), np.uint8)
    drawn = []  # (label, fixed-point polygon, inverse-depth plane (a, b, e))
    for i, s in enumerate(surfaces):
        m = _device_from_surface(device3d_from_room3d, s)
        n, p0 = m[:3, 2], m[:3, 3]
        c = float(n @ p0)
        if c >= -1e-9:  # the device is behind the face (or in its plane)
            continue
        pts = _polygon_px_fixed(k, (w, h), s.polygon_mm @ m[:3, :2].T + m[:3, 3])
        if pts is None:
            continue
        cv2.fillPoly(labels, [pts], i + 1, cv2.LINE_8, 4)
        if len(surfaces) > 1:
            mask = np.zeros((h, w), np.uint8)
            cv2.fillPoly(mask, [pts], 1, cv2.LINE_8, 4)
            cv2.add(count, mask, dst=count)
        drawn.append((i + 1, pts, (n @ k_inv) / c))  # inverse depth = a u + b v + e
    if len(drawn) < 2:
        return labels
    overlap = cv2.compare(count, 1, cv2.CMP_GT)
    nz = cv2.findNonZero(overlap)
    if nz is None:
        return labels
    x0, y0, bw, bh = cv2.boundingRect(nz)
    u = np.arange(x0, x0 + bw, dtype=np.float64)[None, :]
    v = np.arange(y0, y0 + bh, dtype=np.float64)[:, None]
    best = np.zeros((bh, bw))
    win_label = np.zeros((bh, bw), np.uint8)
    shift = np.array([x0 * 16, y0 * 16], np.int32)
    for label, pts, (a, b, e) in drawn:
        mask = np.zeros((bh, bw), np.uint8)
        cv2.fillPoly(mask, [pts - shift], 1, cv2.LINE_8, 4)
        inv_z = a * u + b * v + e
        win = (mask > 0) & (inv_z > best)
        best[win] = inv_z[win]
        win_label[win] = label
    roi = labels[y0 : y0 + bh, x0 : x0 + bw]
    sel = overlap[y0 : y0 + bh, x0 : x0 + bw] > 0
    roi[sel] = win_label[sel]
    return labels


def surface_id_map(
    intrinsics: Intrinsics,
    device3d_from_room3d: np.ndarray,
    surfaces: Sequence[Surface],
    size: tuple[int, int] | None = None,
) -> np.ndarray:
    """``(H, W)`` int16: the index into ``surfaces`` of the surface each pixel's ray meets first,
    -1 where it meets none (:func:`surface_labels` minus one)."""
    return surface_labels(intrinsics, device3d_from_room3d, surfaces, size).astype(np.int16) - 1


def cast_rays(
    intrinsics: Intrinsics, device3d_from_room3d: np.ndarray, surfaces: Sequence[Surface], pixels
) -> tuple[np.ndarray, np.ndarray]:
    """Where the rays through ``pixels`` ``(N, 2)`` meet the surfaces first.

    Returns ``(index (N,) int, points_room_mm (N, 3))``: the index into ``surfaces`` (-1 and NaN
    where a ray meets none) and the hit point, by the rules of :func:`surface_id_map` (exact, not
    at pixel centres).
    """
    px = np.asarray(pixels, dtype=np.float64)
    if px.ndim != 2 or px.shape[1] != 2:
        raise GeometryError(f"pixels must have shape (N, 2), got {px.shape}")
    m = np.asarray(device3d_from_room3d, dtype=np.float64)
    room_from_device = np.linalg.inv(m)
    rays_dev = np.hstack([px, np.ones((len(px), 1))]) @ np.linalg.inv(intrinsics.K).T  # z = 1
    centre = room_from_device[:3, 3]
    rays = rays_dev @ room_from_device[:3, :3].T
    best_t = np.full(len(px), np.inf)
    idx = np.full(len(px), -1)
    for i, s in enumerate(surfaces):
        n, p0 = s.normal_room, s.origin_room_mm
        if float(n @ (centre - p0)) <= 1e-9:
            continue  # back face
        denom = rays @ n
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((p0 - centre) @ n) / denom
        ok = np.isfinite(t) & (t > 0) & (t < best_t)
        if not ok.any():
            continue
        hit = centre + t[ok, None] * rays[ok]
        inside = s.contains(s.to_surface_mm(hit)[:, :2])
        sel = np.flatnonzero(ok)[inside]
        best_t[sel] = t[sel]
        idx[sel] = i
    pts = np.full((len(px), 3), np.nan)
    hit = idx >= 0
    pts[hit] = centre + best_t[hit, None] * rays[hit]
    return idx, pts


def landing_errors_mm(
    est_projector: Intrinsics,
    est_projector3d_from_room3d: np.ndarray,
    true_projector: Intrinsics,
    true_projector3d_from_room3d: np.ndarray,
    surfaces: Sequence[Surface],
    surface: Surface,
    points_mm,
) -> np.ndarray:
    """``(N,)`` mm: how far from where it belongs the light meant for ``points_mm`` ``(N, 2)`` (on
    ``surface``) lands, as a person at the wall sees it.

    The estimate draws a point at the projector pixel its model gives; the true projector's ray
    through that pixel lands on the first true surface it meets; the error is the 3D distance
    between that landing point and the point itself (NaN where the ray meets no surface).
    """
    p = np.asarray(points_mm, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2:
        raise GeometryError(f"points_mm must have shape (N, 2), got {p.shape}")
    target = surface.to_room_mm(p)
    dev = (
        target @ np.asarray(est_projector3d_from_room3d)[:3, :3].T
        + np.asarray(est_projector3d_from_room3d)[:3, 3]
    )
    with np.errstate(divide="ignore", invalid="ignore"):
        px = dev[:, :2] / dev[:, 2:] * [est_projector.fx, est_projector.fy] + [
            est_projector.cx,
            est_projector.cy,
        ]
    px[dev[:, 2] <= 0] = np.nan
    ok = np.all(np.isfinite(px), axis=1)
    err = np.full(len(p), np.nan)
    if ok.any():
        _, landed = cast_rays(true_projector, true_projector3d_from_room3d, surfaces, px[ok])
        err[ok] = np.linalg.norm(landed - target[ok], axis=1)
    return err


def grid_on_surface(surface: Surface, step_mm: float) -> np.ndarray:
    """``(N, 2)`` surface mm: a regular grid over the polygon (points inside it)."""
    if not (math.isfinite(step_mm) and step_mm > 0):
        raise GeometryError(f"step_mm must be a positive number, got {step_mm}")
    lo, hi = surface.polygon_mm.min(axis=0), surface.polygon_mm.max(axis=0)
    gx, gy = np.meshgrid(np.arange(lo[0], hi[0] + 1e-9, step_mm), np.arange(lo[1], hi[1] + 1e-9, step_mm))
    pts = np.column_stack([gx.ravel(), gy.ravel()])
    return pts[surface.contains(pts)]
