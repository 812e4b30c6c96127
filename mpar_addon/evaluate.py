"""Registration error on the wall against ground truth (simulator or a surveyed rig).

On a moving rig the error that matters is motion-to-photon: the estimate a frame was drawn with
against the truth at the moment it is shown (:func:`wall_errors_mm` with the truth at display
time; the timed simulator, :mod:`mpar_addon.sim.timing`, gives both).

The error of an estimated ``projector_from_wall`` at a wall point X is how far from X the light
meant for X actually lands: ``|true_wall_from_projector(est_projector_from_wall(X)) - X|`` in
wall millimetres.  It is evaluated over the wall area spanned by the tags that the projector's
picture covers (the convex hull of their corners), on a regular grid.
"""

from __future__ import annotations

import cv2
import numpy as np

from .geometry import apply_homography
from .tags import TagLayout


def wall_errors_mm(
    est_projector_from_wall: np.ndarray, true_projector_from_wall: np.ndarray, points_mm: np.ndarray
) -> np.ndarray:
    """``(N,)`` distances in mm between where content for ``points_mm`` lands and where it belongs."""
    px = apply_homography(est_projector_from_wall, points_mm)
    landed = apply_homography(np.linalg.inv(true_projector_from_wall), px)
    return np.linalg.norm(landed - points_mm, axis=1)


def covered_tag_region(
    layout: TagLayout, true_projector_from_wall: np.ndarray, projector_size: tuple[int, int]
) -> np.ndarray | None:
    """Convex hull ``(K, 2)`` mm of the corners of the tags wholly inside the picture, or ``None``."""
    w, h = projector_size
    pts = []
    for t in layout.tags:
        c = t.corners_mm()
        p = apply_homography(true_projector_from_wall, c)
        if (
            np.all(np.isfinite(p))
            and np.all(p >= -0.5)
            and np.all(p[:, 0] <= w - 0.5)
            and np.all(p[:, 1] <= h - 0.5)
        ):
            pts.append(c)
    if not pts:
        return None
    allp = np.vstack(pts).astype(np.float32)
    return cv2.convexHull(allp).reshape(-1, 2).astype(np.float64)


def grid_in_polygon(polygon_mm: np.ndarray, step_mm: float = 20.0) -> np.ndarray:
    """Grid points ``(N, 2)`` inside (or on) a convex polygon; the polygon's vertices are included."""
    lo, hi = polygon_mm.min(axis=0), polygon_mm.max(axis=0)
    xs = np.arange(lo[0], hi[0] + 1e-9, step_mm)
    ys = np.arange(lo[1], hi[1] + 1e-9, step_mm)
    gx, gy = np.meshgrid(xs, ys)
    cand = np.column_stack([gx.ravel(), gy.ravel()])
    poly = polygon_mm.astype(np.float32).reshape(-1, 1, 2)
    inside = np.array([cv2.pointPolygonTest(poly, (float(x), float(y)), False) >= 0 for x, y in cand], bool)
    return np.vstack([cand[inside], polygon_mm])


def summarize(errors_mm: np.ndarray) -> dict:
    e = np.asarray(errors_mm, dtype=np.float64)
    if e.size == 0:
        return {"rms_mm": float("nan"), "p95_mm": float("nan"), "max_mm": float("nan"), "n": 0}
    return {
        "rms_mm": float(np.sqrt(np.mean(e**2))),
        "p95_mm": float(np.percentile(e, 95)),
        "max_mm": float(e.max()),
        "n": int(e.size),
    }


def content_motion_mm(
    prev_projector_from_wall: np.ndarray,
    projector_from_wall: np.ndarray,
    true_projector_from_wall: np.ndarray,
    points_mm: np.ndarray,
) -> np.ndarray:
    """``(N,)`` mm: how far the content for ``points_mm`` moves on the wall between two drawn
    frames while the rig stands at ``true_projector_from_wall`` (a still rig's jitter)."""
    inv_true = np.linalg.inv(true_projector_from_wall)
    a = apply_homography(inv_true, apply_homography(prev_projector_from_wall, points_mm))
    b = apply_homography(inv_true, apply_homography(projector_from_wall, points_mm))
    return np.linalg.norm(b - a, axis=1)
