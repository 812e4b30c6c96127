"""Build the demo scene in Blender and render the pictures a user wants to see.

    .venv/bin/python -m operators.demo out/blender        # from the repository root, bpy module

Writes ``demo.blend``; ``preview_Observer_1.png`` / ``preview_Observer_2.png`` (the wall from two
eye positions, see-through, with the projector showing the outlines computed for that eye);
``rig/camera_0002.png`` (the rig camera's Cycles frame after two steps of the worker: printed
tags, projected markers and overlay); ``tags.pdf`` and the PNG tag pages.

The demo wall and IFC (samples/demo_layout.json, samples/demo_wall.ifc) are used when they are
there; otherwise a tag grid on a bare wall with a drawn overlay.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import bpy
import numpy as np

from . import _core as core
from . import adapters, rig_sim
from . import blender_tools as tools
from . import conventions as cv

ROOT = Path(__file__).resolve().parent.parent


def _drawn_overlay(scene, wall) -> None:
    """Without the demo IFC: a pipe run and a box drawn as orthographic overlay curves."""
    layout = adapters.tag_layout(scene, wall)
    lo, hi = layout.bounds_mm()
    mid = layout.center_mm
    pipe = np.array(
        [
            [lo[0] + 200, mid[1] + 60],
            [hi[0] - 200, mid[1] + 60],
            [hi[0] - 200, mid[1] - 60],
            [lo[0] + 200, mid[1] - 60],
        ]
    )
    box = np.array(
        [
            [mid[0] - 150, lo[1] + 150],
            [mid[0] + 150, lo[1] + 150],
            [mid[0] + 150, lo[1] + 450],
            [mid[0] - 150, lo[1] + 450],
        ]
    )
    coll = tools.ensure_collection(scene, cv.COLLECTION_OVERLAY)
    for name, pts in (("Pipe", pipe), ("Box", box)):
        world = [wall.to_world_m(np.hstack([pts, np.zeros((4, 1))]))]
        props = {
            cv.ROLE: cv.ROLE_OVERLAY,
            cv.OVERLAY_KIND: "orthographic",
            cv.OVERLAY_COLOR: "#00e0ff",
            cv.OVERLAY_WIDTH_MM: 8.0,
        }
        tools.make_polyline_curves(coll, f"Overlay {name}", world, props)


def build(out: Path) -> dict:
    from . import register

    bpy.ops.wm.read_factory_settings(use_empty=True)
    register()
    scene = bpy.context.scene
    p = scene.mpar
    p.output_dir = str(out) + "/"
    p.preview_percent = 100
    layout_file, ifc_file = ROOT / "samples" / "demo_layout.json", ROOT / "samples" / "demo_wall.ifc"
    have_ifc = ifc_file.is_file() and layout_file.is_file()
    if have_ifc:
        bpy.ops.mpar.import_ifc(filepath=str(ifc_file))
        bpy.ops.mpar.add_wall_from_ifc()
        bpy.ops.mpar.load_layout(filepath=str(layout_file))
        bpy.ops.mpar.compute_silhouettes(mode="ORTHOGRAPHIC")
    else:
        bpy.ops.mpar.add_wall()
        bpy.ops.mpar.add_tag_grid()
        _drawn_overlay(scene, adapters.wall_frame(adapters.the_wall(scene)))
    wall = adapters.wall_frame(adapters.the_wall(scene))
    bpy.ops.mpar.add_rig(
        distance_m=3.0
    )  # a 2.5 m wide picture: the pipes above and right of the tags are in it
    centre = adapters.tag_layout(scene, wall).center_mm
    observers = []
    for dx in (-1200.0, 1200.0):  # two people, left and right of the picture, 2.5 m from the wall
        scene.cursor.location = tuple(wall.to_world_m(np.array([[centre[0] + dx, 0.0, 2500.0]]))[0])
        bpy.ops.mpar.add_observer()
        observers.append(scene.mpar.observer)
    timings = {}
    for obs in observers:
        bpy.context.view_layer.objects.active = obs
        t0 = time.perf_counter()
        bpy.ops.mpar.preview_observer()
        timings[f"preview {obs.name}"] = time.perf_counter() - t0
    overlay = adapters.overlay_from_curves(scene, wall, ("orthographic",))
    t0 = time.perf_counter()
    # frame 0: nothing projected yet; 1: markers; 2: markers and the overlay at the measured pose
    frames, _ = rig_sim.run_session(scene, 3, samples=p.sim_samples, overlay=overlay, save_dir=out / "rig")
    timings["rig 3 frames"] = time.perf_counter() - t0
    bpy.ops.mpar.print_tag_sheet()
    bpy.ops.wm.save_as_mainfile(filepath=str(out / "demo.blend"))
    return {"ifc": have_ifc, "states": [f["state"] for f in frames], "timings_s": timings}


def main(argv: list[str]) -> int:
    out = Path(argv[0] if argv else "out/blender").resolve()
    out.mkdir(parents=True, exist_ok=True)
    try:
        info = build(out)
    except (core.MparError, RuntimeError) as e:
        print(f"demo: {str(e).strip().splitlines()[0]}", file=sys.stderr)
        return 2
    print(f"demo: wrote {out} ({info})")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
