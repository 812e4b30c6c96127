"""Gyro-aided rotation between a capture time and a display time, and its fallbacks to vision."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.motion.fusion import GyroFusion, integrate_rates
from mpar_addon.motion.imu_align import ImuAlignment, matrix_from_rotvec, rotvec_from_matrix
from mpar_addon.motion.sources import BaseMotionSource, make_sample
from mpar_addon.rig import RigModel, rotation_xyz
from mpar_addon.sim.imu import SimImu
from tests.sim.test_imu import SpinTrajectory, WobbleTrajectory

RIG = RigModel.default()
FPS = 30.0
PROCESS_S = 0.020  # capture -> prediction computed
LATENCY_S = 0.067  # capture -> shown


class Clock:
    def __init__(self):
        self.now = 0.0

    def __call__(self):
        return self.now


def camera_pose(traj, t):
    return traj.wall3d_from_projector3d(t) @ RIG.projector_from_camera3d


def true_alignment(imu: SimImu) -> ImuAlignment:
    return ImuAlignment(imu.imu_from_camera3d, imu.time_offset_s, imu.gyro_bias_rad_s.copy(), 0.0, True, None)


def angle_deg(r):
    return math.degrees(float(np.linalg.norm(rotvec_from_matrix(r))))


def run(fusion, clock, traj, seconds, t_start=0.0, rot_noise_deg=0.02, seed=0):
    """The loop: a pose from each camera frame, then the rotation to its display time.
    Returns per frame (t_k, rotation or None, true rotation, the fusion's state)."""
    rng = np.random.default_rng(seed)
    out = []
    for k in range(int(t_start * FPS), int((t_start + seconds) * FPS)):
        t = k / FPS
        clock.now = t + PROCESS_S
        m = camera_pose(traj, t)
        m[:3, :3] = m[:3, :3] @ matrix_from_rotvec(rng.normal(0, math.radians(rot_noise_deg), 3))
        fusion.add_vision_pose(t, m)
        r = fusion.rotation(t, t + LATENCY_S)
        truth = camera_pose(traj, t)[:3, :3].T @ camera_pose(traj, t + LATENCY_S)[:3, :3]
        out.append((t, r, truth, fusion.state))
    return out


def test_integrate_rates_of_a_constant_spin():
    t = np.linspace(0, 0.1, 41)
    w = np.tile([0.3, -0.2, 0.1], (41, 1))
    r = integrate_rates(t, w, 0.013, 0.087)
    np.testing.assert_allclose(r, matrix_from_rotvec(np.array([0.3, -0.2, 0.1]) * 0.074), atol=1e-12)
    np.testing.assert_allclose(integrate_rates(t, w, 0.05, 0.05), np.eye(3))
    with pytest.raises(ValueError, match=r"\(N, 3\)"):
        integrate_rates(t, w[:, :2], 0, 1)


def test_known_alignment_predicts_the_rotation_to_display_time():
    traj = WobbleTrajectory(seed=1)
    clock = Clock()
    imu = SimImu(
        traj,
        RIG,
        rate_hz=400,
        clock=clock,
        imu_from_camera3d=rotation_xyz(3, -2, 1),
        time_offset_s=0.012,
        seed=1,
    )
    fusion = GyroFusion(imu, alignment=true_alignment(imu), realign_every_s=0, background=False)
    out = run(fusion, clock, traj, 4.0)
    assert all(r is not None for _, r, _, _ in out[3:])
    # 67 ms ahead with data up to 16 ms after the capture: the rest is extrapolated, once a
    # second of history exists by the rate model (which follows the tremor)
    errs = [angle_deg(r.T @ truth) for t, r, truth, _ in out if t > 1.5]
    moved = [angle_deg(truth) for t, _, truth, _ in out if t > 1.5]
    assert np.sqrt(np.mean(np.square(errs))) < 0.06 * np.sqrt(np.mean(np.square(moved)))
    assert max(errs) < 0.08  # 2.8 mm at 2 m
    assert fusion.diagnostics()["state"] == "fused"


def test_online_alignment_then_fusion():
    traj = WobbleTrajectory(seed=2)
    clock = Clock()
    imu = SimImu(
        traj,
        RIG,
        rate_hz=400,
        clock=clock,
        imu_from_camera3d=rotation_xyz(2, 3, -1),
        time_offset_s=-0.008,
        seed=2,
    )
    fusion = GyroFusion(imu, background=False, min_align_s=6.0)
    out = run(fusion, clock, traj, 16.0)
    assert out[30][1] is None and out[30][3] == "vision only: aligning"  # the predictor's own
    assert fusion.counts["aligning"] > 150
    assert fusion.alignment is not None and fusion.alignment.converged
    assert abs(fusion.alignment.time_offset_s + 0.008) < 0.002
    assert angle_deg(fusion.alignment.imu_from_camera3d.T @ rotation_xyz(2, 3, -1)) < 0.3
    late = [angle_deg(r.T @ truth) for t, r, truth, _ in out if t > 14.0]
    assert np.sqrt(np.mean(np.square(late))) < 0.03  # 1 mm at 2 m
    d = fusion.diagnostics()
    assert d["state"] == "fused" and abs(d["alignment"]["time_offset_ms"] + 8.0) < 2.0


def test_a_stall_falls_back_to_vision_and_comes_back():
    traj = WobbleTrajectory(seed=3)
    clock = Clock()
    imu = SimImu(traj, RIG, rate_hz=400, clock=clock, dropouts=[(2.0, 2.2)], seed=3)
    fusion = GyroFusion(imu, alignment=true_alignment(imu), realign_every_s=0, background=False)
    out = run(fusion, clock, traj, 3.0)
    gone = [t for t, r, _, state in out if state != "fused"]
    # frames whose interval reaches into the stall cannot be covered; afterwards the gyro is back
    assert gone and min(gone) >= 1.9 and max(gone) <= 2.25
    assert all(state == "fused" for t, _, _, state in out if t > 2.3 or 0.2 < t < 1.9)
    # meanwhile the rotation continues at the rate the gyro last saw, corrected by vision
    assert all(r is not None for t, r, _, _ in out if t > 0.2)
    during = [angle_deg(r.T @ truth) for t, r, truth, s in out if s != "fused"]
    assert max(during) < 0.25  # ~9 mm at 2 m: the vision-only figure, no jump
    assert fusion.counts["stalled"] + fusion.counts["gap"] + fusion.counts["too old"] == len(gone)
    assert fusion.counts["stalled"] > 0
    assert fusion.diagnostics()["state"] == "fused"


def test_a_disconnect_falls_back_for_good_and_says_so():
    traj = WobbleTrajectory(seed=4)
    clock = Clock()
    imu = SimImu(traj, RIG, rate_hz=400, clock=clock, disconnect_at_s=1.0, seed=4)
    fusion = GyroFusion(imu, alignment=true_alignment(imu), realign_every_s=0, background=False)
    out = run(fusion, clock, traj, 2.0)
    assert all(s == "vision only: disconnected" for t, _, _, s in out if t > 1.0)
    assert fusion.diagnostics()["state"] == "vision only: disconnected"
    assert fusion.diagnostics()["source"]["disconnected"]


class ListSource(BaseMotionSource):
    """Hand-made samples, each readable from its time on (bad input for the gate)."""

    def __init__(self, clock, samples):
        super().__init__(clock)
        self.pending = list(samples)

    def _pull(self):
        now = self.clock()
        due = [s.t_s - 1e-12 <= now or not math.isfinite(s.t_s) for s in self.pending]
        out = [s for s, d in zip(self.pending, due, strict=True) if d]
        self.pending = [s for s, d in zip(self.pending, due, strict=True) if not d]
        return out


def spin_samples(omega, t_end, rate=400.0):
    return [make_sample(i / rate, omega) for i in range(int(t_end * rate))]


@pytest.mark.parametrize("fault", ["nan", "out_of_order", "duplicate"])
def test_bad_samples_are_dropped_counted_and_harmless(fault):
    omega = np.array([0.2, -0.1, 0.05])
    traj = SpinTrajectory(RIG, omega)
    clock = Clock()
    samples = spin_samples(omega, 3.0)
    bad = []
    for i in range(100, 900, 40):
        s = samples[i]
        if fault == "nan":
            bad.append((i, make_sample(s.t_s, [math.nan, 0.0, 0.0])))
        elif fault == "out_of_order":
            bad.append((i, make_sample(s.t_s - 0.2, [9.0, 9.0, 9.0])))
        else:
            bad.append((i, make_sample(s.t_s, [9.0, 9.0, 9.0])))
    for i, b in reversed(bad):
        samples.insert(i + 1, b)
    if fault == "nan":
        samples.insert(300, make_sample(math.nan, [0, 0, 0]))
    src = ListSource(clock, samples)
    fusion = GyroFusion(
        src,
        alignment=ImuAlignment(np.eye(3), 0.0, np.zeros(3), 0.0, True, None),
        realign_every_s=0,
        background=False,
    )
    out = run(fusion, clock, traj, 2.5, rot_noise_deg=0.0)
    errs = [angle_deg(r.T @ truth) for t, r, truth, s in out if s == "fused"]
    assert len(errs) == len(out)  # every frame fused
    assert max(errs) < 1e-3  # the bad samples never reached the integration
    st = src.stats()
    key = {"nan": "non_finite", "out_of_order": "out_of_order", "duplicate": "duplicate"}[fault]
    assert st[key] >= 20 and st["dropped"] == st[key]
    assert fusion.diagnostics()["source"][key] == st[key]


def test_a_gap_in_the_interval_falls_back():
    omega = np.array([0.0, 0.3, 0.0])
    clock = Clock()
    samples = [s for s in spin_samples(omega, 2.0) if not (1.0 <= s.t_s < 1.05)]  # 50 ms hole
    fusion = GyroFusion(
        ListSource(clock, samples),
        alignment=ImuAlignment(np.eye(3), 0.0, np.zeros(3), 0.0, True, None),
        realign_every_s=0,
        background=False,
    )
    out = run(fusion, clock, SpinTrajectory(RIG, omega), 1.5, rot_noise_deg=0.0)
    gone = [t for t, _, _, s in out if s != "fused"]
    assert gone and all(0.9 < t < 1.05 for t in gone)
    assert fusion.counts["gap"] > 0


def test_too_far_to_extrapolate_falls_back():
    omega = np.array([0.0, 0.3, 0.0])
    clock = Clock()
    fusion = GyroFusion(
        ListSource(clock, spin_samples(omega, 3.0)),
        alignment=ImuAlignment(np.eye(3), 0.0, np.zeros(3), 0.0, True, None),
        realign_every_s=0,
        background=False,
        max_extrapolation_s=0.04,
    )
    clock.now = 1.0
    fusion.poll()
    assert fusion.rotation(0.95, 1.0 + 0.039) is not None
    assert fusion.rotation(0.95, 1.0 + 0.05) is None and fusion.counts["too old"] == 1


class BobTrajectory:
    """Walking along the wall with a vertical bob (6 mm at 1.8 Hz) and a slow speed change."""

    def __init__(self):
        self.base = WobbleTrajectory(seed=6)

    def wall3d_from_projector3d(self, t_s):
        m = self.base.wall3d_from_projector3d(t_s)
        m[:3, 3] = [
            400.0 * math.sin(0.4 * t_s) / 0.4,
            1000.0 + 6.0 * math.sin(2 * math.pi * 1.8 * t_s),
            2000.0,
        ]
        return m


def test_accelerometer_predicts_the_translation():
    traj = BobTrajectory()
    clock = Clock()
    imu = SimImu(traj, RIG, rate_hz=400, clock=clock, seed=6)
    fusion = GyroFusion(imu, alignment=true_alignment(imu), realign_every_s=0, background=False)
    rng = np.random.default_rng(0)
    errs, cv_errs, prev = [], [], None
    for k in range(0, 120):
        t = k / FPS
        clock.now = t + PROCESS_S
        m = camera_pose(traj, t)
        m[:3, 3] += rng.normal(0, 0.2, 3)  # vision's position noise, mm
        fusion.add_vision_pose(t, m)
        dp = fusion.translation(t, t + LATENCY_S)
        truth = camera_pose(traj, t + LATENCY_S)[:3, 3] - camera_pose(traj, t)[:3, 3]
        if k > 30:
            assert dp is not None and fusion.translation_state == "accel"
            errs.append(np.linalg.norm(dp - truth))
            cv_errs.append(np.linalg.norm((m[:3, 3] - prev) * FPS * LATENCY_S - truth))
        prev = m[:3, 3]
    assert np.sqrt(np.mean(np.square(errs))) < 0.8  # mm (with 0.2 mm of position noise per axis)
    assert np.sqrt(np.mean(np.square(errs))) < 0.3 * np.sqrt(np.mean(np.square(cv_errs)))
    assert fusion.translation(0.5, 0.6) is None  # not the latest pose: the filter cannot say


def test_translation_falls_back_on_a_stall_and_without_accelerometer():
    traj = BobTrajectory()
    clock = Clock()
    imu = SimImu(traj, RIG, rate_hz=400, clock=clock, seed=6, dropouts=[(1.0, 1.2)])
    fusion = GyroFusion(imu, alignment=true_alignment(imu), realign_every_s=0, background=False)
    states = {}
    for k in range(0, 60):
        t = k / FPS
        clock.now = t + PROCESS_S
        fusion.add_vision_pose(t, camera_pose(traj, t))
        dp = fusion.translation(t, t + LATENCY_S)
        assert dp is not None or k < 2
        states[round(t, 3)] = fusion.translation_state
    assert all(v == "velocity" for t, v in states.items() if 1.0 <= t < 1.19)
    assert all(v == "accel" for t, v in states.items() if 0.2 < t < 0.95 or t > 1.45)
    omega = np.array([0.0, 0.3, 0.0])
    gyro_only = GyroFusion(
        ListSource(clock, spin_samples(omega, 3.0)), alignment=true_alignment(imu), background=False
    )
    for k in range(10):
        clock.now = k / FPS + PROCESS_S
        gyro_only.add_vision_pose(k / FPS, camera_pose(traj, k / FPS))
    assert gyro_only.translation_state != "accel"
    gyro_only.translation(9 / FPS, 9 / FPS + LATENCY_S)
    assert gyro_only.translation_state == "velocity"
    assert gyro_only.rotation(9 / FPS, 9 / FPS + LATENCY_S) is not None


def test_session_takes_the_fusion_as_its_predictors_sources():
    from mpar_addon.errors import ConfigError
    from mpar_addon.session import ProjectionSession
    from mpar_addon.sim.rig import default_layout

    clock = Clock()
    fusion = GyroFusion(ListSource(clock, []), background=False)
    s = ProjectionSession(default_layout(), (1920, 1080), RIG.camera)
    s.set_motion_fusion(fusion)
    assert s._predictor._rotation_source == fusion.rotation
    assert s._predictor._translation_source == fusion.translation
    s.set_motion_fusion(None)
    assert s._predictor._rotation_source is None
    with pytest.raises(ConfigError, match="needs the camera's intrinsics"):
        ProjectionSession(default_layout(), (1920, 1080), None).set_motion_fusion(fusion)


def wall_point_mm(wall3d_from_camera3d: np.ndarray) -> np.ndarray:
    """Where the camera's optical axis meets the wall (z = 0), mm."""
    c, d = wall3d_from_camera3d[:3, 3], wall3d_from_camera3d[:3, 2]
    return (c - d * (c[2] / d[2]))[:2]


@pytest.mark.parametrize("fault", ["stall", "disconnect"])
def test_the_predictor_never_jumps_when_the_sensor_fails(fault):
    """Closed over the real predictor: before, during and after a 200 ms stall (or for good after a
    disconnect) every frame is predicted, and the predicted point on the wall moves from frame to
    frame no more than the rig itself plus the vision-only error."""
    from mpar_addon.motion.predict import PosePredictor

    traj = BobTrajectory()
    clock = Clock()
    faults = {"dropouts": [(3.0, 3.2)]} if fault == "stall" else {"disconnect_at_s": 3.0}
    imu = SimImu(traj, RIG, rate_hz=400, clock=clock, seed=7, **faults)
    fusion = GyroFusion(imu, alignment=true_alignment(imu), realign_every_s=0, background=False)
    pred, vision = PosePredictor(), PosePredictor()
    pred.set_rotation_source(fusion.rotation)
    pred.set_translation_source(fusion.translation)
    rng = np.random.default_rng(7)
    rows = []
    for k in range(0, 150):
        t = k / FPS
        clock.now = t + PROCESS_S
        m = camera_pose(traj, t)
        m[:3, :3] = m[:3, :3] @ matrix_from_rotvec(rng.normal(0, math.radians(0.01), 3))
        pred.update(t, m)
        vision.update(t, m)
        fusion.add_vision_pose(t, m)
        p = wall_point_mm(pred.predict(t + LATENCY_S))
        v = wall_point_mm(vision.predict(t + LATENCY_S))
        truth = wall_point_mm(camera_pose(traj, t + LATENCY_S))
        rows.append((t, p, v, truth, fusion.state))
    scored = [r for r in rows if r[0] > 1.5]
    fused_err = [np.linalg.norm(p - tr) for t, p, v, tr, s in scored if s == "fused"]
    vision_err = [np.linalg.norm(v - tr) for t, p, v, tr, s in scored]
    assert any(s.startswith("vision only") for *_, s in scored) and fused_err
    assert np.sqrt(np.mean(np.square(fused_err))) < 0.5 * np.sqrt(np.mean(np.square(vision_err)))
    bound = max(vision_err)
    for (_, p0, _, tr0, _), (t1, p1, _, tr1, _) in zip(scored, scored[1:], strict=False):
        step = np.linalg.norm((p1 - p0) - (tr1 - tr0))  # the picture's move beyond the rig's own
        assert step <= bound + 0.5, (t1, step, bound)
    if fault == "stall":
        assert scored[-1][4] == "fused"  # picked up again
    else:
        assert scored[-1][4] == "vision only: disconnected"
