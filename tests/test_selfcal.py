import math

import cv2
import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.geometry import estimate_homography
from mpar_addon.rig import RigModel, invert_rigid, plane_homography, rotation_xyz
from mpar_addon.selfcal import (
    MOTION_DISTANCE,
    MOTION_LEFT_RIGHT,
    MOTION_UP_DOWN,
    SelfCalibrator,
    calibrate_projector,
    load_views,
    resection,
    save_views,
    zhang_intrinsics,
)
from mpar_addon.sim.rig import pose_facing_wall
from tests.selfcal_views import SIZE, offset_rig, views


def errors(cal, rig):
    k, kt = cal.projector, rig.projector
    e, et = cal.projector_from_camera3d, rig.projector_from_camera3d
    return (
        max(abs(k.fx / kt.fx - 1), abs(k.fy / kt.fy - 1)),
        max(abs(k.cx - kt.cx), abs(k.cy - kt.cy)),
        math.degrees(float(np.linalg.norm(cv2.Rodrigues(e[:3, :3] @ et[:3, :3].T)[0]))),
        float(np.linalg.norm(e[:3, 3] - et[:3, 3])),
    )


@pytest.mark.parametrize("rig", [RigModel.default(), offset_rig()], ids=["default", "offset"])
def test_converges_within_tolerance_on_20_varied_views(rig):
    res = calibrate_projector(views(rig, 20, seed=3), rig.camera, SIZE)
    assert res.converged, res.missing
    focal, centre, rot_deg, t_mm = errors(res.calibration, rig)
    assert focal < 0.003 and centre < 3.0 and rot_deg < 0.2 and t_mm < 1.0
    assert res.rms_px < 0.4
    # the lens shift: the principal point is hundreds of px below the picture's centre
    assert res.calibration.projector.cy - (SIZE[1] - 1) / 2 > 300
    assert "calibrated from 20 views" in res.message()
    # the uncertainties are of the size of the errors (not orders of magnitude below)
    assert res.std["centre_px"] > 0.02 and res.std["translation_mm"] > 0.01


def test_closed_forms_are_exact_without_noise():
    rig = offset_rig()
    vs = views(rig, 6, seed=1, noise_px=0.0)
    hs = [estimate_homography(v.wall_mm, v.projector_px) for v in vs]
    k = zhang_intrinsics(hs, SIZE)
    assert k is not None
    assert np.allclose(k, rig.projector.K, rtol=2e-3, atol=1.0)  # the camera pose's own noise
    k2, e2 = resection(vs)
    assert np.allclose(
        k2[[0, 1, 0, 1], [0, 1, 2, 2]], rig.projector.K[[0, 1, 0, 1], [0, 1, 2, 2]], rtol=2e-3, atol=1.0
    )
    assert np.allclose(e2[:3, 3], rig.projector_from_camera3d[:3, 3], atol=2.0)
    assert zhang_intrinsics(hs[:1], SIZE) is None
    assert resection(vs[:1]) is None  # one plane: the resection is degenerate


@pytest.mark.parametrize(
    "angle, distance, missing",
    [
        (0.5, (1990.0, 2010.0), [MOTION_LEFT_RIGHT, MOTION_UP_DOWN, MOTION_DISTANCE]),
        (20.0, (1995.0, 2005.0), [MOTION_DISTANCE]),
    ],
)
def test_too_little_motion_says_which(angle, distance, missing):
    rig = RigModel.default()
    res = calibrate_projector(
        views(rig, 12, seed=2, max_angle_deg=angle, distance_mm=distance), rig.camera, SIZE
    )
    assert not res.converged
    for m in missing:
        assert m in res.missing
    assert res.message().startswith("projector not calibrated yet: ")


def test_too_few_views():
    rig = RigModel.default()
    res = calibrate_projector(views(rig, 2), rig.camera, SIZE)
    assert not res.converged and res.calibration is None
    assert any("2 of 8 views" in m for m in res.missing)


def test_views_from_two_rigs_disagree():
    rig = RigModel.default()
    e = rig.projector_from_camera3d.copy()
    e[:3, :3] = rotation_xyz(0.0, 1.0, 0.0) @ e[:3, :3]
    bumped = RigModel(rig.camera, rig.projector, e)
    res = calibrate_projector(views(rig, 10, seed=4) + views(bumped, 10, seed=5), rig.camera, SIZE)
    assert not res.converged
    assert any("bumped" in m for m in res.missing)


def test_collector_keeps_only_new_planes_and_caps():
    rig = RigModel.default()
    sc = SelfCalibrator(rig.camera, SIZE)
    vs = views(rig, 50, seed=6)
    assert sc.add(vs[0]) and not sc.add(vs[0])  # the same wall plane again adds nothing
    # the same plane seen further along the wall adds nothing either
    shifted = vs[0].__class__(
        1.0, vs[0].camera_from_wall3d @ np.diag([1.0, 1, 1, 1]), vs[0].wall_mm, vs[0].projector_px
    )
    shifted.camera_from_wall3d[:3, 3] += shifted.camera_from_wall3d[:3, 0] * 300.0
    assert not sc.add(shifted)
    for v in vs[1:]:
        sc.add(v)
    assert len(sc.views) <= sc.config.max_views
    res = sc.solve()
    assert res.converged


def test_views_file_round_trip(tmp_path):
    rig = RigModel.default()
    vs = views(rig, 3)
    path = save_views(vs, tmp_path / "views.json", rig.camera, SIZE)
    back, cam, size = load_views(path)
    assert cam == rig.camera and size == SIZE and len(back) == 3
    assert np.allclose(back[1].projector_px, vs[1].projector_px)
    (tmp_path / "bad.json").write_text('{"mpar_calibration_views": 1, "camera": {}}')
    with pytest.raises(ConfigError, match="malformed|intrinsics missing"):
        load_views(tmp_path / "bad.json")
    (tmp_path / "other.json").write_text("{}")
    with pytest.raises(ConfigError, match="not an MPAR calibration views file"):
        load_views(tmp_path / "other.json")


def test_view_shapes_are_checked():
    from mpar_addon.selfcal import CalibrationView, view_from_observations

    rig = RigModel.default()
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        CalibrationView(0.0, np.eye(4), np.zeros((4, 2)), np.zeros((3, 2)))
    cw = plane_homography(rig.camera, invert_rigid(pose_facing_wall([0.0, 0.0, 2000.0])))
    with pytest.raises(ValueError, match=r"\(M, 2\)"):
        view_from_observations(rig.camera, cw, np.zeros((4, 3)), np.zeros((4, 3)))
