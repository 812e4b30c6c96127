"""Rig trajectories continuous in time, for the timed simulator and the simulated motion sensors.

A trajectory is any object with ``wall3d_from_projector3d(t_s) -> (4, 4)`` (wall mm, the
projector's pose at time ``t_s`` seconds, smooth in ``t_s``; the camera's pose follows from the
rig's ``projector_from_camera3d``).  Rates (a gyro's, the floor predictor's) are taken from this
one function, numerically or analytically, so it is the only thing a trajectory must provide.

* :class:`StillTrajectory`: one pose.
* :class:`HandHeldTrajectory`: walking along the wall at ~2 m, aim wobble of a few degrees at
  0.2-0.5 Hz, a walker's vertical bob, physiological tremor (~0.05 deg at 7-10 Hz); the
  content moves over the wall at ~0.4 m/s, up to ~0.8 m/s.
* :class:`RobotTrajectory`: a base moving along the wall and stopping, minimum-jerk
  (acceleration-limited) moves with dwells, and a little vibration.
"""

from __future__ import annotations

import math

import numpy as np

from ..rig import RigModel
from ..tags import TagLayout
from .rig import default_layout, footprint_mm, pose_facing_wall


def _picture_offset_mm(rig: RigModel, distance_mm: float) -> np.ndarray:
    """Where the picture's centre lands relative to the projector's x, y (mm; lens shift) when it
    faces the wall squarely from ``distance_mm``."""
    fp = footprint_mm(rig, pose_facing_wall([0.0, 0.0, distance_mm]))
    return fp.mean(axis=0)


class StillTrajectory:
    """The rig standing still at ``wall3d_from_projector3d`` (4x4)."""

    def __init__(self, wall3d_from_projector3d: np.ndarray):
        m = np.asarray(wall3d_from_projector3d, dtype=np.float64)
        if m.shape != (4, 4):
            raise ValueError(f"wall3d_from_projector3d must be (4, 4), got {m.shape}")
        self._pose = m.copy()

    def wall3d_from_projector3d(self, t_s: float) -> np.ndarray:
        return self._pose.copy()


class HandHeldTrajectory:
    """A person walking along the wall holding the rig (see the module docstring).

    The picture's centre walks along x over the middle of the tagged area, at up to
    ``walk_mm_s`` (a slow sine, a turn every ~8 s), with a vertical bob; the aim wobbles by up
    to ``wobble_deg`` (two incommensurate sines per axis, 0.2-0.5 Hz) and trembles by
    ``tremor_deg`` (7-10 Hz); the distance to the wall sways by ``distance_sway_mm`` (0.1-0.2 Hz).
    Every frequency and phase is drawn from ``seed``.
    """

    def __init__(
        self,
        layout: TagLayout | None = None,
        rig: RigModel | None = None,
        seed: int = 0,
        distance_mm: float = 2000.0,
        walk_mm_s: float = 400.0,
        wobble_deg: float = 3.0,
        tremor_deg: float = 0.05,
        bob_mm: float = 2.0,
        distance_sway_mm: float = 80.0,
    ):
        layout = layout or default_layout()
        self.rig = rig or RigModel.default()
        rng = np.random.default_rng(seed)
        corners = layout.all_corners_mm()
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        self._centre = (lo + hi) / 2.0
        self._walk_amp = 0.25 * (hi[0] - lo[0])  # ~1 m each way on the default wall
        self._walk_w = walk_mm_s / self._walk_amp  # peak speed walk_mm_s
        self._walk_phase = rng.uniform(0, 2 * math.pi)
        self.distance_mm = float(distance_mm)
        self._offset = _picture_offset_mm(self.rig, self.distance_mm)
        self._wob = [
            (wobble_deg * a, 2 * math.pi * rng.uniform(0.2, 0.5), rng.uniform(0, 2 * math.pi))
            for a in (0.6, 0.4, 0.6, 0.4)
        ]  # yaw (2 terms), pitch (2 terms)
        self._roll = (1.0, 2 * math.pi * rng.uniform(0.2, 0.4), rng.uniform(0, 2 * math.pi))
        self._tremor = [
            (tremor_deg, 2 * math.pi * rng.uniform(7.0, 10.0), rng.uniform(0, 2 * math.pi)) for _ in range(3)
        ]
        self._bob = (bob_mm, 2 * math.pi * rng.uniform(1.6, 2.0), rng.uniform(0, 2 * math.pi))
        self._dist = (
            float(distance_sway_mm),
            2 * math.pi * rng.uniform(0.1, 0.2),
            rng.uniform(0, 2 * math.pi),
        )

    @staticmethod
    def _s(term, t):
        a, w, p = term
        return a * math.sin(w * t + p)

    def wall3d_from_projector3d(self, t_s: float) -> np.ndarray:
        t = float(t_s)
        x = self._centre[0] + self._walk_amp * math.sin(self._walk_w * t + self._walk_phase)
        y = self._centre[1] + self._s(self._bob, t)
        d = self.distance_mm + self._s(self._dist, t)
        yaw = self._s(self._wob[0], t) + self._s(self._wob[1], t) + self._s(self._tremor[0], t)
        pitch = self._s(self._wob[2], t) + self._s(self._wob[3], t) + self._s(self._tremor[1], t)
        roll = self._s(self._roll, t) + self._s(self._tremor[2], t)
        px, py = np.array([x, y]) - self._offset
        return pose_facing_wall([px, py, d], yaw, pitch, roll)


def _min_jerk(u: float) -> float:
    """Minimum-jerk step 0 -> 1 over u in [0, 1] (peak speed 1.875, peak acceleration 5.77)."""
    u = min(max(u, 0.0), 1.0)
    return u * u * u * (10.0 + u * (-15.0 + 6.0 * u))


class RobotTrajectory:
    """A robot base carrying the rig along the wall (see the module docstring).

    It moves ``stroke_mm`` along x in ``move_s`` seconds (minimum-jerk: peak speed
    1.875 stroke/move_s, peak acceleration 5.77 stroke/move_s^2 - 375 mm/s and 230 mm/s^2 by
    default), dwells ``dwell_s``, and comes back, for ever; its mast vibrates by
    ``vibration_deg`` at 12-16 Hz and ``vibration_mm`` at 18-24 Hz.  ``seed`` picks the phases.
    """

    def __init__(
        self,
        layout: TagLayout | None = None,
        rig: RigModel | None = None,
        seed: int = 0,
        distance_mm: float = 1800.0,
        stroke_mm: float = 1000.0,
        move_s: float = 5.0,
        dwell_s: float = 1.5,
        vibration_deg: float = 0.004,
        vibration_mm: float = 0.05,
    ):
        layout = layout or default_layout()
        self.rig = rig or RigModel.default()
        rng = np.random.default_rng(seed)
        corners = layout.all_corners_mm()
        lo, hi = corners.min(axis=0), corners.max(axis=0)
        self._start = np.array([(lo[0] + hi[0]) / 2.0 - stroke_mm / 2.0, (lo[1] + hi[1]) / 2.0])
        self.stroke_mm, self.move_s, self.dwell_s = float(stroke_mm), float(move_s), float(dwell_s)
        self.distance_mm = float(distance_mm)
        self._offset = _picture_offset_mm(self.rig, self.distance_mm)
        # start part-way through a dwell, so a short run has a start, a cruise and a stop
        self._t0 = rng.uniform(0.3, 0.8) * self.dwell_s
        self._vib = [
            (vibration_deg, 2 * math.pi * rng.uniform(12.0, 16.0), rng.uniform(0, 2 * math.pi))
            for _ in range(2)
        ]
        self._vib_mm = [
            (vibration_mm, 2 * math.pi * rng.uniform(18.0, 24.0), rng.uniform(0, 2 * math.pi))
            for _ in range(2)
        ]

    def _x(self, t: float) -> float:
        period = 2.0 * (self.move_s + self.dwell_s)
        u = (t + self._t0) % period
        # dwell, move out, dwell, move back
        if u < self.dwell_s:
            return 0.0
        u -= self.dwell_s
        if u < self.move_s:
            return self.stroke_mm * _min_jerk(u / self.move_s)
        u -= self.move_s
        if u < self.dwell_s:
            return self.stroke_mm
        u -= self.dwell_s
        return self.stroke_mm * (1.0 - _min_jerk(u / self.move_s))

    def wall3d_from_projector3d(self, t_s: float) -> np.ndarray:
        t = float(t_s)
        s = HandHeldTrajectory._s
        x = self._start[0] + self._x(t) + s(self._vib_mm[0], t)
        y = self._start[1] + s(self._vib_mm[1], t)
        yaw, pitch = s(self._vib[0], t), s(self._vib[1], t)
        px, py = np.array([x, y]) - self._offset
        return pose_facing_wall([px, py, self.distance_mm], yaw, pitch, 0.0)


def picture_centre_mm(rig: RigModel, trajectory, t_s: float) -> np.ndarray:
    """Where the picture's centre lands on the wall at ``t_s`` (mm, ``(2,)``)."""
    return footprint_mm(rig, trajectory.wall3d_from_projector3d(t_s)).mean(axis=0)


def make_trajectory(name: str, layout: TagLayout | None = None, rig: RigModel | None = None, seed: int = 0):
    """``"still"``, ``"handheld"``, ``"aiming"`` or ``"robot"`` (the still rig stands where the
    hand-held walk starts; ``"aiming"`` is the hand-held walk with the aim swung around the wall,
    8 degrees of wobble and 300 mm of distance sway: the motion a projector self-calibration
    needs, docs/CALIBRATION.md)."""
    if name == "handheld":
        return HandHeldTrajectory(layout, rig, seed)
    if name == "aiming":
        return HandHeldTrajectory(layout, rig, seed, wobble_deg=8.0, distance_sway_mm=300.0)
    if name == "robot":
        return RobotTrajectory(layout, rig, seed)
    if name == "still":
        return StillTrajectory(HandHeldTrajectory(layout, rig, seed).wall3d_from_projector3d(0.0))
    raise ValueError(f"unknown trajectory {name!r} (still, handheld, aiming, robot)")


def constant_velocity_pose(
    trajectory, t_s: float, t_target_s: float, rig: RigModel, h_s: float = 1e-4
) -> np.ndarray:
    """``wall3d_from_projector3d`` at ``t_target_s`` extrapolated from the TRUE pose at ``t_s`` at
    its true (instantaneous) velocity, the camera's body-frame angular velocity and the velocity of
    its centre held: the floor of any predictor that extrapolates a pose at constant velocity."""
    from ..motion.predict import matrix_from_rotvec, rotvec_from_matrix

    pc = rig.projector_from_camera3d
    c0 = trajectory.wall3d_from_projector3d(t_s - h_s) @ pc
    c1 = trajectory.wall3d_from_projector3d(t_s + h_s) @ pc
    c = trajectory.wall3d_from_projector3d(t_s) @ pc
    w = rotvec_from_matrix(c0[:3, :3].T @ c1[:3, :3]) / (2 * h_s)
    v = (c1[:3, 3] - c0[:3, 3]) / (2 * h_s)
    dt = t_target_s - t_s
    out = c.copy()
    out[:3, :3] = c[:3, :3] @ matrix_from_rotvec(w * dt)
    out[:3, 3] = c[:3, 3] + v * dt
    return out @ np.linalg.inv(pc)
