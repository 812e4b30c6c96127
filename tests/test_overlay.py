import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError
from mpar_addon.overlay import (
    Overlay,
    Polygon,
    Polyline,
    Raster,
    Text,
    draw_overlay,
    load_overlay,
    overlay_from_dict,
    overlay_to_dict,
    parse_color,
)

# 1 mm = 2 px, wall y up -> image y down, wall (0, 0) at pixel (100, 500)
PFW = np.array([[2.0, 0.0, 100.0], [0.0, -2.0, 500.0], [0.0, 0.0, 1.0]])


def canvas():
    return np.zeros((600, 800, 3), np.uint8)


def test_polyline_lands_where_the_homography_says():
    c = draw_overlay(
        Overlay([Polyline(np.array([[0.0, 100.0], [300.0, 100.0]]), (0, 0, 255), 5.0)]), PFW, canvas()
    )
    ys, xs = np.nonzero(c[..., 2] > 128)
    assert abs(ys.mean() - 300.0) < 0.6 and xs.min() <= 101 and xs.max() >= 699
    assert 8 <= (c[:, 400, 2] > 128).sum() <= 12  # 5 mm = 10 px wide


def test_polygon_text_and_dashed():
    o = Overlay(
        [
            Polygon(np.array([[0, 0], [50, 0], [50, 50], [0, 50.0]]), (0, 255, 0), outline=(255, 255, 255)),
            Text("DN50", np.array([100.0, 200.0]), 20.0),
            Polyline(np.array([[0.0, 150.0], [300.0, 150.0]]), (255, 0, 0), 3.0, dashed=True),
        ]
    )
    c = draw_overlay(o, PFW, canvas())
    assert c[450, 150, 1] == 255  # inside the square (wall 25, 25)
    assert c[100:110, 300:400].any()  # text near wall (100, 200) -> pixel (300, 100)
    row = c[200, 100:700, 0] > 128
    assert 0.3 < row.mean() < 0.7  # dashes: about half on


def test_raster_is_warped_onto_its_wall_rectangle():
    img = np.zeros((10, 20, 3), np.uint8)
    img[:, :10] = (255, 0, 0)  # left half blue
    img[:, 10:] = (0, 0, 255)  # right half red
    c = draw_overlay(Overlay([Raster(img, (0.0, 0.0, 200.0, 100.0))]), PFW, canvas())
    assert c[400, 150, 0] > 200 and c[400, 150, 2] < 50  # wall (25, 50): left half
    assert c[400, 450, 2] > 200 and c[400, 450, 0] < 50  # wall (175, 50): right half
    assert c[250, 150].max() == 0  # above the rectangle (wall y 125): untouched


def test_content_behind_the_projector_is_clipped_not_mirrored():
    # w = 1 - x/100: wall points with x > 100 lie behind the projector
    m = np.array([[1.0, 0, 0], [0, 1.0, 0], [-0.01, 0, 1.0]])
    c = draw_overlay(
        Overlay([Polyline(np.array([[0.0, 10.0], [200.0, 10.0]]), (255, 255, 255), 1.0)]), m, canvas()
    )
    assert c.any()
    ys, xs = np.nonzero(c[..., 0] > 100)
    # u = x / w, v = 10 / w: the visible half maps onto the ray v = 10 + u / 10, nothing else
    assert xs.max() == 799 and np.abs(ys - (10 + xs / 10)).max() < 2.0


def test_bad_input():
    with pytest.raises(GeometryError, match=r"\(N, 2\)"):
        Polyline(np.zeros((3, 3)))
    with pytest.raises(GeometryError, match="at least 2"):
        Polyline(np.zeros((1, 2)))
    with pytest.raises(ConfigError, match="#rrggbb"):
        parse_color("red")
    with pytest.raises(ConfigError, match="x1 > x0"):
        Raster(np.zeros((2, 2, 3), np.uint8), (0, 0, 0, 1))
    with pytest.raises(GeometryError, match="finite"):
        draw_overlay(Overlay(), np.full((3, 3), np.nan), canvas())
    with pytest.raises(ConfigError, match="missing field 'points_mm'"):
        overlay_from_dict({"primitives": [{"type": "polyline"}]})


def test_file_round_trip(tmp_path, root):
    o = load_overlay(root / "samples" / "pipes_overlay.json")
    d = overlay_to_dict(o)
    assert overlay_to_dict(overlay_from_dict(d)) == d
    with pytest.raises(ConfigError, match="not found"):
        load_overlay(tmp_path / "none.json")


def test_compile_culls_content_outside_the_picture_only():
    from mpar_addon.overlay import compile_overlay

    # wall mm -> projector px: 1 px per mm, y flipped, picture 400 x 300 px = wall x 0..400, y 0..300
    m = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 300.0], [0.0, 0.0, 1.0]])
    inside = Polyline(np.array([[50.0, 50.0], [350.0, 50.0]]), (0, 255, 0), 4.0)
    straddling = Polyline(np.array([[-500.0, 150.0], [100.0, 150.0]]), (0, 255, 0), 4.0)
    outside = Polyline(np.array([[900.0, 50.0], [1200.0, 80.0]]), (0, 255, 0), 4.0)
    far_text = Text("far", np.array([5000.0, 100.0]), 20.0)
    ops = compile_overlay(Overlay([inside, straddling, outside, far_text]), m, (400, 300))
    assert len(ops) == 2
    xs = np.vstack(ops[1].paths_px)[:, 0]
    assert xs.min() >= -400 and xs.max() == pytest.approx(100.0)
    c = draw_overlay(Overlay([straddling]), m, np.zeros((300, 400, 3), np.uint8))
    assert c[150, 50, 1] == 255 and c[150, 150, 1] == 0
