"""The rig's pose predicted to the time a projector frame is shown.

A projector frame computed from the camera frame captured at ``t`` is shown at ``t + latency``
(50-100 ms on ordinary hardware); a rig moving content over the wall at 0.4 m/s has moved it
20-40 mm by then.  The session therefore draws each frame for the pose the rig will have when it
is shown: the measured pose extrapolated by a filtered velocity.

Two predictors, one per kind of registration:

* :class:`PosePredictor` (camera intrinsics known): the camera's rigid 6-DoF pose
  ``wall3d_from_camera3d`` (4x4, mm).  Rotation is filtered as a body-frame angular velocity
  (rad/s, camera axes), translation as a velocity of the camera centre in the wall frame (mm/s).
* :class:`PointPredictor` (no intrinsics): the wall points (mm) seen at four fixed camera pixels,
  ``(4, 2)``, from which ``camera_from_wall`` follows.

Motion model (both): constant velocity between frames, an alpha-beta filter (the steady-state
Kalman filter of a white-noise-acceleration model), per component, with the same gains on every
component so that the correlated noise of the pose fit (a small turn and a small sideways shift
look alike in the image) keeps cancelling in the prediction as it does in the measurement.
``alpha`` pulls the state towards each measurement, ``beta`` the velocity (low ``beta``: velocity
averaged over more frames, less noise and hand tremor, more lag after an acceleration).

The prediction starts from the latest *measurement* (no added lag at zero latency) and adds the
filtered velocity times the horizon.  A rig that stops must stay still: the extrapolated
displacement on the wall ``D`` (mm) is shrunk by ``D^2 / (D^2 + still_mm^2)``, so displacements
of the size of the measurement noise (a still rig: ~0.1 mm) are suppressed and real motion
(several mm) passes.

How a rotation-rate sensor (a gyro) plugs in: :meth:`PosePredictor.set_rotation_source` takes a
callable ``fn(t0_s, t1_s) -> camera0_from_camera1`` returning the rotation of the camera between
two times as a 3x3 matrix in the camera's own frame at ``t0_s`` (what integrating the gyro's
body-frame rates from ``t0_s`` to ``t1_s``, after the camera-IMU alignment, gives):
``R_wall_from_camera(t1) = R_wall_from_camera(t0) @ camera0_from_camera1``.  It returns ``None``
when it cannot cover the interval (samples missing, sensor stalled); the filter's own angular
velocity is then used.  With a source set, :meth:`PosePredictor.predict` takes the rotation from
the latest measurement's time to the target time from it; translation is still extrapolated from
vision, unless :meth:`PosePredictor.set_translation_source` gives a callable
``fn(t0_s, t1_s) -> (3,) | None`` returning the camera centre's displacement in wall mm (an
accelerometer-aided velocity; ``None``: the filter's own velocity).

Conventions: times in seconds on the camera frames' clock; rotation vectors in radians.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import numpy as np

from ..errors import ConfigError

#: ``fn(t0_s, t1_s) -> camera0_from_camera1 (3, 3) | None``: see the module docstring.
RotationSource = Callable[[float, float], "np.ndarray | None"]

#: ``fn(t0_s, t1_s) -> displacement (3,) | None``: the camera centre's move in wall mm.
TranslationSource = Callable[[float, float], "np.ndarray | None"]

#: velocities are forgotten after a gap this long between measurements (s)
MAX_GAP_S = 0.25

# camera rays (normalised image coordinates) whose wall points measure the predicted displacement
_RAYS = np.array([[0.0, 0.0, 1.0], [0.4, 0.0, 1.0], [0.0, 0.3, 1.0]])


def matrix_from_rotvec(rotvec: np.ndarray) -> np.ndarray:
    """3x3 rotation from a rotation vector ``(3,)`` (radians, axis times angle)."""
    return cv2.Rodrigues(np.asarray(rotvec, dtype=np.float64).reshape(3, 1))[0]


def rotvec_from_matrix(rotation: np.ndarray) -> np.ndarray:
    """Rotation vector ``(3,)`` (radians, angle in [0, pi]) of a 3x3 rotation.

    Not ``cv2.Rodrigues``: it returns zero for angles below ~1e-5 rad, which would put a
    deadband into the filter's residuals (a limit cycle of ~1e-4 rad/s in the rate)."""
    r = np.asarray(rotation, dtype=np.float64)
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    c = max(-1.0, min(1.0, (r[0, 0] + r[1, 1] + r[2, 2] - 1.0) / 2.0))
    th = math.acos(c)
    if th < 1e-4:  # sin(th) ~ th: the antisymmetric part is the vector (error ~th^3)
        return w / 2.0
    if th > math.pi - 1e-4:  # near pi the antisymmetric part vanishes: use the symmetric one
        b = (r + np.eye(3)) / 2.0
        axis = b[int(np.argmax(np.diag(b)))]
        return th * axis / np.linalg.norm(axis)
    return w * (th / (2.0 * math.sin(th)))


def _check_gains(alpha: float, beta: float, still_mm: float) -> None:
    if not (0.0 < alpha <= 1.0):
        raise ConfigError(f"predictor alpha must be in (0, 1], got {alpha}")
    if not (0.0 <= beta <= 1.0):
        raise ConfigError(f"predictor beta must be in [0, 1], got {beta}")
    if not (math.isfinite(still_mm) and still_mm >= 0.0):
        raise ConfigError(f"predictor still_mm must be >= 0, got {still_mm}")


def still_gain(displacement_mm: float, still_mm: float) -> float:
    """The share of an extrapolated displacement kept: ``D^2 / (D^2 + still_mm^2)`` (1 when
    ``still_mm`` is 0)."""
    if still_mm <= 0.0:
        return 1.0
    d2 = displacement_mm * displacement_mm
    return d2 / (d2 + still_mm * still_mm)


class PosePredictor:
    """Constant-velocity alpha-beta filter on ``wall3d_from_camera3d`` (see the module docstring).

    Args:
        alpha: position gain, (0, 1].
        beta: velocity gain, [0, 1] (0: no velocity, no prediction).
        still_mm: displacement on the wall (mm) below which an extrapolation is suppressed.
        max_horizon_s: predictions further ahead than this are clamped to it (s).
    """

    def __init__(
        self, alpha: float = 0.6, beta: float = 0.4, still_mm: float = 0.6, max_horizon_s: float = 0.25
    ):
        _check_gains(alpha, beta, still_mm)
        self.alpha, self.beta, self.still_mm = float(alpha), float(beta), float(still_mm)
        self.max_horizon_s = float(max_horizon_s)
        self._rotation_source: RotationSource | None = None
        self._translation_source: TranslationSource | None = None
        self.reset()

    def reset(self) -> None:
        """Forget the motion (after a jump, a hold or a blank: the next measurement starts over)."""
        self._t: float | None = None
        self._r = np.eye(3)  # filtered rotation, wall3d_from_camera3d
        self._p = np.zeros(3)  # filtered camera centre, wall mm
        self._w = np.zeros(3)  # angular velocity, rad/s, camera axes
        self._v = np.zeros(3)  # velocity of the camera centre, mm/s, wall axes
        self._meas: np.ndarray | None = None  # the latest measurement, 4x4
        self._n = 0

    def set_rotation_source(self, fn: RotationSource | None) -> None:
        """Take the rotation between the latest measurement and the target time from ``fn``
        (a gyro; see the module docstring), or from the filter again with ``None``."""
        if fn is not None and not callable(fn):
            raise ConfigError(f"rotation source must be callable fn(t0_s, t1_s), got {type(fn).__name__}")
        self._rotation_source = fn

    def set_translation_source(self, fn: TranslationSource | None) -> None:
        """Take the camera centre's displacement (wall mm) between the latest measurement and the
        target time from ``fn(t0_s, t1_s) -> (3,) | None`` (an accelerometer-aided velocity), or
        from the filter again with ``None``."""
        if fn is not None and not callable(fn):
            raise ConfigError(f"translation source must be callable fn(t0_s, t1_s), got {type(fn).__name__}")
        self._translation_source = fn

    @property
    def ready(self) -> bool:
        """Whether a velocity has been measured (two measurements since the last reset)."""
        return self._n >= 2

    @property
    def angular_velocity_rad_s(self) -> np.ndarray:
        """Filtered angular velocity ``(3,)``, rad/s, camera axes."""
        return self._w.copy()

    @property
    def velocity_mm_s(self) -> np.ndarray:
        """Filtered velocity of the camera centre ``(3,)``, mm/s, wall axes."""
        return self._v.copy()

    def update(self, t_s: float, wall3d_from_camera3d: np.ndarray) -> None:
        """Add the pose measured from the camera frame captured at ``t_s`` (4x4 rigid, mm)."""
        m = np.asarray(wall3d_from_camera3d, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"wall3d_from_camera3d must be (4, 4), got {m.shape}")
        t = float(t_s)
        r_meas, p_meas = m[:3, :3], m[:3, 3]
        dt = None if self._t is None else t - self._t
        if dt is None or not (0.0 < dt <= MAX_GAP_S):
            self._r, self._p = r_meas.copy(), p_meas.copy()
            self._w[:] = 0.0
            self._v[:] = 0.0
            self._n = 1
        else:
            r_pred = self._r @ matrix_from_rotvec(self._w * dt)
            p_pred = self._p + self._v * dt
            res_r = rotvec_from_matrix(r_pred.T @ r_meas)
            res_p = p_meas - p_pred
            a, b = self.alpha, self.beta  # the velocity starts from 0: no kick from one noisy pair
            self._r = r_pred @ matrix_from_rotvec(a * res_r)
            self._p = p_pred + a * res_p
            self._w = self._w + (b / dt) * res_r
            self._v = self._v + (b / dt) * res_p
            self._n += 1
        self._t = t
        self._meas = m.copy()

    def predict(self, t_target_s: float) -> np.ndarray | None:
        """``wall3d_from_camera3d`` (4x4) expected at ``t_target_s``, or ``None`` before any
        measurement.  Without a velocity yet (or with a still rig) it is the latest measurement."""
        if self._meas is None:
            return None
        h = min(max(float(t_target_s) - self._t, 0.0), self.max_horizon_s)
        out = self._meas.copy()
        if h <= 0.0:
            return out
        inc_r = None
        if self._rotation_source is not None:
            inc_r = self._rotation_source(self._t, self._t + h)
        if inc_r is None:
            if self._n < 2:
                return out
            inc_r = matrix_from_rotvec(self._w * h)
        else:
            inc_r = np.asarray(inc_r, dtype=np.float64)
            if inc_r.shape != (3, 3):
                raise ValueError(f"rotation source must return (3, 3), got {inc_r.shape}")
        dp = self._translation_source(self._t, self._t + h) if self._translation_source is not None else None
        if dp is None:
            dp = self._v * h if self._n >= 2 else np.zeros(3)
        else:
            dp = np.asarray(dp, dtype=np.float64)
            if dp.shape != (3,):
                raise ValueError(f"translation source must return (3,), got {dp.shape}")
        r0, p0 = out[:3, :3], out[:3, 3]
        r1, p1 = r0 @ inc_r, p0 + dp
        g = still_gain(_wall_displacement_mm(r0, p0, r1, p1), self.still_mm)
        if g < 1.0:
            # a still rig: start from the filtered pose instead of the latest measurement as far as
            # the rig is still (the filter averages the fit's frame-to-frame noise; moving, it lags)
            if self._n >= 2:
                r0 = r0 @ matrix_from_rotvec((1.0 - g) * rotvec_from_matrix(r0.T @ self._r))
                p0 = p0 + (1.0 - g) * (self._p - p0)
            inc_r = matrix_from_rotvec(g * rotvec_from_matrix(inc_r))
            r1, p1 = r0 @ inc_r, p0 + g * dp
        out[:3, :3], out[:3, 3] = r1, p1
        return out


def _wall_displacement_mm(r0: np.ndarray, p0: np.ndarray, r1: np.ndarray, p1: np.ndarray) -> float:
    """Largest move (mm) of the wall points seen along a few camera rays between two poses."""
    d0, d1 = _RAYS @ r0.T, _RAYS @ r1.T
    with np.errstate(divide="ignore", invalid="ignore"):
        x0 = p0[:2] - d0[:, :2] * (p0[2] / d0[:, 2:3])
        x1 = p1[:2] - d1[:, :2] * (p1[2] / d1[:, 2:3])
    d = np.linalg.norm(x1 - x0, axis=1)
    d = d[np.isfinite(d)]
    return float(d.max()) if d.size else 0.0


class PointPredictor:
    """The same filter on ``(N, 2)`` wall points (mm): the rig without camera intrinsics.

    The session tracks the wall points seen at four fixed camera pixels (``camera_from_wall``
    follows from them exactly); each coordinate is one alpha-beta filter with the same gains.
    """

    def __init__(
        self, alpha: float = 0.6, beta: float = 0.4, still_mm: float = 0.6, max_horizon_s: float = 0.25
    ):
        _check_gains(alpha, beta, still_mm)
        self.alpha, self.beta, self.still_mm = float(alpha), float(beta), float(still_mm)
        self.max_horizon_s = float(max_horizon_s)
        self.reset()

    def reset(self) -> None:
        self._t: float | None = None
        self._x: np.ndarray | None = None
        self._v: np.ndarray | None = None
        self._meas: np.ndarray | None = None
        self._n = 0

    @property
    def ready(self) -> bool:
        return self._n >= 2

    def update(self, t_s: float, points_mm: np.ndarray) -> None:
        """Add the points ``(N, 2)`` mm measured from the camera frame captured at ``t_s``."""
        z = np.asarray(points_mm, dtype=np.float64)
        if z.ndim != 2 or z.shape[1] != 2:
            raise ValueError(f"points_mm must be (N, 2), got {z.shape}")
        t = float(t_s)
        dt = None if self._t is None else t - self._t
        if dt is None or self._x is None or self._x.shape != z.shape or not (0.0 < dt <= MAX_GAP_S):
            self._x, self._v, self._n = z.copy(), np.zeros_like(z), 1
        else:
            pred = self._x + self._v * dt
            res = z - pred
            a, b = self.alpha, self.beta
            self._x = pred + a * res
            self._v = self._v + (b / dt) * res
            self._n += 1
        self._t = t
        self._meas = z.copy()

    def predict(self, t_target_s: float) -> np.ndarray | None:
        """The points ``(N, 2)`` expected at ``t_target_s``, or ``None`` before any measurement."""
        if self._meas is None:
            return None
        h = min(max(float(t_target_s) - self._t, 0.0), self.max_horizon_s)
        if h <= 0.0 or self._n < 2:
            return self._meas.copy()
        dp = self._v * h
        g = still_gain(float(np.linalg.norm(dp, axis=1).max()), self.still_mm)
        return self._meas + g * dp
