"""A simulated IMU on the simulated rig: gyroscope and accelerometer samples of its trajectory.

The rig follows a trajectory: any object with ``wall3d_from_projector3d(t_s) -> (4, 4)`` (wall mm,
projector frame x right, y down, z forward); the camera is rigidly attached
(``wall3d_from_camera3d = wall3d_from_projector3d @ rig.projector_from_camera3d``) and the IMU is
mounted on the camera with a rotation ``imu_from_camera3d`` the system does not know (its
position does not matter to the gyro; the accelerometer is taken at the camera's origin).

Each sample, at true time ``t`` on the simulator's clock, holds:

* the body rate in the IMU frame (rad/s): central difference of the camera's rotation, plus a
  bias (constant, plus an optional random walk) and white noise of the given density;
* the specific force in the IMU frame (m/s^2): the camera origin's acceleration minus gravity
  (the wall frame's -y, 9.81 m/s^2), plus bias and noise.

It is stamped ``t + time_offset_s`` (the sensor's clock is off by that much) and becomes
readable ``latency_s`` after ``t`` (transport and filtering delay).  ``dropouts`` (true-time
intervals) lose samples, as a stalled sensor does; after ``disconnect_at_s`` nothing comes.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence

import numpy as np

from ..motion.imu_align import rotvec_from_matrix
from ..motion.sources import STALL_S, BaseMotionSource, MotionSample
from ..rig import RigModel, rotation_xyz

__all__ = ["SimImu", "GRAVITY_M_S2", "camera_rates"]

GRAVITY_M_S2 = 9.81
_H = 1e-3  # s: differentiation step (central differences, exact to ~1e-7 for smooth motion)


def camera_rates(trajectory, rig: RigModel, t_s, h: float = _H) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The camera's true motion at times ``t_s`` (scalar or ``(N,)``).

    Returns ``(omega_camera_rad_s, accel_wall_m_s2, wall3d_from_camera3d)``, shaped ``(N, 3)``,
    ``(N, 3)``, ``(N, 4, 4)`` (without the ``N`` axis for a scalar time): the body rate in the
    camera frame, the camera origin's acceleration in the wall frame, and the camera's pose.
    """
    ts = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    pc = np.asarray(rig.projector_from_camera3d, dtype=np.float64)
    m = np.array(
        [[trajectory.wall3d_from_projector3d(float(t + d)) @ pc for d in (-h, 0.0, h)] for t in ts]
    ).reshape(len(ts), 3, 4, 4)
    omega = rotvec_from_matrix(np.swapaxes(m[:, 0, :3, :3], 1, 2) @ m[:, 2, :3, :3]) / (2.0 * h)
    accel = (m[:, 0, :3, 3] - 2.0 * m[:, 1, :3, 3] + m[:, 2, :3, 3]) / (h * h) / 1000.0
    if np.ndim(t_s) == 0:
        return omega[0], accel[0], m[0, 1]
    return omega, accel, m[:, 1]


class SimImu(BaseMotionSource):
    """A simulated IMU as a :class:`mpar_addon.motion.sources.MotionSource`.

    Args:
        trajectory: the rig's motion (see the module docstring).
        rig: the rig (for ``projector_from_camera3d``).
        rate_hz: sample rate (200-1000 Hz for ordinary MEMS IMUs).
        gyro_noise_density: rad/s/sqrt(Hz) (per-sample std = density * sqrt(rate)); 1.7e-4 is
            0.01 deg/s/sqrt(Hz), a good MEMS gyro.
        gyro_bias_rad_s: ``(3,)`` constant bias, or ``None`` for a random one of ~0.3 deg/s per axis.
        gyro_bias_walk: rad/s^2/sqrt(Hz), the bias's random walk.
        accel_noise_density: m/s^2/sqrt(Hz).
        latency_s: delay between measuring a sample and being able to read it.
        imu_from_camera3d: ``(3, 3)`` mounting rotation (default: a few degrees off identity).
        time_offset_s: sensor clock minus the simulator's clock.
        clock: the simulator's clock, for :meth:`read_new` without an argument.
        t_start_s: the first sample's true time.
        dropouts: ``[(t0_s, t1_s), ...]`` true-time intervals whose samples are lost.
        disconnect_at_s: no sample from this true time on.
    """

    name = "sim imu"

    def __init__(
        self,
        trajectory,
        rig: RigModel | None = None,
        rate_hz: float = 400.0,
        gyro_noise_density: float = 1.7e-4,
        gyro_bias_rad_s: Sequence[float] | None = None,
        gyro_bias_walk: float = 0.0,
        accel_noise_density: float = 2e-3,
        latency_s: float = 0.004,
        imu_from_camera3d: np.ndarray | None = None,
        time_offset_s: float = 0.0,
        seed: int = 0,
        clock: Callable[[], float] | None = None,
        t_start_s: float = 0.0,
        dropouts: Sequence[tuple[float, float]] = (),
        disconnect_at_s: float | None = None,
        stall_s: float = STALL_S,
    ):
        self._now = -math.inf  # the time of the last read: the gate's clock (stall detection)
        self._external_clock = clock
        super().__init__(lambda: self._now, stall_s)
        self.trajectory = trajectory
        self.rig = rig or RigModel.default()
        if not 1.0 <= float(rate_hz) <= 10000.0:
            raise ValueError(f"rate_hz must be in [1, 10000], got {rate_hz}")
        self.rate_hz = float(rate_hz)
        self.rng = np.random.default_rng(seed)
        r = (
            rotation_xyz(2.0, -1.5, 1.0)
            if imu_from_camera3d is None
            else np.asarray(imu_from_camera3d, float)
        )
        if r.shape != (3, 3):
            raise ValueError(f"imu_from_camera3d must have shape (3, 3), got {r.shape}")
        self.imu_from_camera3d = r
        self.gyro_bias_rad_s = (
            self.rng.normal(0.0, math.radians(0.3), 3)
            if gyro_bias_rad_s is None
            else np.asarray(gyro_bias_rad_s, dtype=np.float64).reshape(3)
        )
        self.accel_bias_m_s2 = self.rng.normal(0.0, 0.05, 3)
        self._gyro_sigma = float(gyro_noise_density) * math.sqrt(self.rate_hz)
        self._accel_sigma = float(accel_noise_density) * math.sqrt(self.rate_hz)
        self._walk_sigma = float(gyro_bias_walk) / math.sqrt(self.rate_hz)
        self.latency_s = float(latency_s)
        self.time_offset_s = float(time_offset_s)
        self.t_start_s = float(t_start_s)
        self.dropouts = [(float(a), float(b)) for a, b in dropouts]
        self.disconnect_at_s = disconnect_at_s
        self._k = 0
        self._bias = self.gyro_bias_rad_s.copy()

    def samples_at(self, t_s) -> list[MotionSample]:
        """The samples measured at true times ``t_s`` ``(N,)`` (noise drawn now), stamped on the
        sensor's clock."""
        t = np.asarray(t_s, dtype=np.float64).reshape(-1)
        if len(t) == 0:
            return []
        omega, accel_wall, cam = camera_rates(self.trajectory, self.rig, t)
        # specific force in the camera frame: R^T (a - g), gravity along the wall's -y
        force = np.einsum("nji,nj->ni", cam[:, :3, :3], accel_wall - np.array([0.0, -GRAVITY_M_S2, 0.0]))
        n = len(t)
        if self._walk_sigma:
            walk = np.cumsum(self.rng.normal(0.0, self._walk_sigma, (n, 3)), axis=0)
            bias, self._bias = self._bias + walk, self._bias + walk[-1]
        else:
            bias = np.broadcast_to(self._bias, (n, 3))
        gyro = omega @ self.imu_from_camera3d.T + bias + self.rng.normal(0.0, self._gyro_sigma, (n, 3))
        accel = (
            force @ self.imu_from_camera3d.T
            + self.accel_bias_m_s2
            + self.rng.normal(0, self._accel_sigma, (n, 3))
        )
        return [
            MotionSample(float(ti) + self.time_offset_s, gi, ai)
            for ti, gi, ai in zip(t, gyro, accel, strict=True)
        ]

    def _lost(self, t_s: float) -> bool:
        if self.disconnect_at_s is not None and t_s >= self.disconnect_at_s:
            return True
        return any(a <= t_s < b for a, b in self.dropouts)

    def _pull(self) -> list[MotionSample]:
        due = []
        while True:
            t = self.t_start_s + self._k / self.rate_hz
            if t + self.latency_s > self._now:
                break
            self._k += 1
            if not self._lost(t):
                due.append(t)
        if self.disconnect_at_s is not None and self._now >= self.disconnect_at_s + self.latency_s:
            self.disconnected = True
        return self.samples_at(due)

    def read_new(self, now_s: float | None = None) -> list[MotionSample]:
        """Samples readable by ``now_s`` (default: the clock given) that were not read yet."""
        if now_s is None:
            if self._external_clock is None:
                raise ValueError("SimImu.read_new needs now_s when no clock was given")
            now_s = self._external_clock()
        self._now = float(now_s)
        return super().read_new()
