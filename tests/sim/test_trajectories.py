import numpy as np
import pytest

from mpar_addon.motion.predict import rotvec_from_matrix
from mpar_addon.rig import RigModel
from mpar_addon.sim.trajectories import (
    HandHeldTrajectory,
    RobotTrajectory,
    StillTrajectory,
    constant_velocity_pose,
    make_trajectory,
    picture_centre_mm,
)

RIG = RigModel.default()


def speeds_mm_s(traj, t_end=12.0, dt=0.01):
    c = np.array([picture_centre_mm(RIG, traj, t) for t in np.arange(0.0, t_end, dt)])
    return np.linalg.norm(np.diff(c, axis=0), axis=1) / dt


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_handheld_speeds_and_continuity(seed):
    traj = HandHeldTrajectory(seed=seed)
    v = speeds_mm_s(traj)
    assert 300 < np.sqrt(np.mean(v**2)) < 550  # ~0.4 m/s over the wall
    assert v.max() < 850  # up to ~0.8 m/s
    a, b = traj.wall3d_from_projector3d(1.0), traj.wall3d_from_projector3d(1.001)
    assert np.linalg.norm(a[:3, 3] - b[:3, 3]) < 2.0 and abs(a[2, 3] - 2000) < 150


def test_handheld_tremor_is_there():
    """The aim's fast part: a 7-10 Hz line of ~0.05 degrees in the rotation."""
    traj = HandHeldTrajectory(seed=3)
    t = np.arange(0.0, 4.0, 1 / 400)
    r0 = traj.wall3d_from_projector3d(0.0)[:3, :3]
    ang = np.array([rotvec_from_matrix(r0.T @ traj.wall3d_from_projector3d(x)[:3, :3]) for x in t])
    win = np.hanning(len(t))[:, None]  # the slow wobble must not leak into the band
    spec = np.abs(np.fft.rfft((ang - ang.mean(axis=0)) * win, axis=0)) * 2 / win.sum()
    f = np.fft.rfftfreq(len(t), 1 / 400)
    band = (f > 6.5) & (f < 10.5)
    peak_deg = np.degrees(spec[band].max(axis=0))
    assert 0.02 < peak_deg.max() < 0.08
    assert np.degrees(spec[(f > 12)].max()) < 0.01


def test_robot_moves_stops_and_vibrates_a_little():
    traj = RobotTrajectory(seed=0)
    v = speeds_mm_s(traj, 14.0)
    assert 330 < v.max() < 420
    still = v < 25.0  # dwells: vibration only (~0.15 mm at 12-24 Hz)
    assert still.mean() > 0.15
    smooth = speeds_mm_s(RobotTrajectory(seed=0, vibration_deg=0.0, vibration_mm=0.0), 14.0)
    assert np.abs(np.diff(smooth)).max() / 0.01 < 250  # acceleration-limited
    assert np.abs(v - smooth).max() < 30  # the vibration: ~0.15 mm at 12-24 Hz


def test_still_and_names():
    pose = HandHeldTrajectory(seed=0).wall3d_from_projector3d(0.0)
    s = StillTrajectory(pose)
    assert np.array_equal(s.wall3d_from_projector3d(0.0), s.wall3d_from_projector3d(5.0))
    assert np.array_equal(make_trajectory("still").wall3d_from_projector3d(3.0), pose)
    with pytest.raises(ValueError, match="unknown trajectory 'walk'"):
        make_trajectory("walk")
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        StillTrajectory(np.eye(3))


def test_constant_velocity_floor_is_exact_for_a_still_rig_and_close_for_a_short_step():
    s = make_trajectory("still")
    assert np.allclose(constant_velocity_pose(s, 1.0, 1.1, RIG), s.wall3d_from_projector3d(1.0))
    h = HandHeldTrajectory(seed=0)
    p = constant_velocity_pose(h, 1.0, 1.001, RIG)
    assert np.linalg.norm(p[:3, 3] - h.wall3d_from_projector3d(1.001)[:3, 3]) < 1e-3


def test_distance_sway_is_a_parameter():
    near = [HandHeldTrajectory(seed=1).wall3d_from_projector3d(t)[2, 3] for t in np.linspace(0, 10, 41)]
    far = [
        HandHeldTrajectory(seed=1, distance_sway_mm=300.0).wall3d_from_projector3d(t)[2, 3]
        for t in np.linspace(0, 10, 41)
    ]
    assert np.ptp(near) < 170.0 < np.ptp(far)
