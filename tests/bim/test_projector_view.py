"""mpar_addon.bim.projector_view: the projector's frustum and picture on the wall, the overlay
clipped to it."""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon import rig
from mpar_addon.bim.projector_view import (
    clip_polyline,
    picture_corners_px,
    picture_on_wall,
    projector_view,
    ray_on_wall,
)
from mpar_addon.errors import GeometryError
from mpar_addon.overlay import Overlay, Polygon, Polyline, Text


def facing(distance_mm=2000.0, x=1000.0, y=800.0):
    """A projector ``distance_mm`` in front of the wall at (x, y), looking straight at it."""
    r = np.diag([1.0, -1.0, -1.0])  # projector x = wall x, y down = -wall y, forward = -wall z
    return rig.rigid(r, [x, y, distance_mm])


def test_picture_of_a_projector_facing_the_wall_round_trips_through_the_homography():
    intr = rig.Intrinsics.from_hfov(1920, 1080, 40.0)
    pose = facing()
    quad = picture_on_wall(intr, pose)
    # straight on: a rectangle centred below/above (x, y) by the principal point, width from the fov
    width = 2 * 2000.0 * np.tan(np.radians(20.0))  # 40 degrees across, 2 m away
    assert quad[1, 0] - quad[0, 0] == pytest.approx(width, rel=1e-3)
    assert quad[0, 1] > quad[3, 1]  # the image's top is up the wall
    # the same corners through the projector's plane homography land on the picture's corners
    projector_from_wall = rig.plane_homography(intr, rig.invert_rigid(pose))
    px = np.hstack([quad, np.ones((4, 1))]) @ projector_from_wall.T
    np.testing.assert_allclose(px[:, :2] / px[:, 2:], picture_corners_px(1920, 1080), atol=1e-6)


def test_a_tilted_projector_throws_a_keystoned_picture():
    intr = rig.Intrinsics.from_hfov(1280, 720, 50.0)
    pose = facing() @ rig.rigid(rig.rotation_xyz(15.0, 20.0, 5.0), [0, 0, 0])
    quad = picture_on_wall(intr, pose)
    projector_from_wall = rig.plane_homography(intr, rig.invert_rigid(pose))
    px = np.hstack([quad, np.ones((4, 1))]) @ projector_from_wall.T
    np.testing.assert_allclose(px[:, :2] / px[:, 2:], picture_corners_px(1280, 720), atol=1e-6)
    top, bottom = np.linalg.norm(quad[1] - quad[0]), np.linalg.norm(quad[2] - quad[3])
    assert abs(top - bottom) > 10.0  # keystone


def test_projector_not_facing_the_wall_is_refused():
    intr = rig.Intrinsics.from_hfov(1280, 720, 50.0)
    with pytest.raises(GeometryError, match="not in front of the wall"):
        picture_on_wall(intr, facing(distance_mm=-100.0))
    away = facing() @ rig.rigid(rig.rotation_xyz(0.0, 180.0, 0.0), [0, 0, 0])
    with pytest.raises(GeometryError, match="does not land on the wall"):
        picture_on_wall(intr, away)
    grazing = facing() @ rig.rigid(rig.rotation_xyz(80.0, 0.0, 0.0), [0, 0, 0])  # upper rays go past
    with pytest.raises(GeometryError, match="misses it"):
        picture_on_wall(intr, grazing)
    with pytest.raises(ValueError, match=r"must be \(4, 4\), got \(3, 3\)"):
        picture_on_wall(intr, np.eye(3))
    with pytest.raises(GeometryError, match="NaN"):
        picture_on_wall(intr, np.full((4, 4), np.nan))


def test_frustum_and_clipped_overlay():
    intr = rig.Intrinsics.from_hfov(1280, 720, 50.0)
    view = projector_view(
        intr,
        facing(),
        Overlay(
            [
                Polyline(np.array([[-5000.0, 800.0], [5000.0, 800.0]]), (0, 224, 255)),  # across it
                Polyline(np.array([[1000.0, 700.0], [1100.0, 900.0]]), (1, 2, 3)),  # inside
                Polyline(np.array([[9000.0, 0.0], [9100.0, 0.0]])),  # outside
                Polygon(np.array([[900.0, 700.0], [1100.0, 700.0], [1000.0, 900.0]]), (9, 9, 9), (200, 0, 0)),
                Text("label", np.array([1000.0, 800.0])),
            ]
        ),
    )
    assert view.frustum_mm.shape == (8, 2, 3)
    np.testing.assert_allclose(view.frustum_mm[:4, 0], np.tile(view.apex_mm, (4, 1)))
    np.testing.assert_allclose(view.frustum_mm[:4, 1, :2], view.picture_mm)
    assert np.all(view.frustum_mm[4:, :, 2] == 0.0)  # the outline lies on the wall
    (across, c1), (inside, c2), (tri, c3) = [(p, c) for p, c, _ in view.overlay]
    lo, hi = view.picture_mm.min(axis=0), view.picture_mm.max(axis=0)
    np.testing.assert_allclose(across, [[lo[0], 800.0], [hi[0], 800.0]], atol=1e-6)
    assert c1 == (0, 224, 255) and c2 == (1, 2, 3) and c3 == (200, 0, 0)  # a polygon by its outline
    np.testing.assert_allclose(inside, [[1000.0, 700.0], [1100.0, 900.0]])
    assert len(tri) == 4 and np.allclose(tri[0], tri[-1])  # closed outline, kept whole


def test_clip_polyline():
    square = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    zigzag = np.array([[-5.0, 5.0], [5.0, 5.0], [5.0, 15.0], [5.0, 8.0], [15.0, 8.0]])
    pieces = clip_polyline(zigzag, square)
    np.testing.assert_allclose(pieces[0], [[0.0, 5.0], [5.0, 5.0], [5.0, 10.0]])
    np.testing.assert_allclose(pieces[1], [[5.0, 10.0], [5.0, 8.0], [10.0, 8.0]])
    assert clip_polyline(zigzag, square[::-1])[0].shape == (3, 2)  # either winding
    assert clip_polyline(np.array([[20.0, 20.0], [30.0, 30.0]]), square) == []
    assert clip_polyline(np.array([[1.0, 1.0]]), square) == []
    ring = clip_polyline(np.array([[2.0, 2.0], [8.0, 2.0], [8.0, 8.0]]), square, closed=True)
    assert len(ring) == 1 and len(ring[0]) == 4
    with pytest.raises(ValueError, match=r"points_mm must be \(N, 2\)"):
        clip_polyline(np.zeros((3, 3)), square)
    with pytest.raises(ValueError, match=r"polygon_mm must be \(K >= 3, 2\)"):
        clip_polyline(zigzag, square[:2])
    with pytest.raises(GeometryError, match="no area"):
        clip_polyline(zigzag, np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))


def test_ray_on_wall():
    np.testing.assert_allclose(ray_on_wall([100.0, 200.0, 1000.0], [0.5, 0.25, -1.0]), [600.0, 450.0])
    np.testing.assert_allclose(
        ray_on_wall([100.0, 200.0, 1000.0], [0.5, 0.254, -1.0], snap_mm=10.0), [600.0, 450.0]
    )
    assert ray_on_wall([0.0, 0.0, 1000.0], [0.0, 0.0, 1.0]) is None  # away from the wall
    assert ray_on_wall([0.0, 0.0, 1000.0], [1.0, 0.0, 0.0]) is None  # parallel
    assert ray_on_wall([0.0, 0.0, -10.0], [0.0, 0.0, -1.0]) is None  # behind it, looking away
    with pytest.raises(ValueError, match=r"must be \(3,\)"):
        ray_on_wall([0.0, 0.0], [0.0, 0.0, -1.0])
    with pytest.raises(GeometryError, match="NaN"):
        ray_on_wall([0.0, np.nan, 1.0], [0.0, 0.0, -1.0])
