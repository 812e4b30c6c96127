"""mpar_addon.sim.blender_optics: Blender's camera and spot light as MPAR's pinhole devices (no bpy)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon import rig as rigm
from mpar_addon.errors import ConfigError
from mpar_addon.sim import blender_optics as optics
from mpar_addon.sim import rig as sim
from mpar_addon.wall import WallFrame


def test_spot_texture_mapping_hits_pixel_centres():
    intr = rigm.RigModel.default().projector
    m = optics.spot_texture_mapping(intr)
    w, h = intr.size
    px = np.array([[0.0, 0.0], [w - 1.0, h - 1.0], [intr.cx, intr.cy], [100.0, 900.0]])
    rays_cv = np.column_stack(
        [(px[:, 0] - intr.cx) / intr.fx, (px[:, 1] - intr.cy) / intr.fy, np.ones(len(px))]
    )
    tex = optics.texture_coords(m, rays_cv @ optics.CV_FROM_BLENDER.T)
    assert np.allclose(tex[:, 0], (px[:, 0] + 0.5) / w)
    assert np.allclose(tex[:, 1], 1.0 - (px[:, 1] + 0.5) / h)
    corner_ray = np.array([(-0.5 - intr.cx) / intr.fx, (-0.5 - intr.cy) / intr.fy])
    assert m.half_angle_rad >= math.atan(np.linalg.norm(corner_ray)) - 1e-12


def test_device_pose_round_trips_through_blender_matrix_world():
    wall = WallFrame(np.array([1.0, 2.0, 0.5]), np.array([0.0, 1.0, 0.0]), np.array([-1.0, 0.0, 0.0]))
    pose = sim.trajectory(3, sim.default_layout(), seed=2)[1]  # wall3d_from_projector3d, mm
    local = optics.local_from_device(pose, wall)  # Blender matrix_world, metres, -Z forward
    assert np.allclose(local[:3, :3].T @ local[:3, :3], np.eye(3), atol=1e-9)  # a rotation, no scale
    np.testing.assert_allclose(optics.wall3d_from_device3d(wall, local), pose, atol=1e-9)
    # the device's optical axis (+z, OpenCV) is the Blender object's -Z
    np.testing.assert_allclose(
        local[:3, :3] @ [0, 0, -1.0], wall.world_from_wall[:3, :3] @ pose[:3, 2] * 1e3, atol=1e-9
    )


def test_blender_camera_needs_square_pixels():
    intr = rigm.Intrinsics(1000.0, 1000.0, 639.5, 359.5, 1280, 720)
    bc = optics.blender_camera(intr)
    assert bc.lens_mm == pytest.approx(1000.0 * 36.0 / 1280) and bc.shift_x == pytest.approx(0.0)
    assert bc.resolution == (1280, 720) and math.isfinite(bc.shift_y)
    with pytest.raises(ConfigError, match="square pixels"):
        optics.blender_camera(rigm.Intrinsics(1000.0, 990.0, 639.5, 359.5, 1280, 720))
