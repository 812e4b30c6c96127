"""The wall frame: where the projection plane sits in the world.

World coordinates are Blender's / the IFC model's, in metres, Z up.  The wall frame is the
projection plane's own frame in millimetres (see :mod:`mpar_addon.geometry`): origin on the wall's
face, x along the wall, y up the wall, z the face normal pointing into the room.  Points behind
the face have z < 0; ``depth_mm = -z``.

``WallFrame.wall_from_world`` is a 4x4 matrix taking homogeneous world metres to wall millimetres.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .errors import GeometryError


def _unit(v, name: str) -> np.ndarray:
    a = np.asarray(v, dtype=np.float64).reshape(-1)
    if a.shape != (3,) or not np.all(np.isfinite(a)):
        raise GeometryError(f"{name} must be a finite 3-vector, got shape {np.shape(v)}")
    n = np.linalg.norm(a)
    if n < 1e-12:
        raise GeometryError(f"{name} has zero length")
    return a / n


@dataclass(frozen=True)
class WallFrame:
    """A plane in the world: ``origin_m`` on the face, unit ``x_axis`` and ``normal`` (into the room).

    ``x_axis`` is made exactly perpendicular to ``normal``; ``y_axis = normal x x_axis``.
    """

    origin_m: np.ndarray
    x_axis: np.ndarray
    normal: np.ndarray

    def __post_init__(self):
        o = np.asarray(self.origin_m, dtype=np.float64).reshape(-1)
        if o.shape != (3,) or not np.all(np.isfinite(o)):
            raise GeometryError(f"origin_m must be a finite 3-vector, got shape {np.shape(self.origin_m)}")
        n = _unit(self.normal, "normal")
        x = _unit(self.x_axis, "x_axis")
        x = x - n * (x @ n)
        if np.linalg.norm(x) < 1e-9:
            raise GeometryError("x_axis is parallel to the wall normal")
        object.__setattr__(self, "origin_m", o)
        object.__setattr__(self, "normal", n)
        object.__setattr__(self, "x_axis", x / np.linalg.norm(x))

    @classmethod
    def vertical(cls, origin_m, normal_xy) -> WallFrame:
        """A vertical wall (y up = world +Z) facing the horizontal direction ``normal_xy``."""
        nx, ny = float(normal_xy[0]), float(normal_xy[1])
        n = np.array([nx, ny, 0.0])
        up = np.array([0.0, 0.0, 1.0])
        x = np.cross(up, n)  # so that normal x x_axis = up
        return cls(np.asarray(origin_m, float), x, n)

    @property
    def y_axis(self) -> np.ndarray:
        return np.cross(self.normal, self.x_axis)

    @property
    def world_from_wall(self) -> np.ndarray:
        """4x4: homogeneous wall millimetres -> world metres."""
        m = np.eye(4)
        m[:3, 0] = self.x_axis * 1e-3
        m[:3, 1] = self.y_axis * 1e-3
        m[:3, 2] = self.normal * 1e-3
        m[:3, 3] = self.origin_m
        return m

    @property
    def wall_from_world(self) -> np.ndarray:
        """4x4: homogeneous world metres -> wall millimetres."""
        r = np.stack([self.x_axis, self.y_axis, self.normal])  # rows
        m = np.eye(4)
        m[:3, :3] = r * 1e3
        m[:3, 3] = -(r @ self.origin_m) * 1e3
        return m

    def to_wall_mm(self, points_world_m: np.ndarray) -> np.ndarray:
        """``(N, 3)`` world metres -> ``(N, 3)`` wall millimetres (x, y on the face, z out of it)."""
        p = np.asarray(points_world_m, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise GeometryError(f"points_world_m must have shape (N, 3), got {p.shape}")
        m = self.wall_from_world
        return p @ m[:3, :3].T + m[:3, 3]

    def to_world_m(self, points_wall_mm: np.ndarray) -> np.ndarray:
        """``(N, 3)`` (or ``(N, 2)`` on the face) wall millimetres -> ``(N, 3)`` world metres."""
        p = np.asarray(points_wall_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3):
            raise GeometryError(f"points_wall_mm must have shape (N, 2) or (N, 3), got {p.shape}")
        if p.shape[1] == 2:
            p = np.hstack([p, np.zeros((p.shape[0], 1))])
        m = self.world_from_wall
        return p @ m[:3, :3].T + m[:3, 3]

    def to_dict(self) -> dict:
        return {
            "origin_m": self.origin_m.tolist(),
            "x_axis": self.x_axis.tolist(),
            "normal": self.normal.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> WallFrame:
        try:
            return cls(d["origin_m"], d["x_axis"], d["normal"])
        except KeyError as e:
            raise GeometryError(f"wall frame is missing {e.args[0]!r}") from None
