"""mpar_addon.bim.projection: equation 4 against the paper, any wall orientation, edge cases, the two projectors."""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon.bim.projection import (
    PAPER_FROM_WALL3D,
    central_project,
    central_project_world,
    mobile_projector_from_wall,
    observer_matrix,
    orthographic_matrix,
    paper_equation4,
    projector_from_wall3d,
    static_projector_from_wall,
)
from mpar_addon.errors import GeometryError
from mpar_addon.geometry import apply_homography, compose
from mpar_addon.rig import Intrinsics, invert_rigid, look_at, plane_homography
from mpar_addon.wall import WallFrame

RNG = np.random.default_rng(7)


def test_observer_matrix_is_the_papers_matrix_form_exactly():
    for _ in range(50):
        # whole millimetres: the paper's product (d * -c_x + c_x * d ...) is then exact in
        # floating point too, so the matrices must be identical, not just close
        ex, ey = RNG.integers(-3000, 3000, 2).astype(float)
        ez = float(RNG.integers(100, 4000))
        np.testing.assert_array_equal(
            observer_matrix([ex, ey, ez]), paper_equation4(ex, ey, ez) @ PAPER_FROM_WALL3D
        )
        ex, ey, ez = RNG.uniform(-3000, 3000), RNG.uniform(-3000, 3000), RNG.uniform(100, 4000)
        np.testing.assert_allclose(
            observer_matrix([ex, ey, ez]), paper_equation4(ex, ey, ez) @ PAPER_FROM_WALL3D, rtol=0, atol=1e-9
        )


def test_central_projection_equals_papers_formula_for_an_axis_aligned_wall():
    # The paper's frame is the world frame: wall plane Z = 0, objects at Z > 0, observer at
    # (c_x, c_y, -d).  Our wall for it: origin 0, x = +X, normal = -Z (into the observer's
    # half-space); then y = normal x x = -Y, so our wall mm (x, y) = paper (u, -v) in mm.
    wall = WallFrame(np.zeros(3), [1.0, 0.0, 0.0], [0.0, 0.0, -1.0])
    np.testing.assert_array_equal(wall.y_axis, [0.0, -1.0, 0.0])
    c_x, c_y, d = 400.0, -250.0, 1800.0  # mm
    pts_paper_mm = np.column_stack(
        [RNG.uniform(-2000, 2000, 200), RNG.uniform(-2000, 2000, 200), RNG.uniform(1, 800, 200)]
    )
    hom = paper_equation4(c_x, c_y, d) @ np.column_stack([pts_paper_mm, np.ones(200)]).T
    uv = (hom[:2] / hom[2]).T
    # ours, the general route: world metres -> wall frame -> eq. 4 in our frame
    pts_world_m = pts_paper_mm / 1000.0
    eye_world_m = np.array([c_x, c_y, -d]) / 1000.0
    eye_mm = wall.to_wall_mm(eye_world_m[None])[0]
    ours, valid = central_project(wall.to_wall_mm(pts_world_m), eye_mm)
    assert valid.all()
    np.testing.assert_allclose(ours[:, 0], uv[:, 0], rtol=0, atol=1e-9)
    np.testing.assert_allclose(ours[:, 1], -uv[:, 1], rtol=0, atol=1e-9)
    # and the independent world-space ray/plane intersection agrees
    world, valid_w = central_project_world(pts_world_m, eye_world_m, wall)
    assert valid_w.all()
    np.testing.assert_allclose(world, ours, atol=1e-9)


@pytest.mark.parametrize("seed", range(5))
def test_any_wall_orientation(seed):
    rng = np.random.default_rng(seed)
    normal = rng.normal(size=3)
    x = rng.normal(size=3)
    wall = WallFrame(rng.uniform(-5, 5, 3), x, normal)
    eye_mm = np.array([rng.uniform(-2000, 2000), rng.uniform(-2000, 2000), rng.uniform(300, 3000)])
    pts_mm = np.column_stack(
        [rng.uniform(-3000, 3000, 100), rng.uniform(-3000, 3000, 100), rng.uniform(-900, -1, 100)]
    )
    world = wall.to_world_m(pts_mm)
    eye_world = wall.to_world_m(eye_mm[None])[0]
    a, va = central_project(pts_mm, eye_mm)
    b, vb = central_project_world(world, eye_world, wall)
    assert va.all() and vb.all()
    np.testing.assert_allclose(a, b, atol=1e-6)


def test_points_on_the_wall_do_not_move_and_far_points_converge_to_the_eye():
    eye = np.array([500.0, 1600.0, 1500.0])
    on_wall = np.column_stack([RNG.uniform(-1000, 1000, 10), RNG.uniform(0, 2000, 10), np.zeros(10)])
    out, valid = central_project(on_wall, eye)
    assert valid.all()
    np.testing.assert_allclose(out, on_wall[:, :2], atol=1e-9)
    far, _ = central_project(np.array([[3000.0, -500.0, -1e9]]), eye)
    np.testing.assert_allclose(far[0], eye[:2], atol=1e-2)  # 2.5 m off at 1e6 m depth: ~4 um


def test_edge_cases_never_give_nan():
    eye = np.array([0.0, 0.0, 1000.0])
    pts = np.array(
        [
            [10.0, 20.0, 1000.0],  # at the eye's depth
            [10.0, 20.0, 1500.0],  # behind the eye
            [10.0, 20.0, 999.5],  # within near_mm of it
            [10.0, 20.0, 500.0],  # in front of the wall, before the eye: projects fine
            [10.0, 20.0, -300.0],  # behind the wall
        ]
    )
    out, valid = central_project(pts, eye)
    assert np.all(np.isfinite(out))
    np.testing.assert_array_equal(valid, [False, False, False, True, True])
    np.testing.assert_array_equal(out[~valid], 0.0)
    for bad in ([0.0, 0.0, 0.0], [0.0, 0.0, -10.0], [np.nan, 0.0, 100.0], [1.0, 2.0]):
        with pytest.raises(GeometryError):
            central_project(pts, bad)
    with pytest.raises(GeometryError, match="on or behind the wall plane"):
        observer_matrix([0.0, 0.0, -1.0])
    with pytest.raises(GeometryError, match=r"\(N, 3\)"):
        central_project(np.zeros((4, 2)), eye)
    with pytest.raises(GeometryError, match="NaN"):
        central_project(np.full((1, 3), np.nan), eye)


def test_static_and_mobile_projectors_agree():
    proj = Intrinsics.from_throw_ratio(1920, 1080, 1.2)
    cam = Intrinsics.from_hfov(1280, 720, 75.0)
    wall3d_from_proj = look_at([1800.0, 1300.0, 2000.0], [2000.0, 1200.0, 0.0])
    proj_from_wall3d = invert_rigid(wall3d_from_proj)
    static = static_projector_from_wall(proj, proj_from_wall3d)
    # the mobile chain: a camera beside the projector sees the wall; projector_from_camera is
    # the plane-induced homography between the two images of the wall plane
    cam_from_wall3d = invert_rigid(look_at([1900.0, 1380.0, 2000.0], [2000.0, 1200.0, 0.0]))
    camera_from_wall = plane_homography(cam, cam_from_wall3d)
    projector_from_camera = compose(static, np.linalg.inv(camera_from_wall))
    mobile = mobile_projector_from_wall(projector_from_camera, camera_from_wall)
    np.testing.assert_allclose(mobile / mobile[2, 2], static / static[2, 2], atol=1e-9)
    # a hidden point seen from the eye: the projector pixel from the 3x4 matrix equals
    # projecting the ray's hit on the wall with the projector's K [R|t]
    eye = np.array([1500.0, 1600.0, 1400.0])
    p = np.array([2100.0, 900.0, -250.0])
    m = projector_from_wall3d(static, eye)
    h = m @ np.r_[p, 1.0]
    px = h[:2] / h[2]
    hit, _ = central_project(p[None], eye)
    cam_pt = proj_from_wall3d @ np.r_[hit[0], 0.0, 1.0]
    direct = proj.K @ cam_pt[:3]
    np.testing.assert_allclose(px, direct[:2] / direct[2], atol=1e-6)
    np.testing.assert_allclose(apply_homography(static, hit), px[None], atol=1e-6)
    # and without an eye, the orthographic foot point
    ho = projector_from_wall3d(static, None) @ np.r_[p, 1.0]
    np.testing.assert_allclose(ho[:2] / ho[2], apply_homography(static, p[None, :2])[0], atol=1e-6)
    np.testing.assert_array_equal(orthographic_matrix() @ np.r_[p, 1.0], [p[0], p[1], 1.0])
