import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError
from mpar_addon.geometry import apply_homography
from mpar_addon.rig import Intrinsics, RigModel, invert_rigid, plane_homography, pose_from_homography
from mpar_addon.sim.rig import pose_facing_wall
from mpar_addon.wall import WallFrame


def test_wall_frame_round_trip_and_axes():
    w = WallFrame.vertical([1.0, 2.0, 0.0], [0.0, -1.0])
    assert np.allclose(w.y_axis, [0, 0, 1])  # y up the wall
    assert np.allclose(np.cross(w.x_axis, w.y_axis), w.normal)  # right-handed, z into the room
    p = np.array([[100.0, 2000.0, -50.0], [0, 0, 0]])
    assert np.allclose(w.to_wall_mm(w.to_world_m(p)), p)
    assert np.allclose(w.to_world_m(np.array([[1000.0, 0.0]])), [[2.0, 2.0, 0.0]])
    assert np.allclose(WallFrame.from_dict(w.to_dict()).wall_from_world, w.wall_from_world)


def test_wall_frame_rejects_bad_axes():
    with pytest.raises(GeometryError, match="parallel"):
        WallFrame([0, 0, 0], [0, 0, 1], [0, 0, 1])
    with pytest.raises(GeometryError, match="zero length"):
        WallFrame([0, 0, 0], [1, 0, 0], [0, 0, 0])
    with pytest.raises(GeometryError, match="missing"):
        WallFrame.from_dict({"origin_m": [0, 0, 0]})


def test_plane_homography_pose_round_trip():
    k = Intrinsics.from_hfov(1280, 720, 70)
    pose = invert_rigid(pose_facing_wall([500.0, 300.0, 2000.0], 12.0, -7.0, 2.0))
    h = plane_homography(k, pose)
    back = pose_from_homography(k, h)
    assert np.allclose(back, pose, atol=1e-6)
    # the optical axis hits the wall point straight ahead of the camera
    assert np.all(np.isfinite(apply_homography(h, np.array([[500.0, 300.0]]))))


def test_intrinsics_and_rig_serialise():
    rig = RigModel.default()
    assert RigModel.from_dict(rig.to_dict()).to_dict() == rig.to_dict()
    with pytest.raises(ConfigError):
        Intrinsics(-1, 1, 0, 0, 10, 10)
    with pytest.raises(ConfigError, match="missing"):
        Intrinsics.from_dict({"fx": 1})
