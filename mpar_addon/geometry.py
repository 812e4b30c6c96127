"""Planar projective geometry: homographies between named frames.

Conventions (kept everywhere in MPAR):

* Points are stacked as rows, ``(N, 2)`` or ``(N, 3)`` float64.  Matrices act on column vectors,
  so ``x_dst ~ dst_from_src @ [x_src, 1]``; the homogeneous 1 is last.
* A transform is named ``dst_from_src`` (``camera_from_wall``, ``projector_from_camera``) and
  chains read right to left: ``projector_from_wall = projector_from_camera @ camera_from_wall``
  (paper, equation 2).  A bare ``H`` never crosses a function boundary.
* Homographies are normalised so ``H[2, 2] == 1`` (see :func:`normalize_homography`).
* Pixel coordinates are OpenCV's: integer values at pixel centres, x right, y down.
* The wall frame is 2D in millimetres: x to the right along the wall, y up, origin where the tag
  layout puts it.  Its 3D extension adds z along the wall normal, pointing out of the wall into
  the room, so hidden elements have z < 0 and ``depth_mm = -z``.

Degenerate input (too few points, collinear points, NaN, a singular result) raises
:class:`mpar_addon.errors.GeometryError`, a ``ValueError``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np

from .errors import GeometryError

__all__ = [
    "as_points2",
    "to_cv_points",
    "from_cv_points",
    "normalize_homography",
    "check_homography",
    "estimate_homography",
    "compose",
    "apply_homography",
    "reprojection_errors",
    "reprojection_rms",
    "hartley_normalization",
]


def as_points2(points, name: str = "points", min_count: int = 0) -> np.ndarray:
    """Return ``points`` as a finite ``(N, 2)`` float64 array or raise ``GeometryError``."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1] == 1 and arr.shape[2] == 2:  # OpenCV layout slipped in
        arr = arr.reshape(-1, 2)
    if arr.ndim != 2 or arr.shape[1] != 2:
        raise GeometryError(f"{name} must have shape (N, 2), got {arr.shape}")
    if arr.shape[0] < min_count:
        raise GeometryError(f"{name}: need at least {min_count} points, got {arr.shape[0]}")
    if not np.all(np.isfinite(arr)):
        raise GeometryError(f"{name} contains NaN or infinite values")
    return arr


def to_cv_points(points: np.ndarray) -> np.ndarray:
    """The one adapter to OpenCV's ``(N, 1, 2)`` float32 point layout."""
    return np.ascontiguousarray(np.asarray(points, dtype=np.float32).reshape(-1, 1, 2))


def from_cv_points(points: np.ndarray) -> np.ndarray:
    """OpenCV's ``(N, 1, 2)`` (any float dtype) back to ``(N, 2)`` float64."""
    return np.asarray(points, dtype=np.float64).reshape(-1, 2)


def normalize_homography(dst_from_src: np.ndarray) -> np.ndarray:
    """Scale a 3x3 homography so that ``[2, 2] == 1``; raise if that is impossible or singular."""
    m = np.asarray(dst_from_src, dtype=np.float64)
    if m.shape != (3, 3):
        raise GeometryError(f"homography must have shape (3, 3), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise GeometryError("homography contains NaN or infinite values")
    scale = m[2, 2]
    if abs(scale) < 1e-12 * max(1.0, np.abs(m).max()):
        # Not normalisable to H[2,2] = 1: the source origin maps to infinity.  Refuse, a frame
        # like that is never a usable pose for a wall in front of the projector.
        raise GeometryError("homography maps the source origin to infinity (H[2,2] == 0)")
    m = m / scale
    check_homography(m)
    return m


def check_homography(dst_from_src: np.ndarray, cond_max: float = 1e12) -> None:
    """Raise ``GeometryError`` unless ``dst_from_src`` is a finite, well-conditioned 3x3 matrix."""
    m = np.asarray(dst_from_src, dtype=np.float64)
    if m.shape != (3, 3):
        raise GeometryError(f"homography must have shape (3, 3), got {m.shape}")
    if not np.all(np.isfinite(m)):
        raise GeometryError("homography contains NaN or infinite values")
    s = np.linalg.svd(m, compute_uv=False)
    if s[-1] <= s[0] / cond_max:
        raise GeometryError(f"homography is singular (condition number {s[0] / max(s[-1], 1e-300):.3g})")


def hartley_normalization(points: np.ndarray) -> np.ndarray:
    """Similarity ``normalized_from_points`` moving the centroid to 0 and the mean distance to sqrt(2).

    ``points``: ``(N, 2)`` float64.  Returns a 3x3 matrix.  Raises if all points coincide.
    """
    pts = as_points2(points, min_count=1)
    centroid = pts.mean(axis=0)
    mean_dist = np.sqrt(((pts - centroid) ** 2).sum(axis=1)).mean()
    if not mean_dist > 0:
        raise GeometryError("all points coincide; cannot normalise")
    s = np.sqrt(2.0) / mean_dist
    return np.array([[s, 0.0, -s * centroid[0]], [0.0, s, -s * centroid[1]], [0.0, 0.0, 1.0]])


def _check_not_collinear(pts: np.ndarray, name: str) -> None:
    centred = pts - pts.mean(axis=0)
    sv = np.linalg.svd(centred, compute_uv=False)
    if sv[0] == 0 or sv[1] / sv[0] < 1e-6:
        raise GeometryError(
            f"{name} are collinear (or coincide); a homography needs 4 points in general position"
        )


def estimate_homography(
    src_points: np.ndarray,
    dst_points: np.ndarray,
    weights: np.ndarray | None = None,
) -> np.ndarray:
    """``dst_from_src`` by the normalised direct linear transform (Hartley & Zisserman, alg. 4.2).

    Args:
        src_points: ``(N, 2)`` float64 in the source frame, N >= 4, not all collinear.
        dst_points: ``(N, 2)`` float64, the same points in the destination frame.
        weights: optional ``(N,)`` non-negative weights of each correspondence (e.g. inverse
            corner variances); the algebraic residuals are scaled by their square roots.

    Returns:
        ``(3, 3)`` float64 with ``[2, 2] == 1``.

    Raises:
        GeometryError: fewer than 4 points, mismatched shapes, NaN, collinear points, or a
            singular / non-normalisable result.
    """
    src = as_points2(src_points, "src_points", 4)
    dst = as_points2(dst_points, "dst_points", 4)
    if src.shape != dst.shape:
        raise GeometryError(f"src_points {src.shape} and dst_points {dst.shape} differ in shape")
    _check_not_collinear(src, "src_points")
    _check_not_collinear(dst, "dst_points")
    t_src = hartley_normalization(src)
    t_dst = hartley_normalization(dst)
    a = src @ t_src[:2, :2].T + t_src[:2, 2]
    b = dst @ t_dst[:2, :2].T + t_dst[:2, 2]
    n = a.shape[0]
    x, y = a[:, 0], a[:, 1]
    u, v = b[:, 0], b[:, 1]
    zeros, ones = np.zeros(n), np.ones(n)
    rows_u = np.stack([x, y, ones, zeros, zeros, zeros, -u * x, -u * y, -u], axis=1)
    rows_v = np.stack([zeros, zeros, zeros, x, y, ones, -v * x, -v * y, -v], axis=1)
    design = np.empty((2 * n, 9))
    design[0::2] = rows_u
    design[1::2] = rows_v
    if weights is not None:
        w = np.asarray(weights, dtype=np.float64).reshape(-1)
        if w.shape != (n,) or not np.all(np.isfinite(w)) or np.any(w < 0):
            raise GeometryError(f"weights must be ({n},) finite and non-negative, got shape {w.shape}")
        design *= np.repeat(np.sqrt(w), 2)[:, None]
    # with 4 points the 8x9 system's null vector is the 9th right-singular vector: ask for all
    _, _, vt = np.linalg.svd(design, full_matrices=design.shape[0] < 9)
    h_norm = vt[-1].reshape(3, 3)
    dst_from_src = np.linalg.solve(t_dst, h_norm @ t_src)
    return normalize_homography(dst_from_src)


def compose(*transforms_dst_to_src: np.ndarray) -> np.ndarray:
    """Compose homographies written as a chain, leftmost applied last (equation 2).

    ``compose(projector_from_camera, camera_from_wall)`` is ``projector_from_wall``.
    """
    if not transforms_dst_to_src:
        raise GeometryError("compose needs at least one homography")
    out = np.eye(3)
    for m in transforms_dst_to_src:
        m = np.asarray(m, dtype=np.float64)
        if m.shape != (3, 3):
            raise GeometryError(f"homography must have shape (3, 3), got {m.shape}")
        out = out @ m
    return normalize_homography(out)


def apply_homography(dst_from_src: np.ndarray, src_points: np.ndarray) -> np.ndarray:
    """Map ``(N, 2)`` points through ``dst_from_src`` (equation 3).  Returns ``(N, 2)`` float64.

    Points that map to infinity (w == 0) come back as NaN; callers that draw must clip first.
    """
    m = np.asarray(dst_from_src, dtype=np.float64)
    if m.shape != (3, 3):
        raise GeometryError(f"homography must have shape (3, 3), got {m.shape}")
    pts = np.asarray(src_points, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 2:
        raise GeometryError(f"src_points must have shape (N, 2), got {pts.shape}")
    hom = pts @ m[:, :2].T + m[:, 2]
    w = hom[:, 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        out = hom[:, :2] / w
    out[np.abs(w[:, 0]) < 1e-15] = np.nan
    return out


def reprojection_errors(
    dst_from_src: np.ndarray, src_points: np.ndarray, dst_points: np.ndarray
) -> np.ndarray:
    """Euclidean distances ``(N,)`` in the destination frame's units."""
    return np.linalg.norm(
        apply_homography(dst_from_src, src_points) - as_points2(dst_points, "dst_points"), axis=1
    )


def reprojection_rms(dst_from_src: np.ndarray, src_points: np.ndarray, dst_points: np.ndarray) -> float:
    """Root-mean-square reprojection error in the destination frame's units."""
    e = reprojection_errors(dst_from_src, src_points, dst_points)
    return float(np.sqrt(np.mean(e**2))) if e.size else float("nan")


def chain(named: Iterable[tuple[str, np.ndarray]]) -> tuple[str, np.ndarray]:
    """Compose ``[("projector_from_camera", m1), ("camera_from_wall", m2)]`` checking the frame names.

    Each name must read ``dst_from_src`` and each ``src`` must be the next one's ``dst``.  Returns
    the composed name (``"projector_from_wall"``) and matrix.  Catches wrong-order chains early.
    """
    items = list(named)
    if not items:
        raise GeometryError("chain needs at least one transform")
    frames = []
    for name, _ in items:
        parts = name.split("_from_")
        if len(parts) != 2 or not all(parts):
            raise GeometryError(f"transform name {name!r} is not of the form dst_from_src")
        frames.append(parts)
    for (_, src), (dst, _) in zip(frames, frames[1:], strict=False):
        if src != dst:
            raise GeometryError(f"chain breaks: {src!r} is followed by a transform into {dst!r}")
    return f"{frames[0][0]}_from_{frames[-1][1]}", compose(*(m for _, m in items))
