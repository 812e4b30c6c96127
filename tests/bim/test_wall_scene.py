"""mpar_addon.bim.wall_scene: element meshes in the wall frame, their topology, depth and window."""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon.bim.wall_scene import WallScene
from mpar_addon.errors import GeometryError
from mpar_addon.wall import WallFrame
from tests.bim.meshes import WALL, box_mesh, mesh, scene_of


def test_a_box_behind_the_wall_in_wall_millimetres():
    v, f = box_mesh((1.0, 0.2, 0.5), (2.0, 0.3, 0.8))  # world m; the room is at y < 0
    sc = scene_of(mesh("box", v, f))
    assert sc.element_count == 1 and sc.triangle_count == 12 and sc.faces.shape == (12, 3)
    assert sc.closed[0] and sc.convex[0] and not sc.edge_always.any()
    assert (sc.depth_min_mm[0], sc.depth_max_mm[0]) == pytest.approx((200.0, 300.0))
    assert sc.extent_mm() == pytest.approx((1000.0, 500.0, 2000.0, 800.0))
    np.testing.assert_allclose(sc.element_vertices(0), WALL.to_wall_mm(v), atol=1e-9)
    # outward normals: the face nearest the room (wall z = -200) looks into the room (+z)
    centres = sc.vertices_mm[sc.faces].mean(axis=1)
    front = np.isclose(centres[:, 2], -200.0)
    assert front.sum() == 2 and np.all(sc.face_normals[front, 2] > 0.99)


def test_an_inside_out_box_gets_outward_normals_and_an_open_sheet_is_open():
    v, f = box_mesh((0.0, 0.1, 0.0), (0.5, 0.2, 0.5))
    inside_out = scene_of(mesh("box", v, f[:, ::-1]))
    outward = scene_of(mesh("box", v, f))
    np.testing.assert_allclose(inside_out.face_normals, outward.face_normals, atol=1e-12)  # flipped back
    sheet = np.array([[0.0, 0.3, 0.0], [0.5, 0.3, 0.0], [0.5, 0.3, 0.5], [0.0, 0.3, 0.5]])
    sc = scene_of(mesh("sheet", sheet, np.array([[0, 1, 2], [0, 2, 3]])))
    assert not sc.closed[0] and not sc.convex[0] and sc.edge_always.sum() == 4  # the rim, not the diagonal


def test_window_and_bad_walls_are_checked():
    v, f = box_mesh((1.0, 0.2, 0.5), (2.0, 0.3, 0.8))
    assert scene_of(mesh("box", v, f), window=(0, 0, 3000, 2000)).window_mm == (0.0, 0.0, 3000.0, 2000.0)
    with pytest.raises(GeometryError, match=r"window_mm \(10, 0, 5, 2000\) must be"):
        scene_of(mesh("box", v, f), window=(10, 0, 5, 2000))
    with pytest.raises(GeometryError, match="wall must be a WallFrame or WallFace, got str"):
        WallScene.build([mesh("box", v, f)], "the wall")
    empty = WallScene.build([], WallFrame(np.zeros(3), [1.0, 0, 0], [0, -1.0, 0]))
    assert empty.element_count == 0 and empty.extent_mm() is None
