"""Plain numbers that make Blender's camera and spot light behave like MPAR's pinhole devices.

Used by the Blender layer's rig simulation (``operators/rig_sim.py``); numpy only, so it is
tested without Blender.  Conventions:

* A device frame in MPAR is OpenCV's (x right, y down, z forward, millimetres); a Blender camera
  or light looks down its local -Z with +Y up (metres).  ``CV_FROM_BLENDER`` flips y and z.
* ``Intrinsics`` pixel coordinates are OpenCV's (integers at pixel centres).  Blender's image
  texture coordinates run 0..1 over the whole image, from its *bottom-left* corner; a render's
  pixel (i, j) covers [i, i+1] x [j, j+1] of the sensor, so OpenCV pixel u sits at u + 0.5.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..errors import ConfigError
from ..rig import Intrinsics

CV_FROM_BLENDER = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class SpotTextureMapping:
    """Texture coordinates of a light ray ``d`` (light-local, Blender axes) for a projector.

    With ``a = d.x / -d.z`` and ``b = d.y / -d.z`` (the ray's slopes), the projector pixel's
    texture coordinate is ``(su * a + ou, sv * b + ov)``.
    """

    su: float
    ou: float
    sv: float
    ov: float
    half_angle_rad: float  # the smallest spot cone half-angle that holds the whole picture


def spot_texture_mapping(projector: Intrinsics) -> SpotTextureMapping:
    """For a ray with OpenCV slopes ``(a, -b)``: pixel ``u = fx a + cx``, ``v = -fy b + cy``.

    ``tex_u = (u + 0.5) / W`` and, the texture's rows counting from the bottom,
    ``tex_v = 1 - (v + 0.5) / H``.
    """
    w, h = projector.size
    su = projector.fx / w
    ou = (projector.cx + 0.5) / w
    sv = projector.fy / h
    ov = 1.0 - (projector.cy + 0.5) / h
    corners = np.array([[-0.5, -0.5], [w - 0.5, -0.5], [w - 0.5, h - 0.5], [-0.5, h - 0.5]])
    slopes = np.column_stack(
        [(corners[:, 0] - projector.cx) / projector.fx, (corners[:, 1] - projector.cy) / projector.fy]
    )
    half = float(np.arctan(np.linalg.norm(slopes, axis=1).max()))
    return SpotTextureMapping(su, ou, sv, ov, half)


def texture_coords(mapping: SpotTextureMapping, rays_blender: np.ndarray) -> np.ndarray:
    """``(N, 3)`` light-local rays -> ``(N, 2)`` texture coordinates (what the node tree computes)."""
    d = np.asarray(rays_blender, dtype=np.float64)
    a, b = d[:, 0] / -d[:, 2], d[:, 1] / -d[:, 2]
    return np.column_stack([mapping.su * a + mapping.ou, mapping.sv * b + mapping.ov])


@dataclass(frozen=True)
class BlenderCamera:
    """Blender camera data settings (sensor fit horizontal, square pixels) for an ``Intrinsics``."""

    lens_mm: float
    sensor_width_mm: float
    shift_x: float
    shift_y: float
    resolution: tuple[int, int]


def blender_camera(intr: Intrinsics, sensor_width_mm: float = 36.0) -> BlenderCamera:
    """Blender shifts are fractions of the larger image side; +shift_y moves the picture up,
    so the principal point moves down the (y down) image, and +shift_x moves it left."""
    if abs(intr.fx - intr.fy) > 1e-9 * intr.fx:
        raise ConfigError(f"Blender cameras have square pixels; fx={intr.fx} and fy={intr.fy} differ")
    w, h = intr.size
    big = max(w, h)
    lens = intr.fx * sensor_width_mm / w if w >= h else intr.fx * sensor_width_mm / h
    return BlenderCamera(
        lens_mm=lens,
        sensor_width_mm=sensor_width_mm,
        shift_x=((w - 1) / 2.0 - intr.cx) / big,
        shift_y=(intr.cy - (h - 1) / 2.0) / big,
        resolution=(w, h),
    )


def world_from_device(world_from_local_m: np.ndarray) -> np.ndarray:
    """Blender ``matrix_world`` of a camera/light (metres, -Z forward) -> ``world_m_from_device_mm``
    4x4 acting on OpenCV device millimetres (scale and flip folded in)."""
    m = np.asarray(world_from_local_m, dtype=np.float64)
    r = m[:3, :3]
    r = r / np.linalg.norm(r, axis=0)  # drop any object scale
    out = np.eye(4)
    out[:3, :3] = r @ CV_FROM_BLENDER * 1e-3
    out[:3, 3] = m[:3, 3]
    return out


def local_from_device(wall3d_from_device3d: np.ndarray, wall) -> np.ndarray:
    """Inverse direction: a device pose in wall mm -> Blender ``matrix_world`` (metres, -Z forward)."""
    m = wall.world_from_wall @ np.asarray(wall3d_from_device3d, dtype=np.float64)  # world m <- device mm
    out = np.eye(4)
    r = m[:3, :3] * 1e3
    out[:3, :3] = r @ CV_FROM_BLENDER  # CV_FROM_BLENDER is its own inverse
    out[:3, 3] = m[:3, 3]
    return out


def wall3d_from_device3d(wall, world_from_local_m: np.ndarray) -> np.ndarray:
    """The device pose in the wall's 3D frame (mm), from its Blender ``matrix_world``."""
    return wall.wall_from_world @ world_from_device(world_from_local_m)
