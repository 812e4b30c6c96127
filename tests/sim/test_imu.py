"""The simulated IMU: its rates are the trajectory's, in its own frame, with its clock and latency."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.motion.imu_align import matrix_from_rotvec
from mpar_addon.motion.sources import MotionSource
from mpar_addon.rig import RigModel, rotation_xyz
from mpar_addon.sim.imu import GRAVITY_M_S2, SimImu, camera_rates
from mpar_addon.sim.rig import pose_facing_wall


class WobbleTrajectory:
    """A hand-held sweep for tests: walking along the wall at ~2 m, aim wobbling by a few degrees at
    0.2-0.5 Hz about all three axes, tremor of ~0.05 deg at 7-10 Hz."""

    def __init__(
        self, seed: int = 0, speed_mm_s: float = 300.0, wobble_deg: float = 3.0, tremor_deg: float = 0.05
    ):
        rng = np.random.default_rng(seed)
        self.speed = speed_mm_s
        self.wobble = [
            (wobble_deg * rng.uniform(0.6, 1.0), rng.uniform(0.2, 0.5), rng.uniform(0, 2 * math.pi))
            for _ in range(3)
        ]
        self.tremor = [(tremor_deg, rng.uniform(7.0, 10.0), rng.uniform(0, 2 * math.pi)) for _ in range(3)]

    def angles_deg(self, t: float) -> np.ndarray:
        return np.array(
            [
                a * math.sin(2 * math.pi * f * t + p) + b * math.sin(2 * math.pi * g * t + q)
                for (a, f, p), (b, g, q) in zip(self.wobble, self.tremor, strict=True)
            ]
        )

    def wall3d_from_projector3d(self, t_s: float) -> np.ndarray:
        yaw, pitch, roll = self.angles_deg(t_s)
        return pose_facing_wall(
            [self.speed * t_s, 1000.0 + 50.0 * math.sin(0.7 * t_s), 2000.0], yaw, pitch, roll
        )


class SpinTrajectory:
    """Constant rotation about one camera axis (rad/s vector in the camera frame), at rest otherwise."""

    def __init__(self, rig: RigModel, omega_camera_rad_s):
        self.rig = rig
        self.omega = np.asarray(omega_camera_rad_s, dtype=np.float64)
        self.start = pose_facing_wall([0.0, 0.0, 2000.0]) @ rig.projector_from_camera3d

    def wall3d_from_projector3d(self, t_s: float) -> np.ndarray:
        cam = self.start.copy()
        cam[:3, :3] = self.start[:3, :3] @ matrix_from_rotvec(self.omega * t_s)
        return cam @ np.linalg.inv(self.rig.projector_from_camera3d)


def test_a_still_rig_reads_bias_and_gravity():
    rig = RigModel.default()
    traj = SpinTrajectory(rig, [0.0, 0.0, 0.0])
    imu = SimImu(
        traj,
        rig,
        rate_hz=500,
        gyro_noise_density=0,
        accel_noise_density=0,
        gyro_bias_rad_s=[0.01, -0.02, 0.03],
        imu_from_camera3d=np.eye(3),
        latency_s=0,
    )
    s = imu.read_new(1.0)
    assert len(s) == 501
    np.testing.assert_allclose(s[0].gyro_rad_s, [0.01, -0.02, 0.03], atol=1e-9)
    assert np.linalg.norm(s[0].accel_m_s2 - imu.accel_bias_m_s2) == pytest.approx(GRAVITY_M_S2, abs=1e-6)
    # the camera is pitched up 6 deg on a level projector: gravity is mostly along camera +y (down)
    f = s[0].accel_m_s2 - imu.accel_bias_m_s2
    assert f[1] < -9.7  # specific force points up = camera -y


def test_rates_are_body_rates_in_the_imu_frame():
    rig = RigModel.default()
    omega = np.array([0.1, -0.3, 0.2])
    r = rotation_xyz(3.0, -2.0, 1.0)
    imu = SimImu(
        SpinTrajectory(rig, omega),
        rig,
        rate_hz=1000,
        gyro_noise_density=0,
        gyro_bias_rad_s=[0, 0, 0],
        imu_from_camera3d=r,
        latency_s=0,
    )
    s = imu.read_new(0.5)
    np.testing.assert_allclose(s[-1].gyro_rad_s, r @ omega, atol=1e-6)
    w, _, _ = camera_rates(SpinTrajectory(rig, omega), rig, 0.2)
    np.testing.assert_allclose(w, omega, atol=1e-7)


def test_latency_offset_and_pacing():
    rig = RigModel.default()
    imu = SimImu(WobbleTrajectory(), rig, rate_hz=400, latency_s=0.010, time_offset_s=0.012)
    assert isinstance(imu, MotionSource)
    assert imu.read_new(0.0095) == []
    first = imu.read_new(0.0101)
    assert len(first) == 1 and first[0].t_s == pytest.approx(0.012)
    more = imu.read_new(0.1101)
    assert len(more) == 40  # true times 0.0025 .. 0.1000, each readable 10 ms later
    assert more[-1].t_s == pytest.approx(0.100 + 0.012)
    assert imu.read_new(0.1101) == []  # nothing twice
    assert imu.stats()["accepted"] == 41


def test_noise_has_the_density_given():
    rig = RigModel.default()
    imu = SimImu(
        SpinTrajectory(rig, [0, 0, 0]),
        rig,
        rate_hz=400,
        gyro_noise_density=1e-3,
        gyro_bias_rad_s=[0, 0, 0],
        latency_s=0,
        seed=3,
    )
    g = np.array([s.gyro_rad_s for s in imu.read_new(3.0)])
    assert np.std(g) == pytest.approx(1e-3 * math.sqrt(400), rel=0.08)


def test_dropout_stalls_and_disconnect_is_flagged():
    rig = RigModel.default()
    imu = SimImu(
        WobbleTrajectory(), rig, rate_hz=400, latency_s=0, dropouts=[(0.5, 0.7)], disconnect_at_s=1.0
    )
    imu.read_new(0.5)
    assert not imu.stats()["stalled"]
    assert imu.read_new(0.65) == []
    assert imu.stats()["stalled"]  # 150 ms without a sample
    assert len(imu.read_new(0.8)) == 41  # 0.7 .. 0.8 inclusive
    assert not imu.stats()["stalled"]
    assert imu.read_new(1.05)[-1].t_s < 1.0
    assert imu.read_new(1.5) == []
    st = imu.stats()
    assert st["disconnected"] and st["stalled"]


def test_bad_arguments():
    with pytest.raises(ValueError, match="rate_hz"):
        SimImu(WobbleTrajectory(), rate_hz=0)
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        SimImu(WobbleTrajectory(), imu_from_camera3d=np.eye(4))
    with pytest.raises(ValueError, match="now_s"):
        SimImu(WobbleTrajectory()).read_new()
