"""mpar_addon.bim.silhouettes: equation 4 against the paper, any wall orientation, edge cases, outlines."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpar_addon.bim.model import ElementInfo, ElementMesh, load_model
from mpar_addon.bim.outline_renderer import OutlineRenderer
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
from mpar_addon.bim.silhouettes import ElementOutline, outline_distance_mm, silhouettes
from mpar_addon.bim.wall_face import wall_face
from mpar_addon.bim.wall_scene import WallScene
from mpar_addon.errors import GeometryError
from mpar_addon.geometry import apply_homography, compose
from mpar_addon.rig import Intrinsics, invert_rigid, look_at, plane_homography
from mpar_addon.wall import WallFrame

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "samples" / "demo_wall.ifc"
RNG = np.random.default_rng(7)

# --- meshes for the tests ---------------------------------------------------------------


def box_mesh(lo, hi):
    """A closed, outward-oriented box (world metres)."""
    (x0, y0, z0), (x1, y1, z1) = lo, hi
    v = np.array(
        [
            [x0, y0, z0],
            [x1, y0, z0],
            [x1, y1, z0],
            [x0, y1, z0],
            [x0, y0, z1],
            [x1, y0, z1],
            [x1, y1, z1],
            [x0, y1, z1],
        ],
        dtype=float,
    )
    f = np.array(
        [
            [0, 2, 1],
            [0, 3, 2],
            [4, 5, 6],
            [4, 6, 7],
            [0, 1, 5],
            [0, 5, 4],
            [2, 3, 7],
            [2, 7, 6],
            [1, 2, 6],
            [1, 6, 5],
            [3, 0, 4],
            [3, 4, 7],
        ]
    )
    return v, f


def mesh(name, v, f, cls="IfcPipeSegment"):
    return ElementMesh(ElementInfo(global_id=name, ifc_class=cls, name=name), v, f)


def merged(*parts):
    vs, fs, off = [], [], 0
    for v, f in parts:
        vs.append(v)
        fs.append(f + off)
        off += len(v)
    return np.vstack(vs), np.vstack(fs)


# The test wall: world plane y = 0, room at y < 0 (normal -Y), x along +X, y up (+Z).
WALL = WallFrame(np.zeros(3), [1.0, 0.0, 0.0], [0.0, -1.0, 0.0])


def scene_of(*meshes, window=None):
    return WallScene.build(list(meshes), WALL, window)


# --- equation 4 ------------------------------------------------------------------------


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


# --- the two projector variants (paper §3.3) --------------------------------------------------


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


# --- outlines --------------------------------------------------------------------------------


def test_box_outline_is_exact_in_both_modes():
    # a box behind the wall: x 1..2 m, depth 0.2..0.3 m, height 0.5..0.8 m
    v, f = box_mesh((1.0, 0.2, 0.5), (2.0, 0.3, 0.8))
    sc = scene_of(mesh("box", v, f))
    assert sc.closed[0] and sc.convex[0]
    assert (sc.depth_min_mm[0], sc.depth_max_mm[0]) == pytest.approx((200.0, 300.0))
    ortho = silhouettes(sc)
    (o,) = ortho.outlines
    assert o.exact and not o.clipped
    np.testing.assert_allclose(o.bounds_mm(), [[1000, 500], [2000, 800]], atol=1e-9)
    assert o.area_mm2() == pytest.approx(1000 * 300)
    eye = np.array([500.0, 1600.0, 1500.0])
    obs = silhouettes(sc, eye).outlines[0]
    corners = WALL.to_wall_mm(
        np.array([[x, y, z] for x in (1.0, 2.0) for y in (0.2, 0.3) for z in (0.5, 0.8)])
    )
    proj, _ = central_project(corners, eye)
    # the outline's vertices are projected corners, and its extent is theirs
    np.testing.assert_allclose(obs.bounds_mm(), [proj.min(axis=0), proj.max(axis=0)], atol=1e-9)
    for q in obs.polygons_mm[0]:
        assert np.min(np.linalg.norm(proj - q, axis=1)) < 1e-9


def test_nonconvex_outline_is_within_half_a_cell():
    # an L: two boxes, overlapping at the corner (not convex, so rasterised)
    a = box_mesh((0.0, 0.2, 0.0), (1.0, 0.25, 0.1))
    b = box_mesh((0.0, 0.2, 0.0), (0.1, 0.25, 1.0))
    v, f = merged(a, b)
    sc = scene_of(mesh("L", v, f, "IfcPipeFitting"))
    assert not sc.convex[0]
    for res in (2.0, 5.0):
        o = silhouettes(sc, resolution_mm=res).outlines[0]
        assert not o.exact
        np.testing.assert_allclose(o.bounds_mm(), [[0, 0], [1000, 1000]], atol=res / 2 + 1e-9)
        assert o.area_mm2() == pytest.approx(1000 * 100 + 100 * 900, rel=0.03)


def test_holes_are_kept():
    # a square frame 1 m with a 0.6 m hole, as four bars
    bars = [
        box_mesh((0.0, 0.2, 0.0), (1.0, 0.25, 0.2)),
        box_mesh((0.0, 0.2, 0.8), (1.0, 0.25, 1.0)),
        box_mesh((0.0, 0.2, 0.0), (0.2, 0.25, 1.0)),
        box_mesh((0.8, 0.2, 0.0), (1.0, 0.25, 1.0)),
    ]
    v, f = merged(*bars)
    o = silhouettes(scene_of(mesh("frame", v, f))).outlines[0]
    assert len(o.polygons_mm) == 1 and len(o.holes_mm) == 1
    assert o.area_mm2() == pytest.approx(1e6 - 600 * 600, rel=0.02)


def test_elements_in_front_and_behind_the_eye():
    front = box_mesh((0.0, -0.4, 0.0), (0.2, -0.1, 0.2))  # in the room
    deep = box_mesh((0.0, 0.1, 0.0), (0.2, 0.2, 0.2))
    sc = scene_of(mesh("front", *front), mesh("deep", *deep))
    s = silhouettes(sc, None)
    assert [o.global_id for o in s.outlines] == ["deep"]
    assert dict(s.excluded) == {"front": "in front of the wall face"}
    s = silhouettes(sc, None, include_in_front=True)
    assert {o.global_id for o in s.outlines} == {"front", "deep"}
    # an eye 250 mm from the wall: the room box (100..400 mm out) straddles its depth plane
    s = silhouettes(sc, [100.0, 100.0, 250.0], include_in_front=True)
    by = s.by_global_id()
    assert by["front"].clipped
    for o in s.outlines:
        for p in o.polygons_mm:
            assert np.all(np.isfinite(p))
    # an eye 50 mm from the wall: the room box is entirely at or behind the eye's depth
    s = silhouettes(sc, [100.0, 100.0, 50.0], include_in_front=True)
    assert dict(s.excluded)["front"] == "at or behind the eye's depth"
    with pytest.raises(GeometryError):
        silhouettes(sc, [0.0, 0.0, 0.0])


def test_max_depth_and_window():
    near = box_mesh((0.0, 0.05, 0.0), (0.2, 0.1, 0.2))
    far = box_mesh((0.5, 1.0, 0.0), (0.7, 1.2, 0.2))
    sc = scene_of(mesh("near", *near), mesh("far", *far), window=(0.0, 0.0, 600.0, 1000.0))
    s = silhouettes(sc, max_depth_mm=500.0)
    assert [o.global_id for o in s.outlines] == ["near"]
    s = silhouettes(sc)
    far_o = s.by_global_id()["far"]
    assert far_o.clipped and far_o.bounds_mm()[1, 0] == pytest.approx(600.0)
    s = silhouettes(sc, window_mm=(1000.0, 1000.0, 2000.0, 2000.0))
    assert {g for g, r in s.excluded if r == "outside the window"} == {"near", "far"}


def test_demo_silhouettes_and_the_basin_in_the_room():
    m = load_model(DEMO, processes=1)
    face = wall_face(m, "W-01 demo wall")
    sc = WallScene.build(m, face)
    assert sc.window_mm == (0.0, 0.0, 4000.0, 2700.0)
    assert "3m1xTdX6nJlwt4htM07mSH" not in [i.global_id for i in sc.infos]  # the wall itself
    s = silhouettes(sc)
    names = {o.info.name: o for o in s.outlines}
    assert len(names) == 9 and dict(s.excluded)[m.elements[-1].info.global_id] == "in front of the wall face"
    pipe = names["P-CW-1"]
    assert pipe.exact
    np.testing.assert_allclose(pipe.bounds_mm(), [[200, 883.15], [2950, 916.85]], atol=1.0)
    assert pipe.depth_min_mm == pytest.approx(213.15, abs=0.5)
    assert names["T-CW-1"].depth_min_mm == pytest.approx(-20.0, abs=1e-6)  # pokes into the room
    e = silhouettes(sc, [1200.0, 1600.0, 1500.0])
    # deeper things move more towards the eye's foot point than shallow ones
    y_ortho = names["P-HR-1"].bounds_mm().mean(axis=0)[1]
    y_eye = e.by_global_id()[names["P-HR-1"].global_id].bounds_mm().mean(axis=0)[1]
    assert y_eye > y_ortho + 100


# --- the live renderer ----------------------------------------------------------------------


def _projector_view(window):
    x0, y0, x1, y1 = window
    proj = Intrinsics.from_throw_ratio(1280, 720, 1.2)
    cx, cy = (x0 + x1) / 2, (y0 + y1) / 2
    wall3d_from_proj = look_at([cx, cy, (x1 - x0) * 1.3], [cx, cy, 0.0])
    return static_projector_from_wall(proj, invert_rigid(wall3d_from_proj))


def test_renderer_draws_the_outline_edges():
    v, f = box_mesh((1.0, 0.2, 0.5), (2.0, 0.3, 0.8))
    sc = scene_of(mesh("box", v, f))
    r = OutlineRenderer(sc, [(0, 255, 0)])
    h = _projector_view((0.0, 0.0, 3000.0, 1300.0))
    canvas = np.zeros((720, 1280, 3), np.uint8)
    r.draw(canvas, h, None, thickness_px=1)
    lit = np.argwhere(canvas[:, :, 1] > 0)
    corners = apply_homography(
        h, np.array([[1000.0, 500.0], [2000.0, 500.0], [2000.0, 800.0], [1000.0, 800.0]])
    )
    # the drawn pixels are the box's four sides in projector pixels
    np.testing.assert_allclose(lit[:, ::-1].min(axis=0), corners.min(axis=0), atol=1.0)
    np.testing.assert_allclose(lit[:, ::-1].max(axis=0), corners.max(axis=0), atol=1.0)
    segs, _ = r.segments_px(h, None)
    assert len(segs) == 4  # the silhouette of a box seen head-on: its four front edges


def test_renderer_edge_cases_stay_finite_and_keep_the_canvas():
    front = box_mesh((0.0, -0.4, 0.0), (0.2, -0.1, 0.2))
    deep = box_mesh((0.0, 0.1, 0.0), (0.2, 0.2, 0.2))
    sc = scene_of(mesh("front", *front), mesh("deep", *deep))
    r = OutlineRenderer(sc, [(255, 0, 0), (0, 0, 255)], element_mask=np.array([True, True]))
    h = _projector_view((0.0, 0.0, 400.0, 400.0))
    for eye in ([100.0, 100.0, 250.0], [100.0, 100.0, 1.0], [5000.0, -4000.0, 30.0], None):
        canvas = np.full((720, 1280, 3), 7, np.uint8)
        segs, _ = r.segments_px(h, eye)
        assert np.all(np.isfinite(segs))
        for thickness in (1, 3):
            r.draw(canvas, h, eye, thickness_px=thickness)
            assert canvas.min() == 7  # max-combined: nothing was erased
    with pytest.raises(GeometryError):
        r.draw(np.zeros((10, 10), np.uint8), h, None)
    with pytest.raises(GeometryError):
        OutlineRenderer(sc, [(0, 0, 0)])


def test_renderer_matches_the_outline_polygons():
    m = load_model(DEMO, processes=1)
    sc = WallScene.build(m, wall_face(m, "W-01 demo wall"))
    h = _projector_view(sc.window_mm)
    eye = np.array([1000.0, 1500.0, 1200.0])
    r = OutlineRenderer(sc)
    segs, _ = r.segments_px(h, eye)
    # every segment end lies on (or within a pixel of) some element's outline in the wall
    s = silhouettes(sc, eye, resolution_mm=1.0)
    outline_px = np.vstack([apply_homography(h, p) for o in s.outlines for p in o.polygons_mm])
    ends = segs.reshape(-1, 2)
    assert len(ends) > 50
    import cv2

    mask = np.zeros((720, 1280), np.uint8)
    for o in s.outlines:
        for p in o.polygons_mm:
            q = np.round(apply_homography(h, p)).astype(np.int32)
            cv2.polylines(mask, [q], True, 255, 5)
    inside = (ends[:, 0] >= 0) & (ends[:, 0] < 1280) & (ends[:, 1] >= 0) & (ends[:, 1] < 720)
    e = np.round(ends[inside]).astype(int)
    assert (mask[e[:, 1], e[:, 0]] > 0).mean() > 0.97
    assert outline_px.shape[1] == 2


def test_degenerate_and_open_meshes():
    flat = np.array([[0.0, 0.2, 0.0], [1.0, 0.2, 0.0], [2.0, 0.2, 0.0]])  # collinear: no area
    sheet = np.array([[0.0, 0.3, 0.0], [0.5, 0.3, 0.0], [0.5, 0.3, 0.5], [0.0, 0.3, 0.5]])  # open, one quad
    sc = scene_of(
        mesh("flat", flat, np.array([[0, 1, 2]])), mesh("sheet", sheet, np.array([[0, 1, 2], [0, 2, 3]]))
    )
    assert not sc.closed[1]
    s = silhouettes(sc)
    assert dict(s.excluded) == {"flat": "degenerate geometry (no triangle has an area)"}
    (o,) = s.outlines
    assert o.area_mm2() == pytest.approx(500 * 500, rel=0.02)
    r = OutlineRenderer(sc)
    segs, _ = r.segments_px(_projector_view((0.0, 0.0, 600.0, 600.0)), None)
    assert len(segs) == 4  # an open sheet: its four boundary edges, not the diagonal


# --- outlines from the fast geometry passes -------------------------------------------------

SHARED_IFC = REPO.parent / "shared" / "ifc"


@pytest.mark.skipif(not (SHARED_IFC / "Duplex_A_20110907.ifc").is_file(), reason="no shared models")
def test_fast_geometry_outlines_agree_with_the_ordinary_pass_on_a_real_file():
    from mpar_addon.bim.wall_face import auto_wall_frame

    path = SHARED_IFC / "Duplex_A_20110907.ifc"
    fast = load_model(path, classes=["IfcElement"], processes=1)
    ordinary = load_model(path, classes=["IfcElement"], processes=1, cull_openings=False)
    frame, window = auto_wall_frame(ordinary)
    for eye in (None, [0.3 * window[2], 0.5 * window[3], 1500.0]):
        a = silhouettes(WallScene.build(fast, frame, window), eye)
        b = silhouettes(WallScene.build(ordinary, frame, window), eye).by_global_id()
        assert {o.global_id for o in a.outlines} == set(b)
        worst = 0.0
        for o in a.outlines:
            r = b[o.global_id]
            assert o.exact == r.exact
            same = len(o.polygons_mm) == len(r.polygons_mm) and len(o.holes_mm) == len(r.holes_mm)
            rings = [*o.polygons_mm, *o.holes_mm], [*r.polygons_mm, *r.holes_mm]
            if same and all(p.shape == q.shape and np.allclose(p, q) for p, q in zip(*rings, strict=True)):
                continue  # the same polygons (most of them)
            d = outline_distance_mm(o, r)
            if o.exact:  # convex hulls of the same solids: the same polygon
                assert d < 1e-6
            worst = max(worst, d)
        # rasterised outlines of the same solid, triangulated differently: within one 2 mm cell
        assert worst <= 2.0 * np.sqrt(2.0) + 1e-6


def test_outline_distance():
    sq = ElementOutline(0, ElementInfo("a", "IfcWall"), [np.array([[0.0, 0], [10, 0], [10, 10], [0, 10]])])
    moved = ElementOutline(0, ElementInfo("a", "IfcWall"), [np.array([[0.0, 0], [10, 0], [10, 13], [0, 13]])])
    assert outline_distance_mm(sq, sq) == pytest.approx(0.0, abs=1e-12)
    assert outline_distance_mm(sq, moved) == pytest.approx(3.0)
    assert outline_distance_mm(moved, sq) == pytest.approx(3.0)
    holed = ElementOutline(
        0, ElementInfo("a", "IfcWall"), sq.polygons_mm, [np.array([[4.0, 4], [6, 4], [6, 6], [4, 6]])]
    )
    assert outline_distance_mm(sq, holed) == pytest.approx(4.0)  # the hole's rim is 4 mm inside
    with pytest.raises(GeometryError):
        outline_distance_mm(sq, ElementOutline(0, ElementInfo("a", "IfcWall"), []))
