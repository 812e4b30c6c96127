"""The live outline path: contour edges of a wall scene drawn straight into projector pixels.

:class:`OutlineRenderer` finds the contour-generator edges (edges between a face turned towards
the eye and one turned away, plus open boundaries) of all meshes of a
:class:`~mpar_addon.bim.wall_scene.WallScene` for the current eye and draws them through the one
3x4 matrix ``projector_from_wall @ M_eye`` (:func:`mpar_addon.bim.projection.projector_from_wall3d`),
for the 60 updates/s target on a moving eye.  Pixel coordinates are OpenCV's; canvases are
``(H, W, 3)`` uint8 BGR.
"""

from __future__ import annotations

import time
from collections.abc import Sequence

import cv2
import numpy as np

from ..errors import GeometryError
from .projection import check_eye, projector_from_wall3d
from .wall_scene import WallScene

__all__ = ["OutlineRenderer"]

_GUARD_PX = 1.0e5  # beyond this, pixel coordinates are clipped before drawing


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
