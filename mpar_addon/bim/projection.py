"""Projecting wall 3D points onto the wall: orthographic and through the observer's eye (eq. 4).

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
points at or behind the eye's depth (z >= ez - near_mm) are invalid, returned as 0.

Two projectors, as in the paper: a static projector of known pose gives ``projector_from_wall``
directly (:func:`static_projector_from_wall`); a mobile one gets it from the loop's homography
chain (:func:`mobile_projector_from_wall`).  Either way ``projector_from_wall @ M_eye`` is one
3x4 matrix from wall 3D mm to projector pixels (:func:`projector_from_wall3d`).
"""

from __future__ import annotations

import math

import numpy as np

from ..errors import GeometryError
from ..geometry import chain, normalize_homography
from ..rig import Intrinsics, plane_homography
from ..wall import WallFrame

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
]

#: The paper's world frame from ours: X_w = x, Y_w = y, Z_w = -z (depth behind the face).
PAPER_FROM_WALL3D = np.diag([1.0, 1.0, -1.0, 1.0])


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
