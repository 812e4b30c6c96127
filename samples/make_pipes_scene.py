"""Writes the built-in scenes: samples/demo_scene.json (the demo IFC model, the main job's default),
samples/pipes_scene.json and samples/pipes_overlay.json (a hand-drawn pipe overlay).

A small pipe layout in wall millimetres over the simulator's default tag grid (10 x 6 tags of
120 mm on a 400 mm pitch, origin at the bottom-left tag's centre).  Run from the repository root:
``python samples/make_pipes_scene.py``.
"""

from __future__ import annotations

import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mpar_addon.fileio import atomic_write_json  # noqa: E402
from mpar_addon.rig import RigModel  # noqa: E402
from mpar_addon.sim.rig import default_layout  # noqa: E402


def overlay() -> dict:
    cold, hot, drain, duct, cable = "#2f8cff", "#ff4a3d", "#b07cff", "#3ddc84", "#ffd23d"
    prims = [
        {
            "type": "polyline",
            "points_mm": [[-100, 900], [1500, 900], [1500, 1500], [3700, 1500]],
            "color": cold,
            "width_mm": 22,
            "layer": "DN25 cold water",
        },
        {
            "type": "text",
            "text": "DN25 cold water  -45 mm",
            "anchor_mm": [150, 950],
            "height_mm": 45,
            "color": cold,
        },
        {
            "type": "polyline",
            "points_mm": [[-100, 1100], [1300, 1100], [1300, 1700], [3700, 1700]],
            "color": hot,
            "width_mm": 22,
            "layer": "DN25 heating",
        },
        {
            "type": "text",
            "text": "DN25 heating  -60 mm",
            "anchor_mm": [1700, 1750],
            "height_mm": 45,
            "color": hot,
        },
        {
            "type": "polyline",
            "points_mm": [[2600, -100], [2600, 1300]],
            "color": drain,
            "width_mm": 50,
            "layer": "DN50 drain",
        },
        {
            "type": "text",
            "text": "DN50 drain  -90 mm",
            "anchor_mm": [2650, 300],
            "height_mm": 45,
            "color": drain,
        },
        {
            "type": "polygon",
            "points_mm": [[500, 200], [1900, 200], [1900, 500], [500, 500]],
            "color": "#0b3d1f",
            "outline": duct,
            "outline_width_mm": 10,
            "layer": "duct 300x1400",
        },
        {
            "type": "text",
            "text": "duct 1400x300  -120 mm",
            "anchor_mm": [560, 300],
            "height_mm": 45,
            "color": duct,
        },
        {
            "type": "polyline",
            "points_mm": [[3200, -100], [3200, 2100]],
            "color": cable,
            "width_mm": 12,
            "dashed": True,
            "layer": "conduit 20",
        },
        {"type": "text", "text": "conduit M20", "anchor_mm": [3240, 1100], "height_mm": 40, "color": cable},
    ]
    return {"name": "demo pipes", "primitives": prims}


def scene() -> dict:
    rig = RigModel.default()
    return {
        "mpar_scene": 1,
        "name": "built-in simulated rig: pipes behind a tagged wall",
        "layout": default_layout().to_dict(),
        "projector": {"width": rig.projector.width, "height": rig.projector.height},
        "camera": {"intrinsics": rig.camera.to_dict(), "gamma": 2.2},
        "rig": rig.to_dict(),
        "overlay_path": "pipes_overlay.json",
        "observers": [{"name": "standing worker", "eye_mm": [1800.0, 1650.0, 1500.0]}],
        "session": {},
        "sim": {"noise_sigma": 2.0, "blur_px": 0.7},
    }


def demo_scene() -> dict:
    """The main job's default: the demo IFC model (samples/demo_wall.ifc, made by
    make_demo_ifc.py) behind its wall, with the tag anchors of samples/demo_layout.json."""
    d = scene()
    d.update(
        name="built-in simulated rig: the demo IFC model behind its wall",
        layout_path="demo_layout.json",
        ifc={"path": "demo_wall.ifc"},
        overlay={"name": "", "primitives": []},
        observers=[{"name": "standing worker", "eye_mm": [1900.0, 1650.0, 1500.0]}],
    )
    del d["layout"], d["overlay_path"]
    return d


if __name__ == "__main__":
    atomic_write_json(ROOT / "samples" / "pipes_overlay.json", overlay())
    atomic_write_json(ROOT / "samples" / "pipes_scene.json", scene())
    atomic_write_json(ROOT / "samples" / "demo_scene.json", demo_scene())
    print("wrote samples/pipes_overlay.json, samples/pipes_scene.json and samples/demo_scene.json")
