"""The calibrated projector: its pinhole model and where it sits on the rig, as one object.

A :class:`ProjectorCalibration` is what self-calibration (:mod:`mpar_addon.selfcal`) produces and
what every user of a calibrated projector needs: the projector's intrinsics ``K_p`` (focal
lengths and principal point in projector pixels; a projector's principal point usually lies far
below or above the picture's centre: lens shift), the rigid ``projector_from_camera3d`` (4x4, mm,
OpenCV device frames: x right, y down, z forward), and the camera it was made with (its
intrinsics: a calibration made with another camera or another resolution does not apply).

With it, the projector's pose follows from the camera's alone::

    projector_from_wall3d = projector_from_camera3d @ camera_from_wall3d
    projector_from_wall   = K_p [r1 r2 t]                 (the wall plane z = 0, wall mm -> px)

and any 3D point (a second wall, a ceiling) projects with :meth:`ProjectorCalibration.project`.
The projector lens is modelled as a distortion-free pinhole.

It is stored in the scene's (or rig file's) ``rig`` block as ``"projector_calibration"``
(:meth:`to_dict` / :meth:`from_dict`), apart from the rig's nominal ``projector`` and
``projector_from_camera3d`` (the simulator's rig), so a simulated run keeps its truth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from .errors import ConfigError
from .rig import Intrinsics, invert_rigid, plane_homography

__all__ = ["ProjectorCalibration", "CAMERA_FOCAL_TOLERANCE", "CAMERA_CENTRE_TOLERANCE_PX"]

#: a camera whose focal lengths differ by more than this share from the calibration's is another
#: camera (or another zoom): the calibration is refused
CAMERA_FOCAL_TOLERANCE = 0.01
#: ... or whose principal point differs by more than this (px)
CAMERA_CENTRE_TOLERANCE_PX = 10.0


@dataclass(frozen=True)
class ProjectorCalibration:
    """A calibrated projector on a rig (see the module docstring).

    Attributes:
        projector: ``K_p`` and the projector's size (px).
        projector_from_camera3d: ``(4, 4)`` float64 rigid transform, mm.
        camera: the camera intrinsics the calibration was made with.
        rms_px: projector reprojection error of the fit (px RMS; NaN when unknown).
        std: one-sigma uncertainties: ``fx, fy, cx, cy`` (px), ``rotation_deg``,
            ``translation_mm`` (the largest axis of each).
        views: how many views the fit rests on.
    """

    projector: Intrinsics
    projector_from_camera3d: np.ndarray
    camera: Intrinsics
    rms_px: float = float("nan")
    std: dict = field(default_factory=dict)
    views: int = 0

    def __post_init__(self):
        m = np.asarray(self.projector_from_camera3d, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"projector_from_camera3d must be (4, 4), got {m.shape}")
        r = m[:3, :3]
        if (
            not np.all(np.isfinite(m))
            or np.abs(r.T @ r - np.eye(3)).max() > 1e-6
            or np.linalg.det(r) < 0
            or np.any(m[3] != (0, 0, 0, 1))
        ):
            raise ConfigError("projector_from_camera3d must be a finite rigid transform (rotation and mm)")
        object.__setattr__(self, "projector_from_camera3d", m)

    # -- geometry -----------------------------------------------------------------------------

    def projector_from_wall3d(self, camera_from_wall3d: np.ndarray) -> np.ndarray:
        """``(4, 4)``: the projector's pose from the camera's (both mm)."""
        c = np.asarray(camera_from_wall3d, dtype=np.float64)
        if c.shape != (4, 4):
            raise ValueError(f"camera_from_wall3d must be (4, 4), got {c.shape}")
        return self.projector_from_camera3d @ c

    def projector_from_wall(self, camera_from_wall3d: np.ndarray) -> np.ndarray:
        """``(3, 3)`` ``projector_from_wall`` (wall mm on z = 0 -> projector px, ``H[2, 2] = 1``)."""
        return plane_homography(self.projector, self.projector_from_wall3d(camera_from_wall3d))

    def project(self, camera_from_wall3d: np.ndarray, points_mm: np.ndarray) -> np.ndarray:
        """Wall-frame 3D points ``(N, 3)`` mm -> projector px ``(N, 2)`` (NaN behind the projector)."""
        p = np.asarray(points_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3:
            raise ValueError(f"points_mm must be (N, 3), got {p.shape}")
        m = self.projector_from_wall3d(camera_from_wall3d)
        x = p @ m[:3, :3].T + m[:3, 3]
        z = x[:, 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            uv = x[:, :2] / z
        uv = uv * [self.projector.fx, self.projector.fy] + [self.projector.cx, self.projector.cy]
        uv[z[:, 0] <= 0] = np.nan
        return uv

    @property
    def camera_from_projector3d(self) -> np.ndarray:
        return invert_rigid(self.projector_from_camera3d)

    # -- checks -------------------------------------------------------------------------------

    def check_applies(self, camera: Intrinsics | None, projector_size: tuple[int, int]) -> None:
        """Raise :class:`ConfigError` (one line, with the reason) unless this calibration is for
        this camera (same size, focal lengths within 1 %, principal point within 10 px) and a
        projector of ``projector_size`` ``(width, height)``."""
        pw, ph = (int(v) for v in projector_size)
        if self.projector.size != (pw, ph):
            raise ConfigError(
                f"the projector calibration is for a {self.projector.width}x{self.projector.height} "
                f"projector, this one is {pw}x{ph}: calibrate again at this resolution"
            )
        if camera is None:
            raise ConfigError("the projector calibration needs the camera's intrinsics (the camera pose)")
        c, k = self.camera, camera
        if c.size != k.size:
            raise ConfigError(
                f"the projector calibration was made with a {c.width}x{c.height} camera, this one is "
                f"{k.width}x{k.height}: calibrate again with this camera mode"
            )
        df = max(abs(k.fx / c.fx - 1.0), abs(k.fy / c.fy - 1.0))
        dc = math.hypot(k.cx - c.cx, k.cy - c.cy)
        if df > CAMERA_FOCAL_TOLERANCE or dc > CAMERA_CENTRE_TOLERANCE_PX:
            raise ConfigError(
                f"the projector calibration was made with another camera (focal {c.fx:.1f} px, centre "
                f"{c.cx:.1f},{c.cy:.1f}; this camera: {k.fx:.1f} px, {k.cx:.1f},{k.cy:.1f}): calibrate again"
            )

    # -- files --------------------------------------------------------------------------------

    def to_dict(self) -> dict:
        return {
            "projector": self.projector.to_dict(),
            "projector_from_camera3d": self.projector_from_camera3d.tolist(),
            "camera": self.camera.to_dict(),
            "rms_px": None if not math.isfinite(self.rms_px) else float(self.rms_px),
            "std": {k: float(v) for k, v in self.std.items()},
            "views": int(self.views),
        }

    @classmethod
    def from_dict(cls, d) -> ProjectorCalibration:
        if not isinstance(d, dict):
            raise ConfigError("projector_calibration must be an object")
        for key in ("projector", "projector_from_camera3d", "camera"):
            if key not in d:
                raise ConfigError(f"projector_calibration: missing {key!r}")
        try:
            m = np.asarray(d["projector_from_camera3d"], dtype=np.float64)
        except (TypeError, ValueError):
            raise ConfigError("projector_calibration.projector_from_camera3d must be a 4x4 matrix") from None
        if m.shape != (4, 4):
            raise ConfigError(f"projector_calibration.projector_from_camera3d must be 4x4, got {m.shape}")
        rms = d.get("rms_px")
        return cls(
            Intrinsics.from_dict(d["projector"]),
            m,
            Intrinsics.from_dict(d["camera"]),
            float("nan") if rms is None else float(rms),
            {str(k): float(v) for k, v in (d.get("std") or {}).items()},
            int(d.get("views", 0)),
        )
