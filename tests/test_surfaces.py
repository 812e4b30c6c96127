"""Surfaces in the room: construction, refusal of bad polygons, visibility maps, ray casting."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.errors import GeometryError
from mpar_addon.rig import RigModel, invert_rigid, look_at
from mpar_addon.sim.corner import CORNER_X_MM, corner_scene
from mpar_addon.surfaces import (
    Surface,
    cast_rays,
    device_px_from_surface,
    grid_on_surface,
    landing_errors_mm,
    main_wall,
    surface_id_map,
    tag_corners_room_mm,
)
from mpar_addon.tags import Tag, TagLayout

SQUARE = [[0.0, 0.0], [1000.0, 0.0], [1000.0, 1000.0], [0.0, 1000.0]]
RIG = RigModel.default()


def bisector_pose(distance_mm: float = 2000.0) -> np.ndarray:
    """``projector3d_from_room3d`` looking into the built-in corner along its bisector."""
    target = np.array([CORNER_X_MM - 100.0, 1200.0, 100.0])
    eye = target + distance_mm * np.array([-math.sqrt(0.5), 0.0, math.sqrt(0.5)])
    return invert_rigid(look_at(eye, target))


def test_the_content_frame_is_right_handed_x_right_y_up():
    s = Surface.from_frame("side", [2400, 0, 0], [0, 0, 1], [-1, 0, 0], SQUARE)
    m = s.room3d_from_surface3d
    assert np.allclose(m[:3, 1], [0, 1, 0]) and np.isclose(np.linalg.det(m[:3, :3]), 1.0)
    assert np.allclose(s.to_room_mm([[100.0, 50.0]]), [[2400.0, 50.0, 100.0]])
    assert np.allclose(s.to_surface_mm(s.to_room_mm([[100.0, 50.0, 7.0]])), [[100.0, 50.0, 7.0]])
    # clockwise input is made counter-clockwise (seen from the room)
    cw = Surface.from_frame("cw", [0, 0, 0], [1, 0, 0], [0, 0, 1], SQUARE[::-1])
    p = cw.polygon_mm
    assert 0.5 * np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]) > 0


@pytest.mark.parametrize(
    "polygon, message",
    [
        ([[0, 0], [500, 0], [1000, 0]], "no area"),
        ([[0, 0], [0, 0], [10, 10]], "at least 3 distinct corners"),
        ([[0, 0], [1000, 1000], [1000, 0], [0, 1000]], "crosses itself"),
        ([[0, 0], [1, 0], [1, 1], [0, 1]], "no area"),  # 1 mm^2: a typo, not a surface
        ([[0, 0], [float("nan"), 0], [1, 1]], "finite"),
        ([0, 0, 1, 1], "shape \\(N, 2\\), got \\(4,\\)"),
    ],
)
def test_degenerate_polygons_are_refused_naming_the_surface(polygon, message):
    with pytest.raises(GeometryError, match=f"surface 'bad'.*{message}"):
        main_wall("bad", polygon)


def test_frames_that_are_not_rigid_or_parallel_axes_are_refused():
    with pytest.raises(GeometryError, match="not a rigid transform"):
        Surface("s", np.diag([2.0, 1.0, 1.0, 1.0]), SQUARE)
    with pytest.raises(GeometryError, match="x_axis is parallel to the normal"):
        Surface.from_frame("s", [0, 0, 0], [0, 0, 2], [0, 0, 1], SQUARE)
    with pytest.raises(GeometryError, match="non-empty name"):
        main_wall("", SQUARE)


def test_from_points3d_follows_the_winding_and_refuses_bent_polygons():
    pts = np.array([[2400, 0, 0], [2400, 0, 1500], [2400, 2400, 1500], [2400, 2400, 0]], float)  # ccw from -x
    s = Surface.from_points3d("side", pts)
    assert np.allclose(s.normal_room, [-1, 0, 0])
    assert np.allclose(s.room3d_from_surface3d[:3, 1], [0, 1, 0])
    room = s.polygon_room_mm()
    assert all(np.min(np.linalg.norm(room - p, axis=1)) < 1e-9 for p in pts)
    bent = pts.copy()
    bent[2, 0] += 20.0
    with pytest.raises(
        GeometryError, match="'side' is not planar: corner [0-9] lies [0-9.]+ mm off its best-fit plane"
    ):
        Surface.from_points3d("side", bent)
    ceiling = Surface.from_points3d(
        "ceiling", [[0, 2400, 0], [1000, 2400, 0], [1000, 2400, 1000], [0, 2400, 1000]]
    )
    assert np.allclose(ceiling.normal_room, [0, -1, 0])  # seen from below: faces down


def test_dict_round_trip_and_main_wall_entries():
    s = Surface.from_frame("side", [2400, 0, 0], [0, 0, 1], [-1, 0, 0], SQUARE, "2O2Fr$t4X7Zf8NOew3FLOH")
    back = Surface.from_dict(s.to_dict())
    assert (
        np.allclose(back.room3d_from_surface3d, s.room3d_from_surface3d)
        and back.ifc_global_id == s.ifc_global_id
    )
    wall = Surface.from_dict({"name": "wall", "polygon_mm": SQUARE})
    assert np.array_equal(wall.room3d_from_surface3d, np.eye(4))
    with pytest.raises(
        GeometryError, match="needs origin_mm, x_axis and normal \\(missing normal, x_axis\\)"
    ):
        Surface.from_dict({"name": "s", "polygon_mm": SQUARE, "origin_mm": [0, 0, 0]})


def test_tag_corners_lie_on_their_surfaces():
    layout, surfaces = corner_scene()
    corners = tag_corners_room_mm(layout, surfaces)
    for t in layout.tags:
        c = corners[t.id]
        if t.surface == "side":
            assert np.allclose(c[:, 0], CORNER_X_MM)
        else:
            assert np.allclose(c[:, 2], 0.0)
    with pytest.raises(GeometryError, match="tag 3 lies on surface 'ceiling', which the scene does not list"):
        tag_corners_room_mm(TagLayout([Tag(3, 100.0, (0.0, 0.0), 0.0, "ceiling")]), surfaces)


def test_the_id_map_sees_both_walls_of_a_corner_and_agrees_with_ray_casting():
    _, surfaces = corner_scene()
    pose = bisector_pose()
    ids = surface_id_map(RIG.projector, pose, surfaces)
    assert ids.shape == (1080, 1920) and ids.dtype == np.int16
    share = [(ids == i).mean() for i in range(2)]
    assert min(share) > 0.3, share
    rng = np.random.default_rng(0)
    px = rng.uniform([0, 0], [1919, 1079], (2000, 2)).round()
    idx, pts = cast_rays(RIG.projector, pose, surfaces, px)
    agree = idx == ids[px[:, 1].astype(int), px[:, 0].astype(int)]
    assert agree.mean() > 0.995
    for i, s in enumerate(surfaces):  # hits lie on their surface
        assert np.abs(s.to_surface_mm(pts[idx == i])[:, 2]).max() < 1e-6


def test_back_faces_get_nothing_and_the_nearer_surface_wins():
    wall = main_wall("wall", [[0, 0], [4000, 0], [4000, 3000], [0, 3000]])
    panel = Surface.from_frame("panel", [1500, 1000, 500], [1, 0, 0], [0, 0, 1], SQUARE)  # 0.5 m in front
    back = Surface.from_frame(
        "back", [0, 0, 300], [-1, 0, 0], [0, 0, -1], [[-4000, 0], [0, 0], [0, 3000], [-4000, 3000]]
    )
    pose = invert_rigid(look_at([2000, 1500, 2500], [2000, 1500, 0]))
    ids = surface_id_map(RIG.projector, pose, [wall, panel, back])
    assert not (ids == 2).any()  # the back face is turned away
    centre = device_px_from_surface(RIG.projector, pose, panel) @ [500, 500, 1]
    u, v = (centre[:2] / centre[2]).round().astype(int)
    assert ids[v, u] == 1
    assert (ids == 0).sum() > (ids == 1).sum() > 0
    # behind the device: nothing, and the homography's w says so
    behind = invert_rigid(look_at([2000, 1500, 2500], [2000, 1500, 5000]))
    assert (surface_id_map(RIG.projector, behind, [wall, panel]) == -1).all()
    m = device_px_from_surface(RIG.projector, pose, wall)
    assert (m @ [2000, 1500, 1])[2] > 0


def test_landing_errors_are_zero_for_the_truth_and_follow_a_shift():
    _, surfaces = corner_scene()
    pose = bisector_pose()
    wall = surfaces[0]
    pts = np.array([[2000.0, 1200.0], [2200.0, 1300.0]])
    e0 = landing_errors_mm(RIG.projector, pose, RIG.projector, pose, surfaces, wall, pts)
    assert np.all(e0 < 1e-6)
    shifted = pose.copy()
    shifted[:3, 3] += pose[:3, :3] @ [1.0, 0.0, 0.0]  # the estimate thinks the room is 1 mm further along x
    e1 = landing_errors_mm(RIG.projector, shifted, RIG.projector, pose, surfaces, wall, pts)
    assert np.allclose(e1, 1.0, atol=1e-6)
    with pytest.raises(GeometryError, match="points_mm must have shape \\(N, 2\\)"):
        landing_errors_mm(RIG.projector, pose, RIG.projector, pose, surfaces, wall, np.zeros(3))


def test_grid_on_surface_stays_inside():
    s = main_wall("tri", [[0, 0], [1000, 0], [0, 1000]])
    g = grid_on_surface(s, 50.0)
    assert len(g) > 100 and np.all(g.sum(axis=1) <= 1000 + 1e-9)
    with pytest.raises(GeometryError, match="step_mm"):
        grid_on_surface(s, 0.0)
