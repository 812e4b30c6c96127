"""mpar_addon.bim.silhouettes: per-element outlines (exact, rasterised, holes, depth limits), real files."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpar_addon.bim.model import ElementInfo, load_model
from mpar_addon.bim.outline_renderer import OutlineRenderer
from mpar_addon.bim.projection import (
    central_project,
)
from mpar_addon.bim.silhouettes import ElementOutline, outline_distance_mm, silhouettes
from mpar_addon.bim.wall_face import wall_face
from mpar_addon.bim.wall_scene import WallScene
from mpar_addon.errors import GeometryError
from tests.bim.meshes import WALL, box_mesh, merged, mesh, projector_view, scene_of

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "samples" / "demo_wall.ifc"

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
    segs, _ = r.segments_px(projector_view((0.0, 0.0, 600.0, 600.0)), None)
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
