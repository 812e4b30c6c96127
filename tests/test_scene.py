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
            "integers",
        ),
        (
            '{"mpar_scene": 1, "layout": {"tags": [{"id": 1, "size_mm": 100, "center_mm": [0, 0]}, {"id": 1, "size_mm": 100, "center_mm": [5, 0]}]}}',
            "used twice",
        ),
        ('{"mpar_scene": 1, "layout_path": "missing.json"}', "not found"),
        ('{"mpar_scene": 1, "layout": {"tags": []}, "observers": [{"eye_mm": [1, 2]}]}', "eye_mm"),
        ('{"mpar_scene": 1, "layout": {"tags": []}, "session": {"bogus": 1}}', "unknown session setting"),
        (
            '{"mpar_scene": 1, "layout": {"tags": []}, "overlay": {"primitives": [{"type": "circle"}]}}',
            "unknown type",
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
