"""Overlay content in wall millimetres, drawn straight into projector pixels.

An :class:`Overlay` is a list of primitives placed on the wall (frame conventions in
:mod:`mpar_addon.geometry`: wall mm, x right, y up).  :func:`draw_overlay` maps every vertex
through ``projector_from_wall`` (equation 3) and draws with OpenCV at sub-pixel precision, which
is sharper and cheaper than rasterising on the wall and warping the raster.  Raster images placed
on the wall are warped with ``cv2.warpPerspective`` over their bounding box only.

Images are OpenCV's BGR ``uint8`` ``(H, W, 3)``.  Colours in files are ``"#rrggbb"`` strings (RGB,
as people write them); in memory they are BGR tuples.  Line widths and text heights are given in
wall millimetres, so content keeps its physical size when the projector moves closer or away.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, GeometryError
from .fileio import read_json, read_limited
from .geometry import apply_homography, as_points2
from .schema import Bool, Either, Int, List, Num, Obj, Rule, Str, check, nullable
from .tags import MAX_WALL_MM

_SHIFT = 4  # cv2 drawing with 4 fractional bits: 1/16 px vertex precision
_W_EPS = 1e-6


def parse_color(value) -> tuple[int, int, int]:
    """``"#rrggbb"`` or ``[r, g, b]`` (0-255) -> BGR tuple."""
    if isinstance(value, str):
        s = value.strip().lstrip("#")
        if len(s) != 6:
            raise ConfigError(f"colour {value!r} is not of the form #rrggbb")
        try:
            r, g, b = (int(s[i : i + 2], 16) for i in (0, 2, 4))
        except ValueError:
            raise ConfigError(f"colour {value!r} is not of the form #rrggbb") from None
    else:
        try:
            r, g, b = (int(c) for c in value)
        except (TypeError, ValueError):
            raise ConfigError(f"colour {value!r} is neither #rrggbb nor [r, g, b]") from None
    if not all(0 <= c <= 255 for c in (r, g, b)):
        raise ConfigError(f"colour {value!r} has a component outside 0..255")
    return (b, g, r)


def color_hex(bgr: tuple[int, int, int]) -> str:
    b, g, r = bgr
    return f"#{r:02x}{g:02x}{b:02x}"


@dataclass
class Polyline:
    """An open (or ``closed``) line through ``points_mm`` ``(N, 2)`` on the wall."""

    points_mm: np.ndarray
    color: tuple[int, int, int] = (255, 255, 255)
    width_mm: float = 4.0
    closed: bool = False
    dashed: bool = False
    layer: str = ""

    def __post_init__(self):
        self.points_mm = as_points2(self.points_mm, "polyline points_mm", 2)


@dataclass
class Polygon:
    """A filled polygon (optionally outlined) with vertices ``points_mm`` ``(N, 2)``."""

    points_mm: np.ndarray
    color: tuple[int, int, int] = (255, 255, 255)
    outline: tuple[int, int, int] | None = None
    outline_width_mm: float = 2.0
    layer: str = ""

    def __post_init__(self):
        self.points_mm = as_points2(self.points_mm, "polygon points_mm", 3)


@dataclass
class Text:
    """A label whose baseline starts at ``anchor_mm`` (2,), letters ``height_mm`` tall."""

    text: str
    anchor_mm: np.ndarray
    height_mm: float = 30.0
    color: tuple[int, int, int] = (255, 255, 255)
    layer: str = ""

    def __post_init__(self):
        self.anchor_mm = as_points2(np.reshape(self.anchor_mm, (1, 2)), "text anchor_mm")[0]


@dataclass
class Raster:
    """An image (BGR uint8) placed on the wall rectangle ``[x0, y0, x1, y1]`` mm (y up).

    Black pixels of the image stay dark (no light), so a raster on black is a free-form overlay.
    """

    image: np.ndarray
    rect_mm: tuple[float, float, float, float]
    layer: str = ""

    def __post_init__(self):
        img = np.asarray(self.image)
        if img.ndim == 2:
            img = cv2.cvtColor(img, cv2.COLOR_GRAY2BGR)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8 or img.size == 0:
            raise ConfigError(f"raster image must be (H, W, 3) uint8, got {img.shape} {img.dtype}")
        x0, y0, x1, y1 = (float(v) for v in self.rect_mm)
        if not (x1 > x0 and y1 > y0) or not all(map(math.isfinite, (x0, y0, x1, y1))):
            raise ConfigError(f"raster rect_mm {self.rect_mm} must be [x0, y0, x1, y1] with x1 > x0, y1 > y0")
        self.image = img
        self.rect_mm = (x0, y0, x1, y1)

    def wall_from_image(self) -> np.ndarray:
        """3x3: image pixels (OpenCV, y down) -> wall mm (y up)."""
        h, w = self.image.shape[:2]
        x0, y0, x1, y1 = self.rect_mm
        sx, sy = (x1 - x0) / w, (y1 - y0) / h
        # pixel centre i maps to x0 + (i + 0.5) * sx; image row 0 is the top edge (y1).
        return np.array([[sx, 0, x0 + 0.5 * sx], [0, -sy, y1 - 0.5 * sy], [0, 0, 1.0]])


Primitive = Polyline | Polygon | Text | Raster


@dataclass
class Overlay:
    """Everything drawn on the wall; ``primitives`` in draw order, optional legend entries."""

    primitives: list = field(default_factory=list)
    name: str = ""

    def extend(self, other: Overlay) -> Overlay:
        return Overlay(self.primitives + other.primitives, self.name or other.name)

    def bounds_mm(self) -> np.ndarray | None:
        """``[[xmin, ymin], [xmax, ymax]]`` of all content, or ``None`` when empty."""
        pts = []
        for p in self.primitives:
            if isinstance(p, (Polyline, Polygon)):
                pts.append(p.points_mm)
            elif isinstance(p, Text):
                pts.append(p.anchor_mm[None])
            elif isinstance(p, Raster):
                x0, y0, x1, y1 = p.rect_mm
                pts.append(np.array([[x0, y0], [x1, y1]]))
        if not pts:
            return None
        allp = np.vstack(pts)
        return np.array([allp.min(axis=0), allp.max(axis=0)])


# ---------------------------------------------------------------------------------------------
# Drawing


def _local_scale_px_per_mm(projector_from_wall: np.ndarray, at_mm: np.ndarray) -> float:
    """sqrt(|det J|) of the homography at a wall point: projector px per wall mm there."""
    m = projector_from_wall
    x, y = float(at_mm[0]), float(at_mm[1])
    w = m[2, 0] * x + m[2, 1] * y + m[2, 2]
    if abs(w) < _W_EPS:
        return 0.0
    u = (m[0, 0] * x + m[0, 1] * y + m[0, 2]) / w
    v = (m[1, 0] * x + m[1, 1] * y + m[1, 2]) / w
    j = np.array(
        [
            [(m[0, 0] - u * m[2, 0]) / w, (m[0, 1] - u * m[2, 1]) / w],
            [(m[1, 0] - v * m[2, 0]) / w, (m[1, 1] - v * m[2, 1]) / w],
        ]
    )
    return float(math.sqrt(abs(np.linalg.det(j))))


def _clip_to_front(points_mm: np.ndarray, projector_from_wall: np.ndarray, closed: bool) -> list[np.ndarray]:
    """Split a polyline into runs lying where the homography's w > 0 (in front of the projector)."""
    w_row = projector_from_wall[2]
    w = points_mm @ w_row[:2] + w_row[2]
    if np.all(w > _W_EPS):
        return [points_mm]
    pts = np.vstack([points_mm, points_mm[:1]]) if closed else points_mm
    w = pts @ w_row[:2] + w_row[2]
    runs, cur = [], []
    for i in range(len(pts)):
        if w[i] > _W_EPS:
            cur.append(pts[i])
        if i + 1 < len(pts) and (w[i] > _W_EPS) != (w[i + 1] > _W_EPS):
            t = (2 * _W_EPS - w[i]) / (w[i + 1] - w[i])
            cut = pts[i] + t * (pts[i + 1] - pts[i])
            cur.append(cut)
            if w[i] > _W_EPS:
                runs.append(np.array(cur))
                cur = []
    if cur:
        runs.append(np.array(cur))
    return [r for r in runs if len(r) >= 2]


def _to_fixed(points_px: np.ndarray) -> np.ndarray | None:
    if len(points_px) == 0 or not np.all(np.isfinite(points_px)):
        return None
    return np.round(points_px * (1 << _SHIFT)).astype(np.int32).reshape(-1, 1, 2)


def _clip_rect(w: int, h: int) -> tuple[float, float, float, float]:
    """A generous box around a ``w`` x ``h`` picture: drawing is clipped to it so vertices near
    the horizon (mapped very far away) keep their direction and fit OpenCV's fixed-point
    coordinates."""
    return (-float(w), -float(h), 2.0 * w, 2.0 * h)


def _clip_polyline_px(points: np.ndarray, rect) -> list[np.ndarray]:
    """Liang-Barsky clipping of a pixel polyline to ``rect``; returns the visible runs."""
    x0, y0, x1, y1 = rect
    if np.all((points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1)):
        return [points]  # the usual case: nothing to clip
    runs: list[np.ndarray] = []
    cur: list[np.ndarray] = []
    for a, b in zip(points[:-1], points[1:], strict=False):
        d = b - a
        t0, t1, ok = 0.0, 1.0, True
        for p, q in ((-d[0], a[0] - x0), (d[0], x1 - a[0]), (-d[1], a[1] - y0), (d[1], y1 - a[1])):
            if p == 0:
                if q < 0:
                    ok = False
                    break
                continue
            r = q / p
            if p < 0:
                t0 = max(t0, r)
            else:
                t1 = min(t1, r)
            if t0 > t1:
                ok = False
                break
        if not ok:
            if len(cur) >= 2:
                runs.append(np.array(cur))
            cur = []
            continue
        pa, pb = a + t0 * d, a + t1 * d
        if cur and (t0 > 0 or np.any(np.abs(cur[-1] - pa) > 1e-9)):
            if len(cur) >= 2:
                runs.append(np.array(cur))
            cur = []
        if not cur:
            cur = [pa]
        cur.append(pb)
        if t1 < 1:
            runs.append(np.array(cur))
            cur = []
    if len(cur) >= 2:
        runs.append(np.array(cur))
    return runs


def _clip_polygon_px(points: np.ndarray, rect) -> np.ndarray:
    """Sutherland-Hodgman clipping of a pixel polygon to ``rect``."""
    x0, y0, x1, y1 = rect
    if np.all((points[:, 0] >= x0) & (points[:, 0] <= x1) & (points[:, 1] >= y0) & (points[:, 1] <= y1)):
        return points
    poly = [p for p in points]
    for axis, bound, keep_less in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        if not poly:
            break
        out = []
        for i, cur in enumerate(poly):
            prev = poly[i - 1]
            cin = cur[axis] <= bound if keep_less else cur[axis] >= bound
            pin = prev[axis] <= bound if keep_less else prev[axis] >= bound
            if cin != pin:
                t = (bound - prev[axis]) / (cur[axis] - prev[axis])
                out.append(prev + t * (cur - prev))
            if cin:
                out.append(cur)
        poly = out
    return np.array(poly).reshape(-1, 2)


def _dash(points: np.ndarray, dash_px: float) -> np.ndarray:
    """Dashes of about ``dash_px`` along the polyline, as ``(K, 2, 2)`` 2-point pieces (vectorised)."""
    a, b = points[:-1], points[1:]
    n = np.maximum(1, (np.linalg.norm(b - a, axis=1) / dash_px).astype(int))
    seg = np.repeat(np.arange(len(a)), (n + 1) // 2)
    k = np.concatenate([np.arange(0, m, 2) for m in n]) if len(n) else np.zeros(0, int)
    t0 = (k / n[seg])[:, None]
    t1 = (np.minimum(k + 1, n[seg]) / n[seg])[:, None]
    d = b[seg] - a[seg]
    return np.stack([a[seg] + t0 * d, a[seg] + t1 * d], axis=1)


@dataclass
class DrawOp:
    """One primitive compiled into projector pixels: what :func:`rasterize` draws, and what a
    client that rasterises itself (the http sink's vector page) receives.

    ``kind``:

    * ``"polyline"``: ``paths_px`` pieces (float ``(K, 2)`` projector px), ``closed`` or open,
      ``thickness_px`` wide, round joins and caps; ``dashed``: every piece is one 2-point dash,
      drawn as a filled rectangle (butt caps);
    * ``"polygon"``: ``paths_px[0]`` the filled ring, outlined in ``outline`` (``outline_px``)
      when set;
    * ``"text"``: ``text`` with its baseline's left end at ``org_px``, OpenCV's Hershey simplex
      font at ``font_scale`` / ``thickness_px`` (``height_px`` is the letters' height);
    * ``"raster"``: ``patch`` (BGR) and its coverage ``alpha`` (0..255), already warped, with the
      top-left at ``bbox[:2]``.

    ``bbox`` is ``(x0, y0, x1, y1)``, integer pixels on the canvas, exclusive end (what the op may
    touch).
    """

    kind: str
    color: tuple[int, int, int]
    bbox: tuple[int, int, int, int]
    paths_px: list = field(default_factory=list)
    closed: bool = False
    thickness_px: int = 1
    dashed: bool = False
    outline: tuple[int, int, int] | None = None
    outline_px: int = 1
    text: str = ""
    org_px: tuple[int, int] = (0, 0)
    font_scale: float = 0.0
    height_px: float = 0.0
    patch: np.ndarray | None = None
    alpha: np.ndarray | None = None


def compile_overlay(overlay: Overlay, projector_from_wall: np.ndarray, size: tuple[int, int]) -> list[DrawOp]:
    """Map ``overlay`` (wall mm) through ``projector_from_wall`` into draw operations in the
    pixels of a ``size = (width, height)`` projector frame (clipped; off-frame content dropped)."""
    m = np.asarray(projector_from_wall, dtype=np.float64)
    if m.shape != (3, 3) or not np.all(np.isfinite(m)):
        raise GeometryError(f"projector_from_wall must be a finite (3, 3) matrix, got {m.shape}")
    w, h = int(size[0]), int(size[1])
    view = _view_box_mm(m, w, h)
    ops: list[DrawOp] = []
    for prim in overlay.primitives:
        if view is not None:
            b = _prim_box_mm(prim)
            if b is not None and (b[0] > view[2] or b[2] < view[0] or b[1] > view[3] or b[3] < view[1]):
                continue  # wholly outside the picture
        if isinstance(prim, Raster):
            op = _compile_raster(prim, m, w, h)
        elif isinstance(prim, Polygon):
            op = _compile_polygon(prim, m, w, h)
        elif isinstance(prim, Polyline):
            op = _compile_polyline(prim, m, w, h)
        elif isinstance(prim, Text):
            op = _compile_text(prim, m, w, h)
        else:
            op = None
        if op is not None:
            ops.append(op)
    return ops


def _view_box_mm(m: np.ndarray, w: int, h: int) -> tuple[float, float, float, float] | None:
    """The wall-mm box holding everything the picture shows, or ``None`` when the picture sees
    the wall's horizon (then nothing is culled)."""
    corners = np.array([[-1, -1], [w + 1, -1], [w + 1, h + 1], [-1, h + 1]], float)
    try:
        wall_from_projector = np.linalg.inv(m)
    except np.linalg.LinAlgError:
        return None
    hom = corners @ wall_from_projector[:, :2].T + wall_from_projector[:, 2]
    wz = hom[:, 2]
    if not np.all(np.isfinite(hom)) or not (np.all(wz > 1e-12) or np.all(wz < -1e-12)):
        return None
    # w is affine over the picture, so one sign at its four corners means no point of it maps to
    # infinity: the picture then maps onto a bounded convex quad of the wall
    pts = hom[:, :2] / hom[:, 2:]
    lo, hi = pts.min(axis=0), pts.max(axis=0)
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def _prim_box_mm(prim) -> tuple[float, float, float, float] | None:
    """A primitive's wall-mm bounding box (cached on it; generous for text), or ``None``."""
    cached = prim.__dict__.get("_box_mm")
    key = id(getattr(prim, "points_mm", None) if not isinstance(prim, Text) else prim.anchor_mm)
    if cached is not None and cached[0] == key:
        return cached[1]
    if isinstance(prim, Polyline):
        pad = prim.width_mm
        lo, hi = prim.points_mm.min(axis=0) - pad, prim.points_mm.max(axis=0) + pad
    elif isinstance(prim, Polygon):
        pad = prim.outline_width_mm if prim.outline is not None else 0.0
        lo, hi = prim.points_mm.min(axis=0) - pad, prim.points_mm.max(axis=0) + pad
    elif isinstance(prim, Text):
        hgt = prim.height_mm
        lo = prim.anchor_mm - np.array([hgt, 2 * hgt])
        hi = prim.anchor_mm + np.array([(len(prim.text) + 1) * hgt * 1.5, 2 * hgt])
    elif isinstance(prim, Raster):
        x0, y0, x1, y1 = prim.rect_mm
        lo, hi = np.array([x0, y0]), np.array([x1, y1])
    else:
        return None
    box = (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))
    prim.__dict__["_box_mm"] = (key, box)
    return box


def _check_canvas(canvas: np.ndarray) -> None:
    if (
        not isinstance(canvas, np.ndarray)
        or canvas.ndim != 3
        or canvas.shape[2] != 3
        or canvas.dtype != np.uint8
    ):
        raise GeometryError(
            f"canvas must be (H, W, 3) uint8, got {getattr(canvas, 'shape', None)} {getattr(canvas, 'dtype', None)}"
        )


def rasterize(ops: list[DrawOp], canvas: np.ndarray) -> np.ndarray:
    """Draw compiled operations onto ``canvas`` (BGR uint8, projector pixels) in place."""
    _check_canvas(canvas)
    for op in ops:
        if op.kind == "polyline" and op.dashed:
            # dashes as filled rectangles: several times cheaper than thick anti-aliased line
            # pieces with round caps, and crisper
            seg = np.asarray(op.paths_px, dtype=np.float64).reshape(-1, 2, 2)
            d = seg[:, 1] - seg[:, 0]
            n = np.stack([-d[:, 1], d[:, 0]], axis=1)
            n *= (0.5 * op.thickness_px) / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)
            quads = np.stack([seg[:, 0] + n, seg[:, 1] + n, seg[:, 1] - n, seg[:, 0] - n], axis=1)
            fixed = np.round(quads * (1 << _SHIFT)).astype(np.int32)
            for q in fixed:  # one call each: fillPoly on many polygons leaves their overlaps unfilled
                cv2.fillConvexPoly(canvas, q, op.color, cv2.LINE_AA, _SHIFT)
        elif op.kind == "polyline":
            fixed = [f for f in (_to_fixed(p) for p in op.paths_px) if f is not None]
            if fixed:
                cv2.polylines(canvas, fixed, op.closed, op.color, op.thickness_px, cv2.LINE_AA, _SHIFT)
        elif op.kind == "polygon":
            fixed = _to_fixed(op.paths_px[0])
            cv2.fillPoly(canvas, [fixed], op.color, cv2.LINE_AA, _SHIFT)
            if op.outline is not None:
                cv2.polylines(canvas, [fixed], True, op.outline, op.outline_px, cv2.LINE_AA, _SHIFT)
        elif op.kind == "text":
            cv2.putText(
                canvas, op.text, op.org_px, _FONT, op.font_scale, op.color, op.thickness_px, cv2.LINE_AA
            )
        elif op.kind == "raster":
            x0, y0, x1, y1 = op.bbox
            roi = canvas[y0:y1, x0:x1]
            a3 = cv2.merge([op.alpha, op.alpha, op.alpha])  # blend in C: 3x faster than numpy
            roi[:] = cv2.add(
                cv2.multiply(op.patch, a3, scale=1 / 255),
                cv2.multiply(roi, cv2.bitwise_not(a3), scale=1 / 255),
            )
    return canvas


def draw_overlay(overlay: Overlay, projector_from_wall: np.ndarray, canvas: np.ndarray) -> np.ndarray:
    """Draw ``overlay`` onto ``canvas`` (BGR uint8, projector pixels) in place and return it."""
    _check_canvas(canvas)
    return rasterize(
        compile_overlay(overlay, projector_from_wall, (canvas.shape[1], canvas.shape[0])), canvas
    )


def _bbox(points: np.ndarray, pad: float, w: int, h: int) -> tuple[int, int, int, int] | None:
    lo = np.floor(points.min(axis=0) - pad).astype(int)
    hi = np.ceil(points.max(axis=0) + pad).astype(int) + 1
    x0, y0, x1, y1 = max(lo[0], 0), max(lo[1], 0), min(hi[0], w), min(hi[1], h)
    return None if x1 <= x0 or y1 <= y0 else (int(x0), int(y0), int(x1), int(y1))


def _compile_polyline(prim: Polyline, m: np.ndarray, w: int, h: int) -> DrawOp | None:
    centre = prim.points_mm.mean(axis=0)
    thickness = max(1, int(round(prim.width_mm * _local_scale_px_per_mm(m, centre))))
    rect = _clip_rect(w, h)
    pieces: list[np.ndarray] = []
    closed_all = False
    pad = thickness / 2 + 2
    for run in _clip_to_front(prim.points_mm, m, prim.closed):
        px = apply_homography(m, run)
        closed = prim.closed and len(run) == len(prim.points_mm)
        if closed:
            px = np.vstack([px, px[:1]])
        for clipped in _clip_polyline_px(px, rect):
            whole = closed and len(clipped) == len(px)
            if prim.dashed:
                dashes = _dash(clipped, 4.0 * thickness)
                lo, hi = dashes.min(axis=1), dashes.max(axis=1)  # keep finite dashes on the picture
                on = np.isfinite(dashes).all(axis=(1, 2))
                on &= (hi[:, 0] >= -pad) & (lo[:, 0] <= w + pad) & (hi[:, 1] >= -pad) & (lo[:, 1] <= h + pad)
                pieces += list(dashes[on])
            elif len(clipped) >= 2 and np.all(np.isfinite(clipped)):
                pieces.append(clipped[:-1] if whole else clipped)
                closed_all = closed_all or whole
    if not pieces:
        return None
    box = _bbox(np.vstack(pieces), thickness / 2 + 2, w, h)
    if box is None:
        return None
    return DrawOp(
        "polyline",
        prim.color,
        box,
        pieces,
        closed=closed_all and not prim.dashed,
        thickness_px=thickness,
        dashed=prim.dashed,
    )


def _compile_polygon(prim: Polygon, m: np.ndarray, w: int, h: int) -> DrawOp | None:
    runs = _clip_to_front(prim.points_mm, m, True)
    if not runs:
        return None
    px = _clip_polygon_px(apply_homography(m, np.vstack(runs)), _clip_rect(w, h))
    if len(px) < 3 or not np.all(np.isfinite(px)):
        return None
    outline_px = 1
    if prim.outline is not None:
        outline_px = max(
            1, int(round(prim.outline_width_mm * _local_scale_px_per_mm(m, prim.points_mm.mean(axis=0))))
        )
    box = _bbox(px, outline_px / 2 + 2, w, h)
    if box is None:
        return None
    return DrawOp("polygon", prim.color, box, [px], outline=prim.outline, outline_px=outline_px)


_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _compile_text(prim: Text, m: np.ndarray, w: int, h: int) -> DrawOp | None:
    scale_px = _local_scale_px_per_mm(m, prim.anchor_mm)
    if scale_px <= 0:
        return None
    px = apply_homography(m, prim.anchor_mm[None])[0]
    if not np.all(np.isfinite(px)) or not (-w < px[0] < 2 * w and -h < px[1] < 2 * h):
        return None
    height_px = prim.height_mm * scale_px
    font_scale = height_px / 22.0  # HERSHEY_SIMPLEX capitals are ~22 px tall at scale 1
    thickness = max(1, int(round(height_px / 12)))
    ox, oy = int(round(px[0])), int(round(px[1]))
    (tw, th), base = cv2.getTextSize(prim.text, _FONT, font_scale, thickness)
    pad = thickness + 2
    box = (max(ox - pad, 0), max(oy - th - pad, 0), min(ox + tw + pad, w), min(oy + base + pad, h))
    if box[2] <= box[0] or box[3] <= box[1]:
        return None
    return DrawOp(
        "text",
        prim.color,
        box,
        text=prim.text,
        org_px=(ox, oy),
        font_scale=font_scale,
        height_px=float(height_px),
        thickness_px=thickness,
    )


def _compile_raster(prim: Raster, m: np.ndarray, w: int, h: int) -> DrawOp | None:
    projector_from_image = m @ prim.wall_from_image()
    ih, iw = prim.image.shape[:2]
    corners = np.array([[-0.5, -0.5], [iw - 0.5, -0.5], [iw - 0.5, ih - 0.5], [-0.5, ih - 0.5]])
    w_row = projector_from_image[2]
    if np.any(corners @ w_row[:2] + w_row[2] <= _W_EPS):
        return None  # partly behind the projector: not drawable as one warp
    px = apply_homography(projector_from_image, corners)
    box = _bbox(px, 0.0, w, h)
    if box is None:
        return None
    x0, y0, x1, y1 = box
    shift = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    roi_from_image = shift @ projector_from_image
    patch = cv2.warpPerspective(
        prim.image,
        roi_from_image,
        (x1 - x0, y1 - y0),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=0,
    )
    alpha = cv2.warpPerspective(
        np.full((ih, iw), 255, np.uint8), roi_from_image, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR
    )
    return DrawOp("raster", (255, 255, 255), box, patch=patch, alpha=alpha)


# ---------------------------------------------------------------------------------------------
# Files

# The overlay file's schema (mpar_addon.schema): every key of every primitive, typed and ranged.
_WALL_MM = Num(-MAX_WALL_MM, MAX_WALL_MM)
_POINT_MM = List(_WALL_MM, length=2)
_COLOUR = Either((Str(16), List(Int(0, 255), length=3)))
_LAYER = Str(256)
_PATH_2D = List(_POINT_MM, min_len=2, max_len=1_000_000)
_PRIMITIVES = {
    "polyline": Obj(
        {
            "type": Str(16),
            "points_mm": _PATH_2D,
            "color": _COLOUR,
            "width_mm": Num(0, 10_000, lo_open=True),
            "closed": Bool(),
            "dashed": Bool(),
            "layer": _LAYER,
        },
        required=("type", "points_mm"),
    ),
    "polygon": Obj(
        {
            "type": Str(16),
            "points_mm": List(_POINT_MM, min_len=3, max_len=1_000_000),
            "color": _COLOUR,
            "outline": nullable(_COLOUR),
            "outline_width_mm": Num(0, 10_000),
            "layer": _LAYER,
        },
        required=("type", "points_mm"),
    ),
    "text": Obj(
        {
            "type": Str(16),
            "text": Str(10_000),
            "anchor_mm": _POINT_MM,
            "height_mm": Num(0, 10_000, lo_open=True),
            "color": _COLOUR,
            "layer": _LAYER,
        },
        required=("type", "text", "anchor_mm"),
    ),
    "raster": Obj(
        {"type": Str(16), "path": Str(4096, min_len=1), "rect_mm": List(_WALL_MM, length=4), "layer": _LAYER},
        required=("type", "path", "rect_mm"),
    ),
}


class _Primitive(Rule):
    """An overlay primitive: the rule of its ``type``."""

    what = "an object"

    def check(self, value, path: str) -> None:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected an object, got {type(value).__name__}")
        kind = value.get("type")
        rule = _PRIMITIVES.get(kind) if isinstance(kind, str) else None
        if rule is None:
            raise self.fail(path, f"type must be one of {', '.join(_PRIMITIVES)}, got {str(kind)[:40]!r}")
        rule.check(value, path)


OVERLAY = Obj(
    {"name": Str(256), "primitives": List(_Primitive(), max_len=1_000_000)}, required=("primitives",)
)

MAX_RASTER_BYTES = 256 * 1024 * 1024


def overlay_from_dict(data: dict, base_dir: Path | None = None) -> Overlay:
    """Build an overlay from its JSON form (see ``samples/pipes_overlay.json``)."""
    if not isinstance(data, dict) or not isinstance(data.get("primitives", None), list):
        raise ConfigError("overlay must be an object with a 'primitives' list")
    prims = []
    for i, p in enumerate(data["primitives"]):
        try:
            kind = p["type"]
            layer = str(p.get("layer", ""))
            if kind == "polyline":
                prims.append(
                    Polyline(
                        np.array(p["points_mm"], float),
                        parse_color(p.get("color", "#ffffff")),
                        float(p.get("width_mm", 4.0)),
                        bool(p.get("closed", False)),
                        bool(p.get("dashed", False)),
                        layer,
                    )
                )
            elif kind == "polygon":
                outline = p.get("outline")
                prims.append(
                    Polygon(
                        np.array(p["points_mm"], float),
                        parse_color(p.get("color", "#ffffff")),
                        parse_color(outline) if outline else None,
                        float(p.get("outline_width_mm", 2.0)),
                        layer,
                    )
                )
            elif kind == "text":
                prims.append(
                    Text(
                        str(p["text"]),
                        np.array(p["anchor_mm"], float),
                        float(p.get("height_mm", 30.0)),
                        parse_color(p.get("color", "#ffffff")),
                        layer,
                    )
                )
            elif kind == "raster":
                path = Path(p["path"])
                if not path.is_absolute() and base_dir is not None:
                    path = base_dir / path
                raw = read_limited(path, f"overlay primitive {i}: raster image", MAX_RASTER_BYTES)
                img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR) if raw else None
                if img is None:
                    raise ConfigError(f"overlay primitive {i}: cannot read raster image {path}")
                prims.append(Raster(img, tuple(p["rect_mm"]), layer))
            else:
                raise ConfigError(
                    f"overlay primitive {i}: unknown type {kind!r} (polyline, polygon, text, raster)"
                )
        except KeyError as e:
            raise ConfigError(f"overlay primitive {i}: missing field {e.args[0]!r}") from None
        except (GeometryError, TypeError, ValueError) as e:
            if isinstance(e, ConfigError):
                raise
            raise ConfigError(f"overlay primitive {i}: {e}") from None
    return Overlay(prims, str(data.get("name", "")))


def overlay_to_dict(overlay: Overlay) -> dict:
    out = []
    for p in overlay.primitives:
        if isinstance(p, Polyline):
            out.append(
                {
                    "type": "polyline",
                    "points_mm": p.points_mm.tolist(),
                    "color": color_hex(p.color),
                    "width_mm": p.width_mm,
                    "closed": p.closed,
                    "dashed": p.dashed,
                    "layer": p.layer,
                }
            )
        elif isinstance(p, Polygon):
            d = {
                "type": "polygon",
                "points_mm": p.points_mm.tolist(),
                "color": color_hex(p.color),
                "layer": p.layer,
            }
            if p.outline is not None:
                d.update(outline=color_hex(p.outline), outline_width_mm=p.outline_width_mm)
            out.append(d)
        elif isinstance(p, Text):
            out.append(
                {
                    "type": "text",
                    "text": p.text,
                    "anchor_mm": p.anchor_mm.tolist(),
                    "height_mm": p.height_mm,
                    "color": color_hex(p.color),
                    "layer": p.layer,
                }
            )
        # Rasters are referenced by path in files; in-memory rasters are not serialised.
    return {"name": overlay.name, "primitives": out}


def load_overlay(path: str | Path) -> Overlay:
    """Read an overlay file strictly (:data:`OVERLAY`; regular files, size and depth limited)."""
    path = Path(path)
    data = read_json(path, "overlay file")
    try:
        check(data, OVERLAY)
    except ConfigError as e:
        raise ConfigError(f"overlay file {path}: {e}") from None
    return overlay_from_dict(data, path.parent)
