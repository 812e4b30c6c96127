"""Pinhole models of the camera and the projector, and their rigid rig.

3D frames are in millimetres.  A device frame (camera or projector) is OpenCV's: x right, y down,
z forward along the optical axis.  The wall's 3D frame is :mod:`mpar_addon.wall`'s (z out of the
wall into the room).  Rigid transforms are 4x4 matrices named ``dst_from_src``
(``camera_from_wall3d``: wall mm -> camera mm).

A pinhole device looking at the wall plane z = 0 sees it through the homography
``device_px_from_wall = K @ [r1 r2 t]`` of its pose (:func:`plane_homography`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from .errors import ConfigError, GeometryError
from .geometry import normalize_homography


@dataclass(frozen=True)
class Intrinsics:
    """Pinhole intrinsics in OpenCV pixels (no distortion): focal lengths and principal point."""

    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    def __post_init__(self):
        vals = (self.fx, self.fy, self.cx, self.cy)
        if not all(math.isfinite(v) for v in vals) or self.fx <= 0 or self.fy <= 0:
            raise ConfigError(f"intrinsics must be finite with positive focal lengths, got {vals}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ConfigError(f"image size must be positive, got {self.width}x{self.height}")

    @property
    def K(self) -> np.ndarray:
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    @property
    def size(self) -> tuple[int, int]:
        return (int(self.width), int(self.height))

    @classmethod
    def from_hfov(
        cls, width: int, height: int, hfov_deg: float, shift_x: float = 0.0, shift_y: float = 0.0
    ) -> Intrinsics:
        """Square pixels, horizontal field of view ``hfov_deg``; lens shift as fractions of the size.

        ``shift_y = 0.5`` puts the optical axis on the image's bottom edge (a projector whose
        picture sits above its lens axis, as most do).
        """
        f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
        return cls(
            f, f, (width - 1) / 2.0 - shift_x * width, (height - 1) / 2.0 + shift_y * height, width, height
        )

    @classmethod
    def from_throw_ratio(
        cls, width: int, height: int, throw_ratio: float, shift_y: float = 0.0
    ) -> Intrinsics:
        """A projector: picture width = distance / ``throw_ratio``."""
        f = throw_ratio * width
        return cls(f, f, (width - 1) / 2.0, (height - 1) / 2.0 + shift_y * height, width, height)

    def to_dict(self) -> dict:
        return {
            "fx": self.fx,
            "fy": self.fy,
            "cx": self.cx,
            "cy": self.cy,
            "width": int(self.width),
            "height": int(self.height),
        }

    @classmethod
    def from_dict(cls, d) -> Intrinsics:
        try:
            return cls(
                float(d["fx"]),
                float(d["fy"]),
                float(d["cx"]),
                float(d["cy"]),
                int(d["width"]),
                int(d["height"]),
            )
        except KeyError as e:
            raise ConfigError(f"intrinsics missing {e.args[0]!r}") from None
        except (TypeError, ValueError, OverflowError):  # OverflowError: int(inf)
            raise ConfigError("intrinsics values must be numbers") from None


def rotation_xyz(rx_deg: float, ry_deg: float, rz_deg: float) -> np.ndarray:
    """Rotation matrix ``Rz @ Ry @ Rx`` from angles in degrees."""
    rx, ry, rz = (math.radians(a) for a in (rx_deg, ry_deg, rz_deg))
    cx, sx, cy, sy, cz, sz = (
        math.cos(rx),
        math.sin(rx),
        math.cos(ry),
        math.sin(ry),
        math.cos(rz),
        math.sin(rz),
    )
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def rigid(rotation: np.ndarray, translation_mm) -> np.ndarray:
    """4x4 from a 3x3 rotation and a translation in mm."""
    m = np.eye(4)
    m[:3, :3] = rotation
    m[:3, 3] = np.asarray(translation_mm, dtype=np.float64)
    return m


def invert_rigid(dst_from_src: np.ndarray) -> np.ndarray:
    r = dst_from_src[:3, :3]
    t = dst_from_src[:3, 3]
    return rigid(r.T, -r.T @ t)


def look_at(eye_mm, target_mm, up=(0.0, 1.0, 0.0)) -> np.ndarray:
    """``wall3d_from_device``: a device at ``eye_mm`` looking at ``target_mm`` (wall mm), image y down."""
    eye = np.asarray(eye_mm, dtype=np.float64)
    z = np.asarray(target_mm, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    upv = np.asarray(up, dtype=np.float64)
    x = np.cross(z, upv)  # device x right when up is world up and y down
    if np.linalg.norm(x) < 1e-9:
        raise GeometryError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return rigid(np.stack([x, y, z], axis=1), eye)


def plane_homography(intrinsics: Intrinsics, device_from_wall3d: np.ndarray) -> np.ndarray:
    """``device_px_from_wall``: the homography from wall mm (z = 0) to the device's pixels."""
    m = np.asarray(device_from_wall3d, dtype=np.float64)
    if m.shape != (4, 4):
        raise GeometryError(f"device_from_wall3d must be 4x4, got {m.shape}")
    rt = np.column_stack([m[:3, 0], m[:3, 1], m[:3, 3]])
    return normalize_homography(intrinsics.K @ rt)


def pose_from_homography(intrinsics: Intrinsics, device_px_from_wall: np.ndarray) -> np.ndarray:
    """``device_from_wall3d`` (4x4, mm) from a plane homography and the device's intrinsics.

    Zhang's decomposition, with the rotation projected onto SO(3) and the wall in front (t_z > 0).
    """
    b = np.linalg.solve(intrinsics.K, np.asarray(device_px_from_wall, dtype=np.float64))
    scale = 2.0 / (np.linalg.norm(b[:, 0]) + np.linalg.norm(b[:, 1]))
    b = b * scale
    if b[2, 2] < 0:
        b = -b
    r1, r2, t = b[:, 0], b[:, 1], b[:, 2]
    r = np.column_stack([r1, r2, np.cross(r1, r2)])
    u, _, vt = np.linalg.svd(r)
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1, 1, -1]) @ vt
    return rigid(r, t)


@dataclass(frozen=True)
class RigModel:
    """A camera rigidly mounted on a projector: both intrinsics and ``projector_from_camera3d`` (mm)."""

    camera: Intrinsics
    projector: Intrinsics
    projector_from_camera3d: np.ndarray

    def to_dict(self) -> dict:
        return {
            "camera": self.camera.to_dict(),
            "projector": self.projector.to_dict(),
            "projector_from_camera3d": np.asarray(self.projector_from_camera3d).tolist(),
        }

    @classmethod
    def from_dict(cls, d) -> RigModel:
        try:
            m = np.asarray(d["projector_from_camera3d"], dtype=np.float64)
        except KeyError as e:
            raise ConfigError(f"rig missing {e.args[0]!r}") from None
        if m.shape != (4, 4) or not np.all(np.isfinite(m)):
            raise ConfigError(f"rig projector_from_camera3d must be a finite 4x4 matrix, got {m.shape}")
        return cls(Intrinsics.from_dict(d["camera"]), Intrinsics.from_dict(d["projector"]), m)

    @classmethod
    def default(cls) -> RigModel:
        """The built-in simulated rig: 1280x720 camera (75 deg), 1920x1080 projector (throw 1.2,
        picture shifted up), camera 90 mm above the projector lens, pitched 6 deg up."""
        cam = Intrinsics.from_hfov(1280, 720, 75.0)
        proj = Intrinsics.from_throw_ratio(1920, 1080, 1.2, shift_y=0.35)
        # camera frame expressed in the projector frame: 90 mm up (-y), 20 mm right, tilted up.
        projector_from_camera3d = rigid(rotation_xyz(6.0, 0.0, 0.0), [20.0, -90.0, 0.0])
        return cls(cam, proj, projector_from_camera3d)


# ---------------------------------------------------------------------------------------------
# Lens distortion (OpenCV's model: k1, k2, p1, p2, k3)

UNDISTORT_CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 20, 1e-7)


def lens_distortion(value) -> np.ndarray | None:
    """``(k1, k2, p1, p2, k3)`` as a ``(5,)`` array, or ``None`` when all are zero (no distortion);
    :class:`ConfigError` for anything else."""
    if value is None:
        return None
    try:
        dist = np.asarray(value, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError):
        raise ConfigError(
            f"camera distortion must be 5 numbers (k1, k2, p1, p2, k3), got {value!r}"
        ) from None
    if dist.shape != (5,) or not np.all(np.isfinite(dist)) or np.any(np.abs(dist) > 100):
        raise ConfigError(
            f"camera distortion must be 5 finite coefficients (k1, k2, p1, p2, k3), got {value!r}"
        )
    return dist if np.any(dist) else None


def undistort_px(points_px, k: np.ndarray, dist: np.ndarray, criteria=UNDISTORT_CRITERIA) -> np.ndarray:
    """Camera pixels as the lens puts them -> ideal pinhole pixels (``(..., 2)``)."""
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.size == 0:
        return pts
    out = cv2.undistortPointsIter(pts.reshape(-1, 1, 2), k, dist, np.eye(3), k, criteria)
    return out.reshape(pts.shape)


def distort_px(points_px, k: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Ideal pinhole pixels -> where the lens puts them in the frame (``(..., 2)``)."""
    pts = np.asarray(points_px, dtype=np.float64)
    if pts.size == 0:
        return pts
    flat = pts.reshape(-1, 2)
    x = (flat[:, 0] - k[0, 2]) / k[0, 0]
    y = (flat[:, 1] - k[1, 2]) / k[1, 1]
    k1, k2, p1, p2, k3 = dist
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
    return np.stack([xd * k[0, 0] + k[0, 2], yd * k[1, 1] + k[1, 2]], axis=-1).reshape(pts.shape)
