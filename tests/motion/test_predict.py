import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.motion.predict import (
    PointPredictor,
    PosePredictor,
    matrix_from_rotvec,
    rotvec_from_matrix,
    still_gain,
)
from mpar_addon.rig import rigid


def pose_at(t, w=(0.2, -0.3, 0.05), v=(400.0, 50.0, -20.0)):
    """Constant body-frame angular velocity and constant translation velocity (exactly the model)."""
    r0 = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    return rigid(
        r0 @ matrix_from_rotvec(np.asarray(w) * t), np.array([1000.0, 800.0, 2000.0]) + np.asarray(v) * t
    )


def test_rotvec_round_trip():
    rng = np.random.default_rng(0)
    for _ in range(20):
        v = rng.normal(size=3)
        v *= rng.uniform(0, 3.1) / np.linalg.norm(v)  # angles below pi
        assert np.allclose(rotvec_from_matrix(matrix_from_rotvec(v)), v, atol=1e-9)
    assert np.allclose(rotvec_from_matrix(np.eye(3)), 0)
    tiny = np.array([3e-7, -1e-6, 2e-6])  # below cv2.Rodrigues' cut-off: must not vanish
    assert np.allclose(rotvec_from_matrix(matrix_from_rotvec(tiny)), tiny, rtol=1e-6, atol=1e-15)


def test_constant_velocity_is_predicted_exactly():
    p = PosePredictor(still_mm=0.0)
    for k in range(300):  # the velocity starts from 0 and converges
        p.update(k / 30, pose_at(k / 30))
    t = 299 / 30 + 0.067
    assert np.allclose(p.predict(t), pose_at(t), atol=1e-6)
    assert np.allclose(p.angular_velocity_rad_s, [0.2, -0.3, 0.05], atol=1e-9)


def test_still_rig_prediction_is_the_filtered_pose_and_adds_no_jitter():
    rng = np.random.default_rng(1)
    p = PosePredictor()
    base = pose_at(0.0, w=(0, 0, 0), v=(0, 0, 0))
    drawn, measured = [], []
    for k in range(60):
        noisy = base.copy()
        noisy[:3, :3] = noisy[:3, :3] @ matrix_from_rotvec(rng.normal(0, 2e-5, 3))
        noisy[:3, 3] += rng.normal(0, 0.05, 3)
        p.update(k / 30, noisy)
        drawn.append(p.predict(k / 30 + 0.1)[:3, 3])
        measured.append(noisy[:3, 3])
    drawn, measured = np.array(drawn[10:]), np.array(measured[10:])
    # noise-sized motion is not extrapolated (~ D^3 / still^2), and the filter averages the noise:
    # the drawn pose moves less from frame to frame than the measurements and is nearer the truth
    step = lambda a: np.sqrt(np.mean(np.sum(np.diff(a, axis=0) ** 2, axis=1)))  # noqa: E731
    off = lambda a: np.sqrt(np.mean(np.sum((a - base[:3, 3]) ** 2, axis=1)))  # noqa: E731
    assert step(drawn) < 0.8 * step(measured)
    assert off(drawn) < off(measured)
    assert np.abs(drawn - measured).max() < 0.25  # never further than the noise from the measurement


def test_rotation_source_replaces_the_filtered_rotation():
    p = PosePredictor(still_mm=0.0)
    for k in range(5):
        p.update(k / 30, pose_at(k / 30, w=(0, 0, 0), v=(0, 0, 0)))
    turn = matrix_from_rotvec([0.0, 0.01, 0.0])
    calls = []

    def gyro(t0, t1):
        calls.append((t0, t1))
        return turn

    p.set_rotation_source(gyro)
    out = p.predict(4 / 30 + 0.05)
    assert calls and abs(calls[0][1] - calls[0][0] - 0.05) < 1e-12
    assert np.allclose(out[:3, :3], pose_at(0, w=(0, 0, 0))[:3, :3] @ turn)
    p.set_rotation_source(lambda t0, t1: None)  # cannot cover: the filter's (zero) rate again
    assert np.allclose(p.predict(4 / 30 + 0.05), pose_at(0, w=(0, 0, 0), v=(0, 0, 0)))


def test_gap_forgets_velocity_and_bad_input():
    p = PosePredictor(still_mm=0.0)
    p.update(0.0, pose_at(0.0))
    p.update(1 / 30, pose_at(1 / 30))
    assert p.ready
    p.update(1.0, pose_at(1.0))  # 1 s later: too long a gap to trust the velocity
    assert not p.ready and np.allclose(p.predict(1.1), pose_at(1.0))
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        p.update(2.0, np.eye(3))
    with pytest.raises(ConfigError, match="alpha"):
        PosePredictor(alpha=0.0)
    assert still_gain(0.0, 0.5) == 0.0 and still_gain(3.0, 0.0) == 1.0


def test_point_predictor_constant_velocity():
    p = PointPredictor(still_mm=0.0)
    x0 = np.array([[0.0, 0.0], [1000.0, 0.0], [1000.0, 600.0], [0.0, 600.0]])
    v = np.array([300.0, -100.0])
    for k in range(300):
        p.update(k / 30, x0 + v * k / 30)
    assert np.allclose(p.predict(299 / 30 + 0.1), x0 + v * (299 / 30 + 0.1))
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        p.update(1.0, np.zeros((4, 3)))
