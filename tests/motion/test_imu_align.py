"""IMU-to-camera rotation, clock offset and gyro bias from gyro versus visual angular rates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.motion.imu_align import (
    estimate_alignment,
    gyro_interval_means,
    matrix_from_rotvec,
    rotvec_from_matrix,
    visual_rates,
)
from mpar_addon.rig import RigModel, rotation_xyz
from mpar_addon.sim.imu import SimImu
from tests.sim.test_imu import SpinTrajectory, WobbleTrajectory


def angle_deg(r_a: np.ndarray, r_b: np.ndarray) -> float:
    return math.degrees(np.linalg.norm(rotvec_from_matrix(r_a.T @ r_b)))


def camera_track(traj, rig, seconds=10.0, fps=30.0, rot_noise_deg=0.02, seed=0):
    """Camera poses at ``fps`` with rotation noise, as vision would measure them."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, seconds, 1.0 / fps)
    poses = []
    for ti in t:
        m = traj.wall3d_from_projector3d(ti) @ rig.projector_from_camera3d
        m[:3, :3] = m[:3, :3] @ matrix_from_rotvec(rng.normal(0, math.radians(rot_noise_deg), 3))
        poses.append(m)
    return t, np.array(poses)


def gyro_track(imu, seconds):
    s = imu.read_new(seconds + 1.0)
    return np.array([x.t_s for x in s]), np.array([x.gyro_rad_s for x in s])


def test_rotvec_round_trip_and_shapes():
    rng = np.random.default_rng(1)
    v = rng.normal(0, 1.0, (50, 3))
    np.testing.assert_allclose(
        rotvec_from_matrix(matrix_from_rotvec(v)),
        np.where(
            np.linalg.norm(v, axis=1, keepdims=True) < math.pi, v, rotvec_from_matrix(matrix_from_rotvec(v))
        ),
        atol=1e-9,
    )
    np.testing.assert_allclose(rotvec_from_matrix(np.eye(3)), 0.0)
    near_pi = matrix_from_rotvec([0.0, 0.0, math.pi - 1e-10])
    assert np.linalg.norm(rotvec_from_matrix(near_pi)) == pytest.approx(math.pi, abs=1e-6)
    with pytest.raises(ValueError, match=r"\(\.\.\., 3, 3\)"):
        rotvec_from_matrix(np.eye(4))
    with pytest.raises(ValueError, match=r"\(\.\.\., 3\)"):
        matrix_from_rotvec(np.zeros(4))


def test_visual_rates_of_a_constant_spin():
    rig = RigModel.default()
    omega = np.array([0.2, -0.1, 0.05])
    t, poses = camera_track(SpinTrajectory(rig, omega), rig, seconds=1.0, rot_noise_deg=0.0)
    t0, t1, w = visual_rates(t, poses, stride=3)
    assert w.shape == (len(t) - 3, 3) and np.all(t1 > t0)
    np.testing.assert_allclose(w, np.broadcast_to(omega, w.shape), atol=1e-9)
    with pytest.raises(ValueError, match=r"\(N, 4, 4\)"):
        visual_rates(t, poses[:, :2])
    with pytest.raises(ValueError, match="increase"):
        visual_rates(t[::-1], poses)


def test_interval_means_of_a_ramp():
    t = np.linspace(0, 1, 101)
    g = np.stack([t, 2 * t, np.ones_like(t)], axis=1)
    m = gyro_interval_means(t, g, np.array([0.1, 0.5, 0.95]), np.array([0.3, 0.9, 1.2]))
    np.testing.assert_allclose(m[:2], [[0.2, 0.4, 1.0], [0.7, 1.4, 1.0]], atol=1e-12)
    assert np.all(np.isnan(m[2]))  # not covered by samples


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_a_3_degree_rotation_and_12_ms_offset(seed):
    rig = RigModel.default()
    traj = WobbleTrajectory(seed=seed)
    true_r = matrix_from_rotvec(
        np.array([1.0, -2.0, 1.5]) / np.linalg.norm([1.0, -2.0, 1.5]) * math.radians(3.0)
    )
    imu = SimImu(traj, rig, rate_hz=400, imu_from_camera3d=true_r, time_offset_s=0.012, seed=seed)
    t, poses = camera_track(traj, rig, seconds=15.0, seed=seed)
    gt, g = gyro_track(imu, 15.0)
    a = estimate_alignment(*visual_rates(t, poses, stride=3), gt, g)
    assert a.converged, a.missing
    assert angle_deg(a.imu_from_camera3d, true_r) < 0.3
    assert abs(a.time_offset_s - 0.012) < 0.002
    np.testing.assert_allclose(a.gyro_bias_rad_s, imu.gyro_bias_rad_s, atol=math.radians(0.05))
    assert a.residual_rad_s < 0.05
    np.testing.assert_allclose(
        a.camera_rates(g[:1]), (true_r.T @ (g[0] - imu.gyro_bias_rad_s))[None], atol=2e-3
    )


def test_negative_offset_and_nan_rows():
    rig = RigModel.default()
    traj = WobbleTrajectory(seed=4)
    imu = SimImu(
        traj, rig, rate_hz=1000, imu_from_camera3d=rotation_xyz(-2, 1, 2), time_offset_s=-0.050, seed=4
    )
    t, poses = camera_track(traj, rig, seconds=12.0, seed=4)
    t0, t1, w = visual_rates(t, poses, stride=3)
    w[::7] = np.nan  # frames where vision had no pose
    gt, g = gyro_track(imu, 12.0)
    g[100:110] = np.nan
    a = estimate_alignment(t0, t1, w, gt, g)
    assert a.pairs < len(w) - 40  # the NaN rows were left out
    assert abs(a.time_offset_s + 0.050) < 0.002
    assert angle_deg(a.imu_from_camera3d, rotation_xyz(-2, 1, 2)) < 0.3


def test_motion_about_one_axis_only_says_what_is_missing():
    rig = RigModel.default()

    start = WobbleTrajectory(seed=0).wall3d_from_projector3d(0.0)

    class PanOnly:
        def wall3d_from_projector3d(self, t_s):
            m = start.copy()
            m[:3, :3] = start[:3, :3] @ rotation_xyz(0.0, 8.0 * math.sin(2 * math.pi * 0.4 * t_s), 0.0)
            return m

    traj = PanOnly()
    imu = SimImu(traj, rig, rate_hz=400, seed=0)
    t, poses = camera_track(traj, rig, seconds=6.0)
    a = estimate_alignment(*visual_rates(t, poses, stride=3), *gyro_track(imu, 6.0))
    assert not a.converged
    assert "tilt up and down" in a.missing and "roll" in a.missing, a.missing


def test_not_enough_data_and_unrelated_gyro():
    rig = RigModel.default()
    traj = WobbleTrajectory(seed=5)
    t, poses = camera_track(traj, rig, seconds=6.0)
    a = estimate_alignment(*visual_rates(t[:5], poses[:5]), np.arange(5.0), np.zeros((5, 3)))
    assert not a.converged and "not enough data" in a.missing
    other = SimImu(WobbleTrajectory(seed=99), rig, seed=1)  # another rig's motion
    a = estimate_alignment(*visual_rates(t, poses), *gyro_track(other, 6.0))
    assert not a.converged and "does not follow" in a.missing
    far = SimImu(traj, rig, seed=1, time_offset_s=100.0)  # clocks that do not overlap
    a = estimate_alignment(*visual_rates(t, poses), *gyro_track(far, 6.0))
    assert not a.converged and "overlap" in a.missing
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        estimate_alignment(*visual_rates(t, poses), np.arange(4.0), np.zeros((4, 2)))
