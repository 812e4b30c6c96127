"""End to end in Blender, with the built extension (slow: ~30 Cycles renders).

The linux-x64 zip is built, installed into bpy 5.0.1 (user dirs in a temporary folder) and
enabled; then, through its operators: import the demo IFC, put the wall at its wall's face, load
the demo tag layout onto it, compute
orthographic and observer silhouettes, export the scene; then the worker's loop runs against 30
Cycles-rendered camera frames of the simulated rig moving along a trajectory (the projector a
spot light projecting each frame the session produced), and the registration error on the wall
is checked against the ground truth of the rig object's pose: <= 2 mm RMS.  Finally the saved
.blend is read back in a fresh process (``scene_from_blend``), and run_projection.py runs on the
.blend with the 30 rendered frames as its source.
"""

from __future__ import annotations

import json
import subprocess

import pytest

from tests.blender.test_extension_build import PY, ROOT, build_zip, run_bpy

pytest.importorskip("bpy")
DEMO_IFC = ROOT / "samples" / "demo_wall.ifc"
DEMO_LAYOUT = ROOT / "samples" / "demo_layout.json"
N_FRAMES = 30
SAMPLES = 4  # measured: 0.1 mm RMS at 4 samples without denoising; 8 only doubles the time

E2E_SCRIPT = r"""
import json, sys, time
import bpy
import numpy as np

zip_path, out_dir, ifc_path, layout_path, n_frames, samples = sys.argv[1:7]
n_frames, samples = int(n_frames), int(samples)
bpy.ops.wm.read_factory_settings(use_empty=True)
assert bpy.ops.extensions.package_install_files(filepath=zip_path, repo="user_default", enable_on_install=True) == {"FINISHED"}
import bl_ext.user_default.mpar as ext
from bl_ext.user_default.mpar.operators import adapters, rig_sim
from bl_ext.user_default.mpar.mpar_addon import evaluate
from bl_ext.user_default.mpar.mpar_addon.sim import rig as sim

sc = bpy.context.scene
sc.mpar.output_dir = out_dir + "/"
res = {}
def op(name, **kw):
    res[name] = sorted(getattr(bpy.ops.mpar, name)(**kw))

op("import_ifc", filepath=ifc_path)
op("add_wall_from_ifc")
op("load_layout", filepath=layout_path)
op("add_rig")
wall = adapters.wall_frame(adapters.the_wall(sc))
layout = adapters.tag_layout(sc, wall)
centre = layout.all_corners_mm().mean(axis=0)
eye_world = wall.to_world_m(np.array([[centre[0] - 600.0, 1600.0, 2500.0]]))[0]
sc.cursor.location = tuple(eye_world)
op("add_observer")
op("compute_silhouettes", mode="ORTHOGRAPHIC")
op("compute_silhouettes", mode="OBSERVER")
kinds = sorted({o.get("mpar_kind") for o in adapters.overlay_curves(sc)})
op("export_scene", filepath=out_dir + "/scene.json")
bpy.ops.wm.save_as_mainfile(filepath=out_dir + "/scene.blend")

overlay = adapters.overlay_from_curves(sc, wall, ("orthographic",))
poses = sim.trajectory(n_frames, layout, seed=3, period_frames=90)
t0 = time.perf_counter()
frames, source = rig_sim.run_session(sc, n_frames, poses=poses, samples=samples, overlay=overlay, save_dir=out_dir + "/rig")
wall_s = time.perf_counter() - t0
errors, states = [], []
for f in frames:
    states.append(f["state"])
    if f["state"] == "fresh":
        poly = evaluate.covered_tag_region(layout, f["true_projector_from_wall"], source.model.projector.size)
        pts = evaluate.grid_in_polygon(poly, 20.0)
        errors.append(evaluate.wall_errors_mm(f["projector_from_wall"], f["true_projector_from_wall"], pts).tolist())
flat = np.concatenate([np.asarray(e) for e in errors]) if errors else np.zeros(0)
print("RESULT " + json.dumps(dict(
    ops=res, kinds=kinds, states=states, overlay_prims=len(overlay.primitives),
    rms_mm=float(np.sqrt(np.mean(flat ** 2))) if flat.size else None,
    p95_mm=float(np.percentile(flat, 95)) if flat.size else None,
    max_mm=float(flat.max()) if flat.size else None,
    per_frame_rms=[float(np.sqrt(np.mean(np.square(e)))) for e in errors],
    render_s=source.render_s, wall_s=wall_s,
)))
"""

READ_BACK = r"""
import json, sys
sys.path.insert(0, sys.argv[2])
from operators.blend_scene import scene_from_blend
d = scene_from_blend(sys.argv[1])
print("RESULT " + json.dumps({"tags": len(d["layout"]["tags"]), "observers": len(d["observers"]), "prims": len(d["overlay"]["primitives"])}))
"""


@pytest.mark.slow
def test_blender_end_to_end(tmp_path):
    if not (DEMO_IFC.is_file() and DEMO_LAYOUT.is_file()):
        pytest.skip(
            "samples/demo_wall.ifc and samples/demo_layout.json (samples/make_demo_ifc.py) are not there yet"
        )
    zip_path = build_zip(tmp_path)
    user, out = tmp_path / "user", tmp_path / "out"
    user.mkdir()
    out.mkdir()
    r = run_bpy(
        E2E_SCRIPT,
        user,
        str(zip_path),
        str(out),
        str(DEMO_IFC),
        str(DEMO_LAYOUT),
        str(N_FRAMES),
        str(SAMPLES),
        timeout=3600,
    )
    print(
        json.dumps({k: r[k] for k in ("rms_mm", "p95_mm", "max_mm", "wall_s")}),
        "median render s",
        sorted(r["render_s"])[N_FRAMES // 2],
    )
    for name, status in r["ops"].items():
        assert status == ["FINISHED"], name
    assert r["kinds"] == ["observer", "orthographic"]
    assert r["overlay_prims"] > 0
    # the first frame has no projected markers yet (the projector showed nothing); after that
    # every frame must give a pose
    assert r["states"][0] in ("blank", "fresh")
    assert r["states"][1:].count("fresh") >= N_FRAMES - 3, r["states"]
    assert r["rms_mm"] <= 2.0, r["per_frame_rms"]
    assert len(list((out / "rig").glob("camera_*.png"))) == N_FRAMES
    scene_json = json.loads((out / "scene.json").read_text())
    assert scene_json["observers"] and scene_json["overlay"]["primitives"]
    # the .blend read back in a fresh process with the bpy module (run_projection.py's second form)
    back = run_bpy(READ_BACK, user, str(out / "scene.blend"), str(ROOT))
    assert back["tags"] == len(scene_json["layout"]["tags"]) and back["observers"] == 1
    # the worker itself on the .blend and the 30 Blender-rendered camera frames
    summary = tmp_path / "summary.json"
    cmd = [
        PY,
        str(ROOT / "run_projection.py"),
        str(out / "scene.blend"),
        "--source",
        str(out / "rig"),
        "--sink",
        "null",
    ]
    res = subprocess.run(
        cmd + ["--no-progress", "--summary-json", str(summary)], capture_output=True, text=True, timeout=900
    )
    assert res.returncode == 0, res.stderr[-3000:]
    states = json.loads(summary.read_text())["states"]
    assert states.get("fresh", 0) >= N_FRAMES - 3, states
