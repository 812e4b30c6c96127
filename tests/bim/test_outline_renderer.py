"""mpar_addon.bim.outline_renderer: the live path's contour edges in projector pixels, against the outlines."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from mpar_addon.bim.model import load_model
from mpar_addon.bim.outline_renderer import OutlineRenderer
from mpar_addon.bim.silhouettes import silhouettes
from mpar_addon.bim.wall_face import wall_face
from mpar_addon.bim.wall_scene import WallScene
from mpar_addon.errors import GeometryError
from mpar_addon.geometry import apply_homography
from tests.bim.meshes import box_mesh, mesh, projector_view, scene_of

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "samples" / "demo_wall.ifc"


def test_renderer_draws_the_outline_edges():
    v, f = box_mesh((1.0, 0.2, 0.5), (2.0, 0.3, 0.8))
    sc = scene_of(mesh("box", v, f))
    r = OutlineRenderer(sc, [(0, 255, 0)])
    h = projector_view((0.0, 0.0, 3000.0, 1300.0))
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
    h = projector_view((0.0, 0.0, 400.0, 400.0))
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
    h = projector_view(sc.window_mm)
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
