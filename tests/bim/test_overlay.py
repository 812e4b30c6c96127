"""mpar_addon.bim.overlay: styling, the OverlayProvider protocol, legend, live drawing, preview."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from mpar_addon.bim.model import load_model
from mpar_addon.bim.overlay import (
    BimOverlayProvider,
    BimStyle,
    assign_colors,
    default_eye_mm,
    legend_entries,
    provider_from_scene,
    render_preview,
)
from mpar_addon.bim.projection import static_projector_from_wall
from mpar_addon.bim.wall_face import wall_face
from mpar_addon.bim.wall_scene import WallScene
from mpar_addon.errors import ConfigError
from mpar_addon.geometry import apply_homography
from mpar_addon.overlay import (
    Overlay,
    Polygon,
    Polyline,
    Text,
    draw_overlay,
    overlay_from_dict,
    overlay_to_dict,
    parse_color,
)
from mpar_addon.rig import Intrinsics, invert_rigid, look_at
from mpar_addon.tags import load_layout

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "samples" / "demo_wall.ifc"
LAYOUT = REPO / "samples" / "demo_layout.json"


@pytest.fixture(scope="module")
def scene():
    m = load_model(DEMO, processes=1)
    return WallScene.build(m, wall_face(m, "W-01 demo wall"))


@pytest.fixture()
def provider(scene):
    return BimOverlayProvider(scene)


def _texts(overlay: Overlay) -> list[str]:
    return [p.text for p in overlay.primitives if isinstance(p, Text)]


def test_colours_follow_system_types_and_stay_distinct(scene):
    groups, colors = assign_colors(scene.infos, BimStyle())
    assert colors["Domestic cold water"] == "#2f9bff"
    assert colors["Supply air"] == "#4cff6a"
    assert colors["Power circuit L1"] == "#ffe14d"
    # two heating systems: the second one is a lighter shade of the same orange
    assert colors["Heating flow"] == "#ff8c1a" and colors["Heating return"] != colors["Heating flow"]
    assert len(set(colors.values())) == len(colors)
    assert assign_colors(scene.infos, BimStyle()) == (groups, colors)  # deterministic
    by_class = assign_colors(scene.infos, BimStyle(color_by="class"))[1]
    assert by_class["duct (IfcDuctSegment)"] == "#4cff6a"
    override = assign_colors(scene.infos, BimStyle(colors={"Supply air": "#123456"}))[1]
    assert override["Supply air"] == "#123456"


def test_orthographic_overlay_has_fills_outlines_labels_and_legend(provider):
    o = provider.overlay_for(None)
    assert isinstance(o, Overlay) and o.name == "bim orthographic"
    texts = _texts(o)
    assert "P-CW-1 DN25 213mm" in texts
    assert "C-L1-1 DN20 50mm" in texts
    assert "T-CW-1 DN25 at face" in texts
    assert "Domestic cold water" in texts and any(t.startswith("dashed") for t in texts)
    lines = {
        p.layer: p
        for p in o.primitives
        if isinstance(p, Polyline) and p.layer.startswith("bim/") and p.closed
    }
    conduit = next(p for k, p in lines.items() if k.endswith(provider.scene.infos[7].global_id))
    pipe = next(p for k, p in lines.items() if k.endswith(provider.scene.infos[0].global_id))
    assert not conduit.dashed  # 50 mm deep: solid
    assert pipe.dashed  # 213 mm deep: dashed
    assert any(isinstance(p, Polygon) for p in o.primitives)
    assert provider.overlay_for(None) is o  # cached


def test_observer_overlay_moves_with_the_eye_and_is_cached(provider):
    ortho = provider.overlay_for(None)
    a = provider.overlay_for(np.array([1000.0, 1600.0, 1500.0]))
    assert a.name == "bim observer" and a is not ortho
    assert provider.overlay_for(np.array([1001.0, 1601.0, 1500.5])) is a  # within the 5 mm quantum
    b = provider.overlay_for(np.array([3000.0, 1600.0, 1500.0]))
    assert b is not a

    def centre(ov, label):
        t = next(p for p in ov.primitives if isinstance(p, Text) and p.text.startswith(label))
        return t.anchor_mm

    assert not np.allclose(centre(a, "P-HR-1"), centre(b, "P-HR-1"))
    assert any(t.startswith("eye at (1000, 1600, 1500)") for t in _texts(a))


def test_an_eye_behind_the_wall_falls_back_to_orthographic(provider):
    o = provider.overlay_for(np.array([1000.0, 1600.0, -300.0]))
    assert o.name == "bim orthographic"
    assert provider.note and "behind the wall" in provider.note
    assert any("orthographic view" in t for t in _texts(o))
    assert provider.overlay_for(None) is not o  # the cached plain one stays unannotated


def test_overlay_draws_and_round_trips_through_json(provider):
    o = provider.overlay_for(np.array([1200.0, 1500.0, 1800.0]))
    again = overlay_from_dict(overlay_to_dict(o))
    assert len(again.primitives) == len(o.primitives)
    proj = Intrinsics.from_throw_ratio(1280, 720, 1.2)
    h = static_projector_from_wall(
        proj, invert_rigid(look_at([2000.0, 1350.0, 5000.0], [2000.0, 1350.0, 0.0]))
    )
    canvas = np.zeros((720, 1280, 3), np.uint8)
    draw_overlay(again, h, canvas)
    assert (canvas.sum(axis=2) > 0).mean() > 0.01


def test_live_fast_path_draws(provider):
    proj = Intrinsics.from_throw_ratio(1280, 720, 1.2)
    h = static_projector_from_wall(
        proj, invert_rigid(look_at([2000.0, 1350.0, 5000.0], [2000.0, 1350.0, 0.0]))
    )
    lit = []
    for eye in (None, np.array([1000.0, 1600.0, 1500.0]), np.array([0.0, 0.0, -5.0])):
        canvas = np.zeros((720, 1280, 3), np.uint8)
        provider.draw_live(canvas, h, eye)
        lit.append(canvas.sum(axis=2) > 0)
        assert lit[-1].sum() > 500
    assert (lit[0] != lit[1]).sum() > 100  # the eye changes the picture
    np.testing.assert_array_equal(lit[0], lit[2])  # an eye behind the wall draws orthographic


def test_legend(scene, provider):
    entries = legend_entries(scene.infos, BimStyle())
    assert [g for g, _ in entries] == sorted(g for g, _ in entries)
    assert ("Supply air", "#4cff6a") in entries
    assert provider.legend() == entries
    for _, c in entries:
        parse_color(c)
    o = BimOverlayProvider(scene, BimStyle(legend=False, labels=False)).overlay_for(None)
    assert not _texts(o)
    placed = BimOverlayProvider(scene, BimStyle(legend_origin_mm=(-900.0, 2700.0))).overlay_for(None)
    legend = [p for p in placed.primitives if p.layer == "bim/legend"]
    assert legend and all(p.anchor_mm[0] >= -900.0 for p in legend if isinstance(p, Text))


def test_style_validation():
    with pytest.raises(ConfigError, match="color_by"):
        BimStyle(color_by="depth")
    with pytest.raises(ConfigError):
        BimStyle(colors={"x": "blue"})
    with pytest.raises(ConfigError, match="unknown BIM style keys"):
        BimStyle.from_dict({"colour_by": "system"})
    s = BimStyle.from_dict({"color_by": "class", "legend_origin_mm": [1, 2]})
    assert s.legend_origin_mm == (1.0, 2.0)


def test_default_eye():
    np.testing.assert_allclose(default_eye_mm((0.0, 0.0, 4000.0, 2700.0)), [1200.0, 1600.0, 1500.0])
    np.testing.assert_allclose(default_eye_mm((0.0, 0.0, 1000.0, 1000.0), 900.0), [300.0, 500.0, 900.0])


def test_preview_image_puts_pipes_where_they_are(provider, scene):
    layout = load_layout(LAYOUT)
    img, image_from_wall = render_preview(provider.overlay_for(None), scene.window_mm, layout, None, 1600)
    assert img.dtype == np.uint8 and img.ndim == 3 and img.shape[1] == 1600

    def bgr_at(x_mm, y_mm):
        u, v = np.round(apply_homography(image_from_wall, np.array([[x_mm, y_mm]]))[0]).astype(int)
        return img[v, u].astype(int)

    b, g, r = bgr_at(2000.0, 900.0)  # on the cold water pipe (filled dimly in its blue)
    assert b > r and b > 20
    b, g, r = bgr_at(2000.0, 2350.0)  # inside the duct (green)
    assert g > b and g > r
    b, g, r = bgr_at(2000.0, 1900.0)  # bare wall, between tags and pipes: the wall's grey
    assert abs(b - g) < 5 and abs(g - r) < 5


def test_provider_from_a_scene_file(tmp_path):
    from mpar_addon.scene import load_scene

    scene_path = tmp_path / "scene.json"
    scene_path.write_text(
        json.dumps(
            {
                "mpar_scene": 1,
                "name": "demo",
                "layout_path": str(LAYOUT),
                "overlay": {"primitives": [{"type": "text", "text": "hello", "anchor_mm": [0, 0]}]},
                "ifc": {
                    "path": str(DEMO),
                    "wall_global_id": "W-01 demo wall",
                    "processes": 1,
                    "style": {"color_by": "class"},
                },
            }
        )
    )
    scene = load_scene(scene_path)
    provider = provider_from_scene(scene)
    o = provider.overlay_for(None)
    texts = _texts(o)
    assert texts[0] == "hello"  # the scene's own overlay comes first, under the BIM content
    assert "P-CW-1 DN25 213mm" in texts
    assert provider.style.color_by == "class"
    assert provider.scene.window_mm == (0.0, 0.0, 4000.0, 2700.0)
    scene.ifc = {**scene.ifc, "cull_openings": False}  # the ordinary pass: the same outlines
    ordinary = provider_from_scene(scene).overlay_for(None)
    assert _texts(ordinary) == texts
    scene.ifc = {"path": str(DEMO), "colour": "red"}
    with pytest.raises(ConfigError, match="unknown keys colour"):
        provider_from_scene(scene)
