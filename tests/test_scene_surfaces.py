"""The scene file's ``surfaces`` list and tags on surfaces: strict, and round-tripping."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.scene import load_scene, save_scene, scene_from_dict
from mpar_addon.tags import TagLayout

SIDE = {
    "name": "side",
    "origin_mm": [2400, 0, 0],
    "x_axis": [0, 0, 1],
    "normal": [-1, 0, 0],
    "polygon_mm": [[0, 0], [2400, 0], [2400, 2400], [0, 2400]],
    "overlay": {"primitives": [{"type": "polyline", "points_mm": [[0, 1200], [1000, 1200]]}]},
}
WALL = {
    "name": "wall",
    "polygon_mm": [[0, 0], [2400, 0], [2400, 2400], [0, 2400]],
    "ifc_global_id": "3vB2YO$MX4xv5uCqZZG05x",
}


def scene(**extra) -> dict:
    tags = [
        {"id": 0, "size_mm": 120, "center_mm": [1000, 1000]},
        {"id": 1, "size_mm": 120, "center_mm": [500, 1000], "surface": "side"},
    ]
    return {"mpar_scene": 1, "layout": {"tags": tags}, **extra}


def test_surfaces_and_tags_on_them_round_trip(tmp_path):
    s = scene_from_dict(scene(surfaces=[WALL, SIDE]))
    assert [x.name for x in s.surfaces] == ["wall", "side"]
    assert np.array_equal(s.surfaces[0].surface.room3d_from_surface3d, np.eye(4))
    assert s.surfaces[0].ifc_global_id == WALL["ifc_global_id"]
    assert len(s.surfaces[1].overlay.primitives) == 1
    assert s.layout.by_id[1].surface == "side" and s.layout.by_id[0].surface == ""
    path = save_scene(s, tmp_path / "corner.json")
    back = load_scene(path)
    assert [x.name for x in back.surfaces] == ["wall", "side"]
    assert np.allclose(
        back.surfaces[1].surface.room3d_from_surface3d, s.surfaces[1].surface.room3d_from_surface3d
    )
    assert back.layout.by_id[1].surface == "side"
    # a layout without surfaces writes no surface key (files stay as they were)
    plain = TagLayout.from_dict({"tags": [{"id": 0, "size_mm": 120, "center_mm": [0, 0]}]})
    assert "surface" not in plain.to_dict()["tags"][0]


@pytest.mark.parametrize(
    "surfaces, message",
    [
        ([{**SIDE, "colour": "red"}], "surfaces\\[0\\]: unknown key 'colour'"),
        (
            [{k: v for k, v in SIDE.items() if k != "normal"}],
            "frame needs origin_mm, x_axis and normal \\(missing normal\\)",
        ),
        ([{"name": "x"}], "needs polygon_mm \\(its outline\\) or ifc_global_id"),
        ([{**SIDE, "polygon_mm": [[0, 0], [1, 0], [2, 0]]}], "surface 'side': its polygon has no area"),
        ([SIDE, SIDE], "surface 'side' is listed twice"),
        ([{**SIDE, "overlay_path": "x.json"}], "overlay or overlay_path, not both"),
        ([{**SIDE, "normal": [0, 0, 0]}], "surface 'side': normal has zero length"),
    ],
)
def test_bad_surface_lists_are_refused_with_one_line(surfaces, message):
    with pytest.raises(ConfigError, match=message) as e:
        scene_from_dict(scene(surfaces=surfaces))
    assert "\n" not in str(e.value) and "Traceback" not in str(e.value)


def test_a_tag_on_an_unlisted_surface_is_refused():
    with pytest.raises(
        ConfigError,
        match="tag 1 lies on surface 'side', which the scene's surfaces do not list \\(listed: none\\)",
    ):
        scene_from_dict(scene())
    with pytest.raises(ConfigError, match="layout.tags\\[0\\].surface: expected a string"):
        scene_from_dict(
            {**scene(), "layout": {"tags": [{"id": 1, "size_mm": 1, "center_mm": [0, 0], "surface": 3}]}}
        )


def test_a_surface_naming_only_an_ifc_element_waits_for_the_model(tmp_path):
    s = scene_from_dict(
        scene(surfaces=[SIDE, {"name": "ceiling", "ifc_global_id": "1xS3BCk291UvhgP2dvNMKI"}])
    )
    assert s.surfaces[1].surface is None and s.surfaces[1].ifc_global_id == "1xS3BCk291UvhgP2dvNMKI"
    d = s.to_dict()["surfaces"][1]
    assert d == {"name": "ceiling", "ifc_global_id": "1xS3BCk291UvhgP2dvNMKI"}
    json.dumps(s.to_dict())
