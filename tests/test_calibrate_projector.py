"""python -m mpar_addon.calibrate projector: from a recording or a views file into the scene."""

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

from mpar_addon.calibrate import main
from mpar_addon.projector_markers import MarkerTiles
from mpar_addon.rig import Intrinsics, RigModel
from mpar_addon.scene import load_scene
from mpar_addon.selfcal import save_views
from mpar_addon.sim.rig import SimRig, default_layout, random_pose
from tests.selfcal_views import SIZE, views


def write_scene(path, camera: Intrinsics | None = None):
    rig = RigModel.default()
    cam = camera or rig.camera
    d = {
        "mpar_scene": 1,
        "layout": default_layout().to_dict(),
        "projector": {"width": SIZE[0], "height": SIZE[1]},
        "camera": {"intrinsics": cam.to_dict()},
    }
    path.write_text(json.dumps(d))
    return path


def test_views_file_calibrates_and_saves_into_the_scene(tmp_path, capsys):
    rig = RigModel.default()
    scene = write_scene(tmp_path / "scene.json")
    vf = save_views(views(rig, 16, seed=8), tmp_path / "views.json", rig.camera, SIZE)
    assert main(["projector", "--views", str(vf), "--scene", str(scene), "--save"]) == 0
    out = capsys.readouterr().out
    assert "projector calibrated from 16 views" in out and "saved into" in out
    cal = load_scene(scene).projector_calibration
    assert cal is not None and abs(cal.projector.fx / rig.projector.fx - 1) < 0.003
    assert abs(cal.projector.cy - rig.projector.cy) < 3.0


def test_too_little_motion_names_the_missing_motion(tmp_path, capsys):
    rig = RigModel.default()
    scene = write_scene(tmp_path / "scene.json")
    vf = save_views(
        views(rig, 12, seed=9, max_angle_deg=0.5, distance_mm=(1995, 2005)),
        tmp_path / "v.json",
        rig.camera,
        SIZE,
    )
    assert main(["projector", "--views", str(vf), "--scene", str(scene), "--save"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert "tilt the rig left/right" in err and "move closer to and further from the wall" in err
    assert load_scene(scene).projector_calibration is None  # nothing saved


def test_views_of_another_camera_are_refused(tmp_path, capsys):
    rig = RigModel.default()
    scene = write_scene(tmp_path / "scene.json", Intrinsics.from_hfov(640, 480, 70.0))
    vf = save_views(views(rig, 3), tmp_path / "v.json", rig.camera, SIZE)
    assert main(["projector", "--views", str(vf), "--scene", str(scene)]) == 2
    err = capsys.readouterr().err
    assert "views of a 1280x720 camera" in err and "the scene has 640x480" in err and err.count("\n") == 1


def test_bad_recording_is_one_line(tmp_path):
    scene = write_scene(tmp_path / "scene.json")
    for rec in (tmp_path / "nothing", tmp_path):  # missing; a folder without images
        r = subprocess.run(
            [
                sys.executable,
                "-m",
                "mpar_addon.calibrate",
                "projector",
                "--recording",
                str(rec),
                "--scene",
                str(scene),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert r.returncode == 2 and "Traceback" not in r.stderr and r.stderr.count("\n") == 1
        assert "recording" in r.stderr


@pytest.mark.slow
def test_recording_of_frames_with_fixed_markers(tmp_path, capsys):
    """Camera frames recorded while the projector showed the fixed markers, at varied poses."""
    layout = default_layout()
    sim = SimRig(layout, seed=2, supersample=2)
    template = MarkerTiles(SIZE).template.copy()  # what adaptive_markers: false shows
    rng = np.random.default_rng(12)
    rec = tmp_path / "rec"
    rec.mkdir()
    for k in range(12):
        pose = random_pose(rng, layout, sim.rig)
        cv2.imwrite(str(rec / f"frame_{k:03d}.png"), sim.render(pose, template))
    scene = write_scene(tmp_path / "scene.json")
    code = main(
        [
            "projector",
            "--recording",
            str(rec),
            "--scene",
            str(scene),
            "--save",
            "--views-out",
            str(tmp_path / "v.json"),
        ]
    )
    out, err = capsys.readouterr()
    assert code == 0, err
    assert "12 frames" in out and (tmp_path / "v.json").exists()
    cal = load_scene(scene).projector_calibration
    assert abs(cal.projector.fx / sim.rig.projector.fx - 1) < 0.003
    assert np.linalg.norm(cal.projector_from_camera3d[:3, 3] - sim.rig.projector_from_camera3d[:3, 3]) < 1.0


@pytest.mark.parametrize("fps", ["0", "nan"])
def test_bad_fps(tmp_path, capsys, fps):
    scene = write_scene(tmp_path / "scene.json")
    assert main(["projector", "--recording", str(tmp_path), "--scene", str(scene), "--fps", fps]) == 2
    assert "--fps must be a positive number" in capsys.readouterr().err
