"""The worker with a projector calibration in the scene: one for another camera is refused."""

import json
import subprocess
import sys

from mpar_addon.projector_calibration import ProjectorCalibration
from mpar_addon.rig import Intrinsics, RigModel


def test_a_calibration_for_another_camera_ends_the_run_with_one_line(root, tmp_path):
    scene = json.loads((root / "samples" / "pipes_scene.json").read_text())
    rig = RigModel.default()
    other = ProjectorCalibration(
        rig.projector, rig.projector_from_camera3d, Intrinsics.from_hfov(640, 480, 70.0)
    )
    scene.setdefault("rig", rig.to_dict())["projector_calibration"] = other.to_dict()
    for key in ("overlay_path", "layout_path", "ifc"):  # relative paths: resolve against the samples
        if isinstance(scene.get(key), str):
            scene[key] = str(root / "samples" / scene[key])
        elif isinstance(scene.get(key), dict) and "path" in scene[key]:
            scene[key]["path"] = str(root / "samples" / scene[key]["path"])
    path = tmp_path / "scene.json"
    path.write_text(json.dumps(scene))
    r = subprocess.run(
        [
            sys.executable,
            str(root / "run_projection.py"),
            str(path),
            "--frames",
            "2",
            "--sink",
            "null",
            "--no-progress",
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert r.returncode == 2, r.stderr
    assert "Traceback" not in r.stderr and r.stderr.strip().count("\n") == 0
    assert "the projector calibration was made with a 640x480 camera, this one is 1280x720" in r.stderr
