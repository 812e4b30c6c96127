import json

import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.scene import load_scene, save_scene


def test_sample_scene_loads_and_round_trips(root, tmp_path):
    s = load_scene(root / "samples" / "pipes_scene.json")
    assert len(s.layout.tags) == 60 and s.projector_size == (1920, 1080) and s.camera_intrinsics is not None
    assert len(s.overlay.primitives) >= 5 and s.observers
    s.overlay_path = None
    out = save_scene(s, tmp_path / "scene.json")
    back = load_scene(out)
    assert back.to_dict() == s.to_dict()
    assert not list(tmp_path.glob(".*tmp*"))  # no temporary left behind


@pytest.mark.parametrize(
    "text, msg",
    [
        ("{", "not valid JSON"),
        ("[]", "JSON object"),
        ('{"mpar_scene": 2}', "not an MPAR scene"),
        ('{"mpar_scene": 1}', "missing 'layout'"),
        (
            '{"mpar_scene": 1, "layout": {"tags": [{"id": 1, "size_mm": 100, "center_mm": [0, 0]}]}, "projector": {"width": "x", "height": 1}}',
            "projector.width: expected an integer, got 'x'",
        ),
        (
            '{"mpar_scene": 1, "layout": {"tags": [{"id": 1, "size_mm": 100, "center_mm": [0, 0]}, {"id": 1, "size_mm": 100, "center_mm": [5, 0]}]}}',
            "used twice",
        ),
        ('{"mpar_scene": 1, "layout_path": "missing.json"}', "not found"),
        ('{"mpar_scene": 1, "layout": {"tags": []}, "observers": [{"eye_mm": [1, 2]}]}', "eye_mm"),
        (
            '{"mpar_scene": 1, "layout": {"tags": []}, "session": {"bogus": 1}}',
            "session: unknown session setting.s. 'bogus'",
        ),
        (
            '{"mpar_scene": 1, "layout": {"tags": []}, "overlay": {"primitives": [{"type": "circle"}]}}',
            r"overlay.primitives\[0\]: type must be one of polyline, polygon, text, raster, got 'circle'",
        ),
    ],
)
def test_malformed_scenes_name_the_problem(tmp_path, text, msg):
    p = tmp_path / "scene.json"
    p.write_text(text)
    with pytest.raises(ConfigError, match=msg) as e:
        load_scene(p)
    assert str(p) in str(e.value)


def test_missing_scene_file(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_scene(tmp_path / "none.json")
    with pytest.raises(ConfigError, match="folder"):
        load_scene(tmp_path)
    assert json  # keep the import honest


def test_camera_distortion_from_the_camera_or_the_calibrated_rig(root, tmp_path):
    from mpar_addon.rig import RigModel

    base = json.loads((root / "samples" / "pipes_scene.json").read_text())
    base.pop("layout_path", None)
    base["layout"] = {"tags": [{"id": 1, "size_mm": 100, "center_mm": [0, 0]}]}
    base.pop("overlay_path", None)
    dist = [-0.2, 0.05, 0.001, 0.0, 0.0]
    a = dict(base, camera={"gamma": 2.2, "distortion": dist})
    rig = RigModel.default().to_dict()
    rig["camera_distortion"] = dist  # as python -m mpar_addon.calibrate writes it
    b = dict(base, camera={"gamma": 2.2}, rig=rig)
    for k, d in enumerate((a, b)):
        p = tmp_path / f"s{k}.json"
        p.write_text(json.dumps(d))
        s = load_scene(p)
        assert s.camera_distortion is not None and list(s.camera_distortion) == dist
        back = load_scene(save_scene(s, tmp_path / f"back{k}.json"))
        assert list(back.camera_distortion) == dist
    p = tmp_path / "bad.json"
    p.write_text(json.dumps(dict(base, camera={"distortion": [1, 2]})))
    with pytest.raises(ConfigError, match="distortion"):
        load_scene(p)


def _full_scene():
    """A scene with every field set, as the Blender layer builds one (``Scene``, then ``to_dict``)."""
    import numpy as np

    from mpar_addon.overlay import Overlay, Polyline
    from mpar_addon.rig import RigModel
    from mpar_addon.scene import Observer, Scene
    from mpar_addon.session import SessionConfig
    from mpar_addon.tags import TagLayout
    from mpar_addon.wall import WallFrame

    rig = RigModel.default()
    return Scene(
        layout=TagLayout.grid(3, 2, 400.0, 120.0, (200.0, 300.0), 4),
        projector_size=(1280, 800),
        camera_intrinsics=rig.camera,
        camera_gamma=2.0,
        camera_distortion=np.array([-0.2, 0.05, 0.001, 0.0, 0.0]),
        rig=rig,
        wall=WallFrame(np.array([1.0, 2.0, 0.0]), np.array([0.0, 1.0, 0.0]), np.array([-1.0, 0.0, 0.0])),
        overlay=Overlay(
            [Polyline(np.array([[0.0, 0.0], [500.0, 120.0]]), (0, 200, 255), 6.0, False, layer="pipes")]
        ),
        ifc={"path": "/abs/demo_wall.ifc", "wall_global_id": "W-01 demo wall"},
        observers=[Observer("eye", np.array([1000.0, 1600.0, 2000.0]))],
        session=SessionConfig(detect_every=3, hold_s=0.25),
        sim={"noise_sigma": 2.0},
        name="blender wall",
    )


def test_scene_to_dict_round_trips_through_the_loader():
    from mpar_addon.scene import FORMAT_VERSION, scene_from_dict

    s = _full_scene()
    d = s.to_dict()
    assert d["mpar_scene"] == FORMAT_VERSION == 1
    back = scene_from_dict(d)
    assert back.to_dict() == d
    assert back.layout.to_dict() == s.layout.to_dict() and back.projector_size == s.projector_size
    assert back.camera_intrinsics == s.camera_intrinsics and back.rig.to_dict() == s.rig.to_dict()
    assert list(back.camera_distortion) == list(s.camera_distortion) and back.camera_gamma == 2.0
    assert back.wall.to_dict() == s.wall.to_dict() and back.ifc == s.ifc and back.sim == s.sim
    assert back.session.to_dict() == s.session.to_dict() and back.name == "blender wall"
    assert [(o.name, list(o.eye_mm)) for o in back.observers] == [("eye", [1000.0, 1600.0, 2000.0])]
    assert len(back.overlay.primitives) == 1 and back.overlay.primitives[0].layer == "pipes"
    # what is left out comes back as the defaults
    from mpar_addon.scene import Scene

    bare = scene_from_dict(Scene(layout=s.layout).to_dict())
    assert bare.rig is None and bare.wall is None and bare.ifc is None and bare.camera_intrinsics is None
    assert bare.to_dict() == Scene(layout=s.layout).to_dict()


# -- the strict schema: every case a hostile or careless file showed -------------------------------
BASE = {"mpar_scene": 1, "layout": {"tags": [{"id": 1, "size_mm": 100, "center_mm": [0, 0]}]}}
INTR = {"fx": 900.0, "fy": 900.0, "cx": 640.0, "cy": 360.0, "width": 1280, "height": 720}


def _scene(tmp_path, **extra):
    p = tmp_path / "scene.json"
    p.write_text(json.dumps({**BASE, **extra}))
    return p


@pytest.mark.parametrize(
    "extra, msg",
    [
        ({"sim": {"noise_sigmaa": 2.0}}, "sim: unknown key 'noise_sigmaa'"),
        ({"sim": {"noise_sigma": "2"}}, "sim.noise_sigma: expected a number, got '2'"),
        ({"sim": {"seed": 3}}, "sim: unknown key 'seed'"),
        ({"sim": {"noise_sigma": 1e9}}, "sim.noise_sigma must be 0..255, got 1000000000.0"),
        ({"sim": {"blur_px": -1}}, "sim.blur_px must be 0..50, got -1"),
        ({"sim": {"supersample": 2.5}}, "sim.supersample: expected an integer, got 2.5"),
        ({"session": {"marker_cell_px": -14}}, "session.marker_cell_px must be 1..256, got -14"),
        (
            {"session": {"adaptive_markers": "false"}},
            "session.adaptive_markers: expected true or false, got 'false'",
        ),
        ({"session": {"adaptive_markers": 0}}, "session.adaptive_markers: expected true or false, got 0"),
        ({"session": {"min_wall_tags": -3}}, "session.min_wall_tags must be 0..10000, got -3"),
        (
            {"session": {"max_active_markers": 1e9}},
            "session.max_active_markers: expected an integer, got 1000000000.0",
        ),
        ({"session": {"max_active_markers": -1}}, "session.max_active_markers must be 1..1000, got -1"),
        ({"session": {"hold_s": "0.5"}}, "session.hold_s: expected a number, got '0.5'"),
        (
            {"projector": {"width": 1920.7, "height": 1080}},
            "projector.width: expected an integer, got 1920.7",
        ),
        (
            {"projector": {"width": "1920", "height": 1080}},
            "projector.width: expected an integer, got '1920'",
        ),
        ({"projector": {"width": 1920, "height": 1080, "depth": 3}}, "projector: unknown key 'depth'"),
        ({"camera": {"intrinsics": {**INTR, "fx": 1e308}}}, r"camera.intrinsics.fx must be in \(0, 1e\+06\]"),
        ({"camera": {"intrinsics": {**INTR, "fx": 1e5}}}, "field of view below 1 degree"),
        (
            {"camera": {"intrinsics": {**INTR, "width": 1280.5}}},
            "camera.intrinsics.width: expected an integer",
        ),
        ({"camera": {"gamma": True}}, "camera.gamma: expected a number, got True"),
        (
            {"observers": [{"name": "a", "eye_mm": [1, 2, "3"]}]},
            r"observers\[0\].eye_mm\[2\]: expected a number",
        ),
        (
            {"layout": {"tags": [{"id": 1.5, "size_mm": 100, "center_mm": [0, 0]}]}},
            r"layout.tags\[0\].id: expected an integer",
        ),
        (
            {
                "overlay": {
                    "primitives": [{"type": "polyline", "points_mm": [[0, 0], [1, 1]], "closed": "no"}]
                }
            },
            r"overlay.primitives\[0\].closed: expected true or false",
        ),
        ({"ifc": {"path": "m.ifc", "procesess": 2}}, "ifc: unknown key 'procesess'"),
        ({"nmae": "typo"}, "unknown key 'nmae'"),
    ],
)
def test_the_schema_names_the_key_and_refuses(tmp_path, extra, msg):
    p = _scene(tmp_path, **extra)
    with pytest.raises(ConfigError, match=msg) as e:
        load_scene(p)
    assert str(e.value).startswith(str(p)) and "\n" not in str(e.value)


def test_nan_deep_nesting_and_huge_integers_are_one_clear_line(tmp_path):
    p = tmp_path / "scene.json"
    p.write_text('{"mpar_scene": 1, "layout": {"tags": []}, "sim": {"blur_px": NaN}}')
    with pytest.raises(ConfigError, match="NaN is not allowed"):
        load_scene(p)
    p.write_text('{"mpar_scene": 1, "x": ' + "[" * 100_000 + "]" * 100_000 + "}")
    with pytest.raises(ConfigError, match="nested deeper than 64 levels"):
        load_scene(p)
    p.write_text('{"mpar_scene": 1, "x": ' + "9" * 100_000 + "}")
    with pytest.raises(ConfigError, match="an integer has too many digits"):
        load_scene(p)
    p.write_text('{"mpar_scene": 1, "layout": {"tags": []}, "sim": {"blur_px": 1e400}}')
    with pytest.raises(ConfigError, match="number 1e400 is out of range"):
        load_scene(p)


def test_long_values_are_cut_in_messages(tmp_path):
    p = _scene(tmp_path, projector={"width": "9" * 5_000_000, "height": 1080})
    with pytest.raises(ConfigError, match="projector.width: expected an integer") as e:
        load_scene(p)
    assert len(str(e.value)) < 300
    p = _scene(tmp_path, name="n" * 1_000_000)
    with pytest.raises(ConfigError, match="name: at most 256 characters, got 1000000") as e:
        load_scene(p)
    assert len(str(e.value)) < 300


@pytest.mark.parametrize("device", ["/dev/urandom", "/dev/zero", "fifo"])
def test_overlay_and_scene_paths_must_be_regular_files(tmp_path, device):
    import os
    import time

    if device == "fifo":
        device = str(tmp_path / "pipe")
        os.mkfifo(device)
    t0 = time.monotonic()
    with pytest.raises(ConfigError, match="is not a regular file"):
        load_scene(_scene(tmp_path, overlay_path=device))
    with pytest.raises(ConfigError, match="is not a regular file"):
        load_scene(device)
    assert time.monotonic() - t0 < 2.0  # never hangs or reads a device


def test_a_file_over_the_size_limit_is_refused(tmp_path, monkeypatch):
    import mpar_addon.fileio as fileio

    monkeypatch.setattr(fileio, "MAX_DOCUMENT_BYTES", 1000)
    monkeypatch.setattr(fileio.read_limited, "__defaults__", ("file", 1000))
    p = _scene(tmp_path, name="x" * 200)
    p.write_text(p.read_text() + " " * 2000)
    with pytest.raises(ConfigError, match="too large"):
        load_scene(p)


def test_the_sim_block_keys_are_the_simulators_own(tmp_path):
    import inspect

    from mpar_addon.scene import sim_rule
    from mpar_addon.sim.rig import SimRig

    names = set(inspect.signature(SimRig.__init__).parameters) - {"self", "layout", "rig", "seed"}
    assert set(sim_rule().fields) == names
    ok = load_scene(_scene(tmp_path, sim={"noise_sigma": 1.5, "blur_px": 0.5, "supersample": 2}))
    assert ok.sim == {"noise_sigma": 1.5, "blur_px": 0.5, "supersample": 2}


def test_projector_calibration_round_trips_in_the_rig_block(tmp_path):
    import numpy as np

    from mpar_addon.projector_calibration import ProjectorCalibration
    from mpar_addon.rig import RigModel
    from mpar_addon.sim.rig import default_layout

    rig = RigModel.default()
    d = {"mpar_scene": 1, "layout": default_layout().to_dict(), "rig": rig.to_dict()}
    cal = ProjectorCalibration(rig.projector, rig.projector_from_camera3d, rig.camera, 0.2, {"fx": 0.4}, 12)
    d["rig"]["projector_calibration"] = cal.to_dict()
    (tmp_path / "s.json").write_text(json.dumps(d))
    s = load_scene(tmp_path / "s.json")
    assert s.projector_calibration is not None and s.projector_calibration.views == 12
    assert np.allclose(s.projector_calibration.projector_from_camera3d, rig.projector_from_camera3d)
    back = load_scene(save_scene(s, tmp_path / "t.json"))
    assert back.projector_calibration.to_dict() == s.projector_calibration.to_dict()
    d["rig"]["projector_calibration"]["views"] = -1
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ConfigError, match="rig.projector_calibration.views must be"):
        load_scene(tmp_path / "bad.json")
    d["rig"]["projector_calibration"]["views"] = 3
    d["rig"]["projector_calibration"]["projector_from_camera3d"][0][1] = 0.5  # not a rotation
    (tmp_path / "bad.json").write_text(json.dumps(d))
    with pytest.raises(ConfigError, match="rigid transform"):
        load_scene(tmp_path / "bad.json")
