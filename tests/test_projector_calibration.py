import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.projector_calibration import ProjectorCalibration
from mpar_addon.rig import Intrinsics, RigModel, invert_rigid, plane_homography, rigid
from mpar_addon.sim.rig import pose_facing_wall


def true_calibration(rig: RigModel) -> ProjectorCalibration:
    return ProjectorCalibration(rig.projector, rig.projector_from_camera3d, rig.camera)


def test_projector_from_wall_is_the_projectors_own_homography():
    rig = RigModel.default()
    cal = true_calibration(rig)
    pose = pose_facing_wall([1500.0, 900.0, 2000.0], 12.0, -7.0, 2.0)
    camera_from_wall3d = invert_rigid(pose @ rig.projector_from_camera3d)
    expected = plane_homography(rig.projector, invert_rigid(pose))
    assert np.allclose(cal.projector_from_wall(camera_from_wall3d), expected, atol=1e-9)
    # project() agrees with the homography on the wall plane, and says NaN behind the projector
    wall = np.array([[1500.0, 900.0, 0.0], [1800.0, 700.0, 0.0]])
    px = cal.project(camera_from_wall3d, wall)
    h = expected @ np.array([[1500.0, 900.0, 1.0], [1800.0, 700.0, 1.0]]).T
    assert np.allclose(px, (h[:2] / h[2]).T, atol=1e-6)
    behind = cal.project(camera_from_wall3d, np.array([[1500.0, 900.0, 3000.0]]))
    assert np.all(np.isnan(behind))


def test_round_trip_through_a_dict():
    rig = RigModel.default()
    cal = ProjectorCalibration(rig.projector, rig.projector_from_camera3d, rig.camera, 0.21, {"fx": 0.5}, 17)
    back = ProjectorCalibration.from_dict(cal.to_dict())
    assert back.projector == cal.projector and back.camera == cal.camera
    assert np.allclose(back.projector_from_camera3d, cal.projector_from_camera3d)
    assert back.rms_px == pytest.approx(0.21) and back.std == {"fx": 0.5} and back.views == 17


def test_refuses_another_camera_or_resolution():
    rig = RigModel.default()
    cal = true_calibration(rig)
    cal.check_applies(rig.camera, (1920, 1080))  # its own: fine
    with pytest.raises(ConfigError, match="1920x1080 projector, this one is 1280x800"):
        cal.check_applies(rig.camera, (1280, 800))
    with pytest.raises(ConfigError, match="1280x720 camera, this one is 640x480"):
        cal.check_applies(Intrinsics.from_hfov(640, 480, 75.0), (1920, 1080))
    with pytest.raises(ConfigError, match="another camera"):
        cal.check_applies(Intrinsics.from_hfov(1280, 720, 60.0), (1920, 1080))
    with pytest.raises(ConfigError, match="needs the camera's intrinsics"):
        cal.check_applies(None, (1920, 1080))


def test_malformed_input_is_refused():
    rig = RigModel.default()
    with pytest.raises(ValueError, match=r"\(4, 4\)"):
        ProjectorCalibration(rig.projector, np.eye(3), rig.camera)
    skewed = rigid(np.eye(3), [0, 0, 0])
    skewed[0, 1] = 0.3
    with pytest.raises(ConfigError, match="rigid"):
        ProjectorCalibration(rig.projector, skewed, rig.camera)
    with pytest.raises(ConfigError, match="missing 'camera'"):
        ProjectorCalibration.from_dict(
            {"projector": rig.projector.to_dict(), "projector_from_camera3d": np.eye(4).tolist()}
        )
    with pytest.raises(ConfigError, match="must be an object"):
        ProjectorCalibration.from_dict([1, 2])
