"""The session's calibrated mode on the simulated rig: no markers, a sparse check, a bump."""

import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.evaluate import covered_tag_region, grid_in_polygon, wall_errors_mm
from mpar_addon.projector_calibration import ProjectorCalibration
from mpar_addon.rig import Intrinsics, RigModel, rotation_xyz
from mpar_addon.session import ProjectionSession, SessionConfig
from mpar_addon.sim.rig import SimRig, default_layout, random_pose

SIZE = (1920, 1080)
BLACK = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)


@pytest.fixture(scope="module")
def sim():
    layout = default_layout()
    return layout, SimRig(layout, seed=3)


def calibration_of(rig: RigModel, turn_deg: float = 0.0) -> ProjectorCalibration:
    e = rig.projector_from_camera3d.copy()
    e[:3, :3] = rotation_xyz(0.0, turn_deg, 0.0) @ e[:3, :3]
    return ProjectorCalibration(rig.projector, e, rig.camera)


def test_markers_off_registers_from_the_tags_alone(sim):
    layout, s = sim
    cfg = SessionConfig(markers="off", display_latency_s=0.05, predict=False)
    session = ProjectionSession(
        layout, SIZE, s.rig.camera, None, cfg, projector_calibration=calibration_of(s.rig)
    )
    pose = random_pose(np.random.default_rng(1), layout, s.rig)
    img = s.render(pose, BLACK)  # the projector shows nothing: no marker anywhere
    r = session.step(img, 0.0)
    assert r.diag.state == "fresh" and r.diag.mode == "calibrated" and r.diag.markers_used == 0
    truth = s.truth(pose).projector_from_wall
    err = wall_errors_mm(
        r.diag.projector_from_wall, truth, grid_in_polygon(covered_tag_region(layout, truth, SIZE))
    )
    assert err.max() < 0.5
    assert not r.projector_frame.any()  # no content, and no marker either
    # half the view hidden: the tags in view still give the pose, nothing is extrapolated
    img[:, :640] = 20
    r = session.step(img, 1.0)
    assert r.diag.state == "fresh"
    err = wall_errors_mm(
        r.diag.projector_from_wall, truth, grid_in_polygon(covered_tag_region(layout, truth, SIZE))
    )
    assert err.max() < 2.0


def test_check_mode_shows_a_few_markers_one_frame_in_n(sim):
    layout, s = sim
    cfg = SessionConfig(markers="check", marker_check_every=5, display_latency_s=0.05, predict=False)
    session = ProjectionSession(
        layout, SIZE, s.rig.camera, None, cfg, projector_calibration=calibration_of(s.rig)
    )
    pose = random_pose(np.random.default_rng(2), layout, s.rig)
    out, lit = BLACK, []
    for k in range(10):
        r = session.step(s.render(pose, out), k / 30)
        out = r.projector_frame.copy()
        lit.append(len(r.display.tiles))
    assert sum(n > 0 for n in lit) == 2  # frames 0 and 5
    assert max(lit) <= cfg.marker_check_tiles
    assert session.calibrated.last_check_mm is not None and session.calibrated.last_check_mm < 1.0
    assert session.calibrated.calibration is not None


def test_a_bump_brings_the_markers_back(sim):
    layout, s = sim
    # the calibration was right before the mount turned by 1 degree: now it is wrong by 1 degree
    cfg = SessionConfig(
        markers="auto", marker_check_every=5, display_latency_s=0.05, predict=False, self_calibrate=True
    )
    cal = calibration_of(s.rig, turn_deg=1.0)
    session = ProjectionSession(layout, SIZE, s.rig.camera, None, cfg, projector_calibration=cal)
    assert session.calibrated.active
    pose = random_pose(np.random.default_rng(3), layout, s.rig)
    out, modes = BLACK, []
    for k in range(12):
        r = session.step(s.render(pose, out), k / 30)
        out = r.projector_frame.copy()
        modes.append(r.diag.mode)
        if r.diag.mode == "markers":
            break
    assert "markers" in modes and modes.index("markers") <= 10
    assert session.calibrated.calibration is None
    assert "check failed" in session.calibrated.status and "recalibrating" in session.calibrated.status
    assert len(r.display.tiles) >= 4  # marker mode: every marker again


def test_refuses_a_calibration_for_another_camera(sim):
    layout, s = sim
    other = ProjectorCalibration(
        s.rig.projector, s.rig.projector_from_camera3d, Intrinsics.from_hfov(640, 480, 70)
    )
    with pytest.raises(ConfigError, match="640x480 camera, this one is 1280x720"):
        ProjectionSession(layout, SIZE, s.rig.camera, None, projector_calibration=other)
    with pytest.raises(ConfigError, match="1920x1080 projector, this one is 1280x720"):
        ProjectionSession(
            layout, (1280, 720), s.rig.camera, None, projector_calibration=calibration_of(s.rig)
        )
    with pytest.raises(ConfigError, match="markers: check needs the camera's intrinsics"):
        ProjectionSession(layout, SIZE, None, None, SessionConfig(markers="check"))


def test_auto_without_a_calibration_is_todays_marker_mode(sim):
    layout, s = sim
    session = ProjectionSession(layout, SIZE, s.rig.camera, None, SessionConfig(self_calibrate=True))
    pose = random_pose(np.random.default_rng(4), layout, s.rig)
    out = session.markers.template.copy()
    for k in range(3):
        r = session.step(s.render(pose, out), k / 30)
        out = r.projector_frame.copy()
    assert r.diag.state == "fresh" and r.diag.mode == "markers" and r.diag.markers_used >= 3
    # one pose is one view: it says how far it is
    assert "1 of 8 views" in r.diag.calibration
    assert r.diag.as_dict()["mode"] == "markers"


def test_markers_setting_is_checked():
    with pytest.raises(ConfigError, match="session.markers must be one of auto, on, check, off"):
        SessionConfig.from_dict({"markers": "sometimes"})
    with pytest.raises(ConfigError, match="self_calibrate"):
        SessionConfig.from_dict({"self_calibrate": "yes"})


def test_few_tags_in_one_corner_of_the_view_are_not_extrapolated_over_the_picture():
    from mpar_addon.calibrated import picture_uncertainty_mm
    from mpar_addon.geometry import apply_homography
    from mpar_addon.rig import invert_rigid, plane_homography

    rig = RigModel.default()
    cal = calibration_of(rig)
    layout = default_layout()
    pose = random_pose(np.random.default_rng(5), layout, rig)
    camera_from_wall3d = invert_rigid(pose @ rig.projector_from_camera3d)
    corners = layout.all_corners_mm().reshape(-1, 4, 2)
    px = apply_homography(plane_homography(rig.camera, camera_from_wall3d), corners.reshape(-1, 2)).reshape(
        -1, 4, 2
    )
    inside = np.all((px > 0) & (px < rig.camera.size), axis=(1, 2))
    all_tags = corners[inside].reshape(-1, 2)
    one_tag = corners[np.flatnonzero(inside)[:1]].reshape(-1, 2)
    many = picture_uncertainty_mm(rig.camera, camera_from_wall3d, all_tags, 0.05, cal)
    few = picture_uncertainty_mm(rig.camera, camera_from_wall3d, one_tag, 0.05, cal)
    assert many < 0.2 < 1.0 < few  # the session refuses a calibrated frame beyond 1 mm (one sigma)
