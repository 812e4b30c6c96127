"""The Blender layer inside bpy (from the repository, not the built zip): scene building, the
checks that refuse bad input without changing the scene, tag sheets at true scale, the scene
export, and Blender's camera against the pinhole model (:mod:`mpar_addon.sim.blender_optics`)."""

from __future__ import annotations

import json
import math
import re
import zipfile
from pathlib import Path

import cv2
import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

import operators  # noqa: E402
from mpar_addon import rig as rigm  # noqa: E402
from mpar_addon import tag_sheet  # noqa: E402
from mpar_addon.sim import blender_optics as optics  # noqa: E402
from mpar_addon.sim import rig as sim  # noqa: E402
from operators import adapters, blend_scene  # noqa: E402
from operators import blender_tools as tools  # noqa: E402
from operators import conventions as cv  # noqa: E402

ROOT_SHARED = Path(__file__).resolve().parents[3] / "shared"


@pytest.fixture(scope="module", autouse=True)
def registered():
    bpy.ops.wm.read_factory_settings(use_empty=True)
    operators.register()
    yield
    operators.unregister()


@pytest.fixture
def scene():
    """A clean scene with the MPAR pointer (factory settings, extension kept registered)."""
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o, do_unlink=True)
    for c in list(bpy.data.collections):
        bpy.data.collections.remove(c)
    sc = bpy.context.scene
    for k in list(sc.mpar.keys()):
        sc.mpar.property_unset(k)
    sc.cursor.location = (0.0, 0.0, 0.0)
    return sc


def snapshot(sc) -> dict:
    return {
        o.name: (o.get(cv.ROLE), tuple(round(v, 6) for v in o.matrix_world.translation)) for o in sc.objects
    }


#: An exception's class name in a report means a traceback or an unhandled error leaked into it.
EXCEPTION_NAME = re.compile(r"\b[A-Z][A-Za-z]*(Error|Exception|Warning)\b|Traceback")


def expect_error(op, match: str, **kw) -> str:
    """``op(**kw)`` ends in exactly one ERROR report, one line matching ``match``, with no
    traceback and no exception class name in it; returns the message."""
    with pytest.raises(RuntimeError) as info:
        op(**kw)
    text = str(info.value).strip()
    assert len(text.splitlines()) == 1, text
    assert text.startswith("Error: "), text
    message = text[len("Error: ") :]
    assert not EXCEPTION_NAME.search(message), text
    assert re.search(match, message), text
    return message


def wall_with_grid(sc, cols=3, rows=2):
    assert bpy.ops.mpar.add_wall() == {"FINISHED"}
    sc.mpar.grid_cols, sc.mpar.grid_rows = cols, rows
    assert bpy.ops.mpar.add_tag_grid() == {"FINISHED"}


def test_polls_say_why(scene):
    assert not bpy.ops.mpar.add_tag.poll()
    assert not bpy.ops.mpar.export_scene.poll()
    assert bpy.ops.mpar.add_wall.poll()
    bpy.ops.mpar.add_wall()
    assert not bpy.ops.mpar.add_wall.poll()  # one wall per scene
    assert bpy.ops.mpar.add_tag_grid.poll()


def test_wall_and_grid_give_the_layout(scene):
    scene.cursor.location = (1.0, 2.0, 0.0)
    wall_with_grid(scene)
    wall = adapters.wall_frame(adapters.the_wall(scene))
    assert np.allclose(wall.origin_m, [1.0, 2.0, 0.0])
    assert np.allclose(wall.normal, [0.0, -1.0, 0.0], atol=1e-6)
    assert np.allclose(wall.y_axis, [0.0, 0.0, 1.0], atol=1e-6)
    layout = adapters.tag_layout(scene, wall)
    want = sim.TagLayout.grid(3, 2, 400.0, 120.0, (300.0, 300.0))
    got = {t.id: t for t in layout.tags}
    assert sorted(got) == [t.id for t in want.tags]
    for t in want.tags:
        assert np.allclose(got[t.id].corners_mm(), t.corners_mm(), atol=1e-3)
    tag_obj = next(o for o in scene.objects if o.get(cv.TAG_ID) == 4)
    img = tag_obj.active_material.node_tree.nodes["Image Texture"].image
    assert tuple(img.size) == (10, 10) and img.packed_file is not None  # the real tag, in the .blend


def test_duplicate_tag_id_is_refused_and_changes_nothing(scene):
    wall_with_grid(scene)
    before = snapshot(scene)
    scene.mpar.tag_id = 2
    expect_error(bpy.ops.mpar.add_tag, "tag id 2 is used twice")
    scene.mpar.tag_id = 0
    expect_error(bpy.ops.mpar.add_tag_grid, "tag id 0 is used twice")
    assert snapshot(scene) == before
    # a duplicate made by hand (copy of a tag object) is caught when the layout is read
    dup = next(o for o in scene.objects if o.get(cv.TAG_ID) == 1).copy()
    scene.collection.objects.link(dup)
    expect_error(bpy.ops.mpar.export_scene, "tag id 1 is used twice", filepath="/tmp/never.json")


def test_tags_on_tags_or_off_the_wall_are_refused(scene, tmp_path):
    wall_with_grid(scene)  # ids 0..5 at 300..1100 x 300..700 mm
    before = snapshot(scene)
    scene.mpar.tag_id = 6  # a second grid with fresh ids, on the same places
    expect_error(
        bpy.ops.mpar.add_tag_grid,
        r"^tags 0 and 6 overlap \(a tag needs a one-cell white margin\) \(and 5 more pairs\)$",
    )
    scene.cursor.location = (0.35, 0.0, 0.35)  # 50 mm from tag 0: on its quiet zone
    expect_error(bpy.ops.mpar.add_tag, r"^tags 0 and 6 overlap")
    scene.cursor.location = (50.0, 0.0, 1.0)  # 50 m along the wall, beyond its 4.4 m
    expect_error(
        bpy.ops.mpar.add_tag, r"^tag 6 at \(50000, 1000\) mm is 45660 mm off the wall \(.*tolerance 5 mm\)$"
    )
    assert snapshot(scene) == before
    scene.cursor.location = (2.0, 0.0, 1.5)
    assert bpy.ops.mpar.add_tag() == {"FINISHED"}
    # moved off the wall or onto another tag by hand: the export refuses, naming the tag
    tag = next(o for o in scene.objects if o.get(cv.TAG_ID) == 6)
    tag.location.x = 30.0  # 30 m along the wall
    bpy.context.view_layer.update()
    expect_error(bpy.ops.mpar.export_scene, r"^tag 6 at .* off the wall", filepath=str(tmp_path / "s.json"))
    tag.location = (
        2.0,
        1.5,
        0.3,
    )  # wall-local metres (the tags are the wall's children): 300 mm into the room
    bpy.context.view_layer.update()
    expect_error(
        bpy.ops.mpar.export_scene, r"^tag 6 .* 300 mm off the wall plane", filepath=str(tmp_path / "s.json")
    )
    tag.location = (0.32, 0.3, cv.TAG_LIFT_M)  # 20 mm beside tag 0
    bpy.context.view_layer.update()
    expect_error(bpy.ops.mpar.export_scene, r"^tags 0 and 6 overlap", filepath=str(tmp_path / "s.json"))
    assert not (tmp_path / "s.json").exists()


def test_reserved_tag_ids_are_refused(scene):
    bpy.ops.mpar.add_wall()
    scene.mpar.tag_id = 540
    before = snapshot(scene)
    expect_error(bpy.ops.mpar.add_tag, "reserved for projected markers")
    assert snapshot(scene) == before


def test_wall_without_tags(scene, tmp_path):
    bpy.ops.mpar.add_wall()
    assert not bpy.ops.mpar.export_scene.poll()
    with pytest.raises(operators._core.ConfigError, match="no tags"):
        blend_scene.scene_dict(scene)


def test_observer_on_the_wrong_side_is_refused(scene):
    wall_with_grid(scene)
    scene.cursor.location = (1.0, 2.0, 0.0)  # the room is at -Y: this is behind the wall
    before = snapshot(scene)
    expect_error(bpy.ops.mpar.add_observer, "wrong side of the wall")
    assert snapshot(scene) == before
    scene.cursor.location = (1.0, -2.5, 0.0)
    assert bpy.ops.mpar.add_observer() == {"FINISHED"}
    obs = tools.objects_with_role(scene, cv.ROLE_OBSERVER)[0]
    assert obs.location.z == pytest.approx(cv.EYE_HEIGHT_M)
    obs.location.y = 0.5  # moved through the wall by hand: every reader refuses it
    bpy.context.view_layer.update()
    with pytest.raises(operators._core.ConfigError, match="wrong side"):
        blend_scene.scene_dict(scene)


def test_export_scene_round_trip(scene, tmp_path):
    wall_with_grid(scene)
    bpy.ops.mpar.add_rig()
    scene.cursor.location = (1.0, -2.0, 0.0)
    bpy.ops.mpar.add_observer()
    path = tmp_path / "scene.json"
    assert bpy.ops.mpar.export_scene(filepath=str(path)) == {"FINISHED"}
    data = json.loads(path.read_text())
    assert data["mpar_scene"] == 1
    assert len(data["layout"]["tags"]) == 6
    from mpar_addon.scene import load_scene

    loaded = load_scene(path)  # the worker's reader accepts it
    assert len(loaded.layout.tags) == 6 and loaded.wall is not None and loaded.rig is not None
    assert data["observers"][0]["eye_mm"] == pytest.approx([1000.0, 1600.0, 2000.0], abs=1e-3)
    assert data["projector"] == {"width": 1920, "height": 1080}
    assert "sim" not in data  # SimRig options only; the pose is the worker's to measure
    assert blend_scene.scene_dict(scene) == blend_scene.scene_of(scene).to_dict() == loaded.to_dict()
    pose = adapters.rig_pose(adapters.the_rig(scene), adapters.wall_frame(adapters.the_wall(scene)))
    assert pose[2, 3] == pytest.approx(2000.0, abs=1e-3)  # 2 m in front, facing the wall
    assert pose[2, 2] == pytest.approx(-1.0)


def test_print_tag_sheet_true_scale(scene, tmp_path):
    wall_with_grid(scene, 2, 1)
    scene.mpar.sheet_dpi = 300
    assert bpy.ops.mpar.print_tag_sheet(directory=str(tmp_path)) == {"FINISHED"}
    pages = sorted(tmp_path.glob("tags_page_*.png"))
    assert len(pages) == 2 and (tmp_path / "tags.pdf").read_bytes().startswith(b"%PDF")
    data = pages[0].read_bytes()
    assert tag_sheet.png_dpi(data) == pytest.approx(300.0, abs=0.01)
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (round(297 / 25.4 * 300), round(210 / 25.4 * 300))  # A4 portrait
    # the black square of tag 0: its outer border is black, so the ink's bounding box is the tag
    ink = np.argwhere(img[: img.shape[0] // 2] < 60)
    (y0, x0), (y1, x1) = ink.min(axis=0), ink.max(axis=0)
    px_per_mm = 300 / 25.4
    assert (x1 - x0 + 1) / px_per_mm == pytest.approx(120.0, abs=0.15)
    assert (y1 - y0 + 1) / px_per_mm == pytest.approx(120.0, abs=0.15)

    # the scale bar at the bottom is 100 mm long
    def longest_run(row):
        d = np.diff(np.concatenate([[0], (row < 60).astype(int), [0]]))
        return int(((np.where(d == -1)[0]) - np.where(d == 1)[0]).max(initial=0))

    bar = max(longest_run(r) for r in img[-int(20 * px_per_mm) :])
    assert bar / px_per_mm == pytest.approx(100.0, abs=0.3)


# -- optics: Blender's camera / light against the pinhole model ----------------------------------


def test_blender_camera_matches_intrinsics(scene):
    from bpy_extras.object_utils import world_to_camera_view

    intr = rigm.Intrinsics.from_hfov(1280, 720, 75.0, shift_x=0.03, shift_y=0.2)
    bc = optics.blender_camera(intr)
    data = bpy.data.cameras.new("t")
    data.sensor_fit, data.sensor_width, data.lens = "HORIZONTAL", bc.sensor_width_mm, bc.lens_mm
    data.shift_x, data.shift_y = bc.shift_x, bc.shift_y
    cam = bpy.data.objects.new("t", data)
    scene.collection.objects.link(cam)
    scene.render.resolution_x, scene.render.resolution_y, scene.render.resolution_percentage = 1280, 720, 100
    cam.matrix_world = tools.to_blender_matrix(np.diag([1.0, 1.0, 1.0, 1.0]))  # looks down -Z
    bpy.context.view_layer.update()
    from mathutils import Vector

    rng = np.random.default_rng(0)
    for _ in range(20):
        p_cv = np.array([rng.uniform(-1, 1), rng.uniform(-0.6, 0.6), rng.uniform(1, 5)])  # OpenCV frame
        p_bl = optics.CV_FROM_BLENDER @ p_cv
        ndc = world_to_camera_view(scene, cam, Vector(p_bl))
        u_bl, v_bl = ndc.x * 1280 - 0.5, (1.0 - ndc.y) * 720 - 0.5
        uv = intr.K @ p_cv
        assert (u_bl, v_bl) == pytest.approx((uv[0] / uv[2], uv[1] / uv[2]), abs=1e-3)  # float32 matrices


def test_rig_pose_round_trip(scene):
    wall_with_grid(scene)
    wall = adapters.wall_frame(adapters.the_wall(scene))
    pose = sim.trajectory(3, sim.default_layout(), seed=2)[1]
    obj = tools.make_rig(scene, rigm.RigModel.default(), optics.local_from_device(pose, wall))
    bpy.context.view_layer.update()
    assert np.allclose(adapters.rig_pose(obj, wall), pose, atol=1e-6)
    # a rig turned away from the wall is refused
    obj.rotation_euler.x += math.pi
    bpy.context.view_layer.update()
    with pytest.raises(operators._core.ConfigError, match="does not face the wall"):
        adapters.rig_pose(obj, wall)


def test_missing_blend(tmp_path):
    with pytest.raises(operators._core.ConfigError, match=r"\.blend file not found"):
        blend_scene.scene_from_blend(tmp_path / "nope.blend")


def test_ifc_that_fails_to_load_changes_nothing(scene, tmp_path):
    wall_with_grid(scene)
    before = snapshot(scene)
    expect_error(bpy.ops.mpar.import_ifc, "IFC file not found", filepath=str(tmp_path / "missing.ifc"))
    bad = tmp_path / "bad.ifc"
    bad.write_text("this is not STEP\n")
    expect_error(bpy.ops.mpar.import_ifc, r"(?i)ifc", filepath=str(bad))
    assert snapshot(scene) == before
    assert not bpy.ops.mpar.compute_silhouettes.poll()  # still no elements


# -- the bad-input table: every case one ERROR report line, no traceback, the scene unchanged -----


def _duplex(sc, shared):
    sc.mpar.ifc_path = str(shared / "Duplex_A_20110907.ifc")


def _grid(sc, _shared):
    wall_with_grid(sc, 2, 1)


def _grid_rig(sc, _shared):
    wall_with_grid(sc, 2, 1)
    bpy.ops.mpar.add_rig()


BAD_INPUT = {
    # name: (set-up, operator, keyword arguments (``{tmp}``: a scratch folder, ``{ifc}``: the shared IFC), message)
    "import a missing file": (
        None,
        "import_ifc",
        {"filepath": "{tmp}/missing.ifc"},
        r"^IFC file not found: .*missing\.ifc$",
    ),
    "import a folder": (
        None,
        "import_ifc",
        {"filepath": "{tmp}"},
        r"is a folder; choose the IFC file inside it$",
    ),
    "import an empty file": (
        None,
        "import_ifc",
        {"filepath": "{tmp}/empty.ifc"},
        r"empty\.ifc: file is empty$",
    ),
    "import a text file": (
        None,
        "import_ifc",
        {"filepath": "{tmp}/text.ifc"},
        r"text\.ifc: not a readable IFC file",
    ),
    "import an .ifczip that is not a zip": (
        None,
        "import_ifc",
        {"filepath": "{tmp}/text.ifczip"},
        r"text\.ifczip: not a readable \.ifczip \(not a zip archive\)$",
    ),
    "import an .ifczip without an .ifc": (
        None,
        "import_ifc",
        {"filepath": "{tmp}/readme.ifczip"},
        r"readme\.ifczip: the archive holds no \.ifc file$",
    ),
    "import an architecture model": (
        None,
        "import_ifc",
        {"filepath": "{ifc}/Duplex_A_20110907.ifc"},
        r"^Duplex_A_20110907\.ifc has no elements of the classes imported \(IfcFlowSegment, .*no building services",
    ),
    "wall from a model with several walls": (
        _duplex,
        "add_wall_from_ifc",
        {},
        r"Duplex_A_20110907\.ifc has 57 IfcWall elements: select the wall's object .* or choose the wall by name$",
    ),
    "wall from an unknown GlobalId": (
        _duplex,
        "add_wall_from_ifc",
        {"global_id": "nope"},
        r"wall 'nope' not found",
    ),
    "layout from a missing file": (
        None,
        "load_layout",
        {"filepath": "{tmp}/missing.json"},
        r"not found: .*missing\.json$",
    ),
    "layout from a folder": (None, "load_layout", {"filepath": "{tmp}"}, r"is a folder"),
    "layout that is not JSON": (None, "load_layout", {"filepath": "{tmp}/text.ifc"}, r"is not valid JSON"),
    "tag sheet into a file": (
        _grid,
        "print_tag_sheet",
        {"directory": "{tmp}/text.ifc"},
        r"text\.ifc is a file, not a folder",
    ),
    "tag sheet beside an unsaved .blend": (
        _grid,
        "print_tag_sheet",
        {"directory": "//sheets/"},
        r"^save the \.blend first, or give an absolute path for the tag sheet folder$",
    ),
    "scene export to a folder": (
        _grid,
        "export_scene",
        {"filepath": "{tmp}"},
        r"is a folder; give a file name for the scene file$",
    ),
    "scene export under a file": (
        _grid,
        "export_scene",
        {"filepath": "{tmp}/text.ifc/s.json"},
        r"text\.ifc is a file, not a folder",
    ),
    "rig frames into a file": (
        _grid_rig,
        "simulate_rig",
        {"directory": "{tmp}/text.ifc"},
        r"is a file, not a folder",
    ),
    "rig frames beside an unsaved .blend": (
        _grid_rig,
        "simulate_rig",
        {"directory": "//rig/"},
        r"^save the \.blend first, or give an absolute path for the camera frame folder$",
    ),
}


@pytest.mark.parametrize("case", list(BAD_INPUT))
def test_bad_input_is_one_report_line(scene, tmp_path, request, case, recwarn):
    setup, op, kw, match = BAD_INPUT[case]
    shared = None
    if "{ifc}" in str(kw) or setup is _duplex:
        shared = request.getfixturevalue("shared_ifc")
    (tmp_path / "empty.ifc").write_bytes(b"")
    (tmp_path / "text.ifc").write_text("this is not STEP\n")
    (tmp_path / "text.ifczip").write_text("this is not a zip\n")
    with zipfile.ZipFile(tmp_path / "readme.ifczip", "w") as zf:
        zf.writestr("readme.txt", "no model in here")
    if setup is not None:
        setup(scene, shared)
    kw = {k: v.format(tmp=tmp_path, ifc=shared) for k, v in kw.items()}
    before = snapshot(scene)
    expect_error(getattr(bpy.ops.mpar, op), match, **kw)
    assert snapshot(scene) == before
    # Blender (4.5+) warns of a "//" path given to a path property that does not declare it
    # supports one: every path property of the extension declares it
    assert not [w for w in recwarn if "blend relative" in str(w.message)], [str(w.message) for w in recwarn]


class _RaisesBug(bpy.types.Operator):
    """Not MPAR: an operator whose execute has a bug, to show the check sees a traceback."""

    bl_idname = "mpar_test.raises_bug"
    bl_label = "Raises"

    def execute(self, context):
        return {}["missing"]


def test_the_check_sees_a_traceback(scene):
    """A traceback whose quoted source line holds the expected words still fails the check."""
    bpy.utils.register_class(_RaisesBug)
    try:
        with pytest.raises(AssertionError, match="Traceback"):
            expect_error(bpy.ops.mpar_test.raises_bug, "missing")
    finally:
        bpy.utils.unregister_class(_RaisesBug)


def test_a_bug_is_one_line_too(scene):
    """An unexpected exception inside an MPAR operator: one line naming the operator (the
    traceback goes to the console), CANCELLED."""

    class Bug(operators.ops.MparOperatorMixin, bpy.types.Operator):
        bl_idname = "mpar_test.bug"
        bl_label = "Bug"

        def run(self, context):
            return {}["missing"]

    bpy.utils.register_class(Bug)
    try:
        with pytest.raises(RuntimeError) as info:
            bpy.ops.mpar_test.bug()
        text = str(info.value).strip()
        assert text.splitlines() == [text] and "Traceback" not in text
        assert "Error: Bug failed unexpectedly (KeyError: 'missing'); see the system console" in text
    finally:
        bpy.utils.unregister_class(Bug)


def test_import_ifc_keeps_metadata(scene):
    pytest.importorskip("mpar_addon.bim.model")
    ifc = ROOT_SHARED / "ifc" / "1269--Project_IfcDuctFitting.ifc"
    if not ifc.is_file():
        pytest.skip(f"{ifc} is not there")
    assert bpy.ops.mpar.import_ifc(filepath=str(ifc)) == {"FINISHED"}
    objs = tools.objects_with_role(scene, cv.ROLE_IFC)
    assert objs and all(o.type == "MESH" and len(o.data.polygons) > 0 for o in objs)
    assert all(len(o[cv.IFC_GLOBAL_ID]) == 22 and o[cv.IFC_CLASS].startswith("Ifc") for o in objs)
    assert all(o.users_collection[0].name == cv.COLLECTION_IFC for o in objs)
    # importing again replaces the elements instead of doubling them
    assert bpy.ops.mpar.import_ifc(filepath=str(ifc)) == {"FINISHED"}
    assert len(tools.objects_with_role(scene, cv.ROLE_IFC)) == len(objs)


def test_worker_reads_a_blend(scene, tmp_path):
    """``python run_projection.py scene.blend``: the worker reads wall, tags, rig and overlay from
    a .blend this test builds (the bpy module form), and a missing .blend is one line, exit 2."""
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    if not (root / "run_projection.py").is_file():
        pytest.skip("run_projection.py is not there")
    wall_with_grid(scene, 10, 6)
    bpy.ops.mpar.add_rig()
    scene.cursor.location = (1.5, -2.5, 0.0)
    bpy.ops.mpar.add_observer()
    blend = tmp_path / "scene.blend"
    bpy.ops.wm.save_as_mainfile(filepath=str(blend), copy=True)
    cmd = [
        sys.executable,
        str(root / "run_projection.py"),
        str(blend),
        "--frames",
        "12",
        "--sink",
        "null",
        "--no-progress",
    ]
    res = subprocess.run(cmd, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert res.returncode == 0, res.stderr[-3000:]
    m = re.search(r"RMS ([0-9.]+) mm", res.stdout)
    assert m and float(m.group(1)) <= 2.0, res.stdout
    res = subprocess.run(
        cmd[:2] + [str(tmp_path / "missing.blend"), "--sink", "null"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert (
        res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1 and ".blend" in res.stderr.lower()
    ), res.stderr


# -- choosing what to import, and which wall ------------------------------------------------------


def test_import_chooses_classes_and_systems(scene, shared_ifc):
    duplex = str(shared_ifc / "Duplex_A_20110907.ifc")
    assert bpy.ops.mpar.list_ifc(filepath=duplex) == {"FINISHED"}
    listed = {c.name: (c.count, c.use) for c in scene.mpar.ifc_classes}
    assert listed["IfcWallStandardCase"] == (56, False) and listed["IfcDoor"] == (14, False)
    assert not any(use for _, use in listed.values())  # no building services in it: nothing ticked
    expect_error(bpy.ops.mpar.import_ifc, r"^no IFC class is ticked to import", filepath=duplex)
    scene.mpar.ifc_classes["IfcDoor"].use = True
    assert bpy.ops.mpar.import_ifc(filepath=duplex) == {"FINISHED"}
    objs = tools.objects_with_role(scene, cv.ROLE_IFC)
    assert len(objs) == 14 and {o[cv.IFC_CLASS] for o in objs} == {"IfcDoor"}
    assert scene.mpar.ifc_classes["IfcDoor"].use  # the choice survives the import
    # the operator's own list wins over the panel's (for scripts); an unknown class is one line
    assert bpy.ops.mpar.import_ifc(filepath=duplex, classes="IfcWall, IfcSlab") == {"FINISHED"}
    assert {o[cv.IFC_CLASS] for o in tools.objects_with_role(scene, cv.ROLE_IFC)} == {
        "IfcWall",
        "IfcWallStandardCase",
        "IfcSlab",
    }
    expect_error(
        bpy.ops.mpar.import_ifc,
        r"^class 'IfcNope' does not exist in schema IFC2X3",
        filepath=duplex,
        classes="IfcNope",
    )
    # systems: the HVAC model's flue system, 3 elements, 2 of them in the default classes
    hvac = str(shared_ifc / "PCERT_Building-Hvac.ifc")
    assert bpy.ops.mpar.import_ifc(filepath=hvac) == {"FINISHED"}  # a new file: the default classes ticked
    assert len(tools.objects_with_role(scene, cv.ROLE_IFC)) == 5
    ticked = {c.name for c in scene.mpar.ifc_classes if c.use}
    assert ticked == {"IfcAirTerminal", "IfcBuildingElementProxy", "IfcDuctSegment"}
    (flue,) = scene.mpar.ifc_systems
    assert (flue.label, flue.count, flue.use) == ("house - chimney flue", 3, False)
    flue.use = True
    assert bpy.ops.mpar.import_ifc(filepath=hvac) == {"FINISHED"}
    objs = tools.objects_with_role(scene, cv.ROLE_IFC)
    assert objs and all(o[cv.IFC_SYSTEM] == "house - chimney flue" for o in objs)
    assert len(objs) < 5


def test_wall_from_ifc_uses_the_selected_wall_or_one_by_name(scene, shared_ifc):
    duplex = str(shared_ifc / "Duplex_A_20110907.ifc")
    import ifcopenshell

    f = ifcopenshell.open(duplex)
    assert bpy.ops.mpar.import_ifc(filepath=duplex, classes="IfcWall") == {"FINISHED"}
    walls = tools.objects_with_role(scene, cv.ROLE_IFC)
    target = max(walls, key=lambda o: o.dimensions.x * o.dimensions.z + o.dimensions.y * o.dimensions.z)
    bpy.context.view_layer.objects.active = target
    assert bpy.ops.mpar.add_wall_from_ifc() == {"FINISHED"}
    wall = adapters.the_wall(scene)
    assert wall["ifc_global_id"] == target[cv.IFC_GLOBAL_ID]
    # by name from the file's list, with nothing selected
    tools.remove_objects([wall])
    bpy.context.view_layer.objects.active = None
    from operators import ifc_bridge

    items = ifc_bridge.wall_items(duplex)
    assert items[0][0] == "NONE" and len(items) == 58
    named = next(w for w in f.by_type("IfcWall") if w.GlobalId != target[cv.IFC_GLOBAL_ID] and w.Name)
    label = next(i[1] for i in items if i[0] == named.GlobalId)
    assert label.startswith(named.Name)
    assert bpy.ops.mpar.add_wall_from_ifc(wall=named.GlobalId) == {"FINISHED"}
    assert adapters.the_wall(scene)["ifc_global_id"] == named.GlobalId
    # an active IFC element that is not a wall is refused, naming it
    tools.remove_objects([adapters.the_wall(scene)])
    assert bpy.ops.mpar.import_ifc(filepath=duplex, classes="IfcDoor") == {"FINISHED"}
    door = tools.objects_with_role(scene, cv.ROLE_IFC)[0]
    bpy.context.view_layer.objects.active = door
    expect_error(
        bpy.ops.mpar.add_wall_from_ifc,
        rf"^the active object '{re.escape(door.name)}' is an IfcDoor, not an IfcWall$",
    )


# -- derived content knows what it came from -----------------------------------------------------

SAMPLES = Path(__file__).resolve().parents[2] / "samples"


def demo_scene(sc):
    assert bpy.ops.mpar.import_ifc(filepath=str(SAMPLES / "demo_wall.ifc")) == {"FINISHED"}
    assert bpy.ops.mpar.add_wall_from_ifc() == {"FINISHED"}
    assert bpy.ops.mpar.load_layout(filepath=str(SAMPLES / "demo_layout.json")) == {"FINISHED"}


def test_stale_silhouettes_are_not_exported(scene, tmp_path, shared_ifc):
    from operators import ifc_bridge

    demo_scene(scene)
    assert bpy.ops.mpar.compute_silhouettes(mode="ORTHOGRAPHIC") == {"FINISHED"}
    curves = adapters.overlay_curves(scene)
    assert curves and ifc_bridge.stale_silhouettes(scene) == []
    out = tmp_path / "s.json"
    assert bpy.ops.mpar.export_scene(filepath=str(out)) == {"FINISHED"}
    # an element moved 5 mm: stale, and the export says why
    pipe = tools.objects_with_role(scene, cv.ROLE_IFC)[0]
    pipe.location.x += 0.005
    bpy.context.view_layer.update()
    assert [r for _, r in ifc_bridge.stale_silhouettes(scene)][0] == [
        "the IFC elements changed (another import, or an element edited or moved)"
    ]
    expect_error(
        bpy.ops.mpar.export_scene,
        rf"^{len(curves)} silhouette curve\(s\) are stale \(the IFC elements changed .*\): compute the silhouettes again, or delete them$",
        filepath=str(tmp_path / "never.json"),
    )
    pipe.location.x -= 0.005  # back: up to date again
    bpy.context.view_layer.update()
    assert ifc_bridge.stale_silhouettes(scene) == []
    # another model imported: the old model's silhouettes are refused
    assert bpy.ops.mpar.import_ifc(filepath=str(shared_ifc / "PCERT_Building-Hvac.ifc")) == {"FINISHED"}
    expect_error(
        bpy.ops.mpar.export_scene,
        r"are stale \(the IFC elements changed",
        filepath=str(tmp_path / "never.json"),
    )
    assert bpy.ops.mpar.import_ifc(filepath=str(SAMPLES / "demo_wall.ifc")) == {"FINISHED"}
    assert ifc_bridge.stale_silhouettes(scene) == []  # the same model again: the same digest
    # the wall moved, or the depth limit changed
    wall = adapters.the_wall(scene)
    wall.location.z += 0.01
    bpy.context.view_layer.update()
    expect_error(
        bpy.ops.mpar.export_scene,
        r"are stale \(the wall moved or changed size\)",
        filepath=str(tmp_path / "never.json"),
    )
    wall.location.z -= 0.01
    scene.mpar.max_depth_mm = 500.0
    bpy.context.view_layer.update()
    expect_error(
        bpy.ops.mpar.export_scene,
        r"are stale \(the depth limit changed\)",
        filepath=str(tmp_path / "never.json"),
    )
    assert bpy.ops.mpar.compute_silhouettes(mode="ORTHOGRAPHIC") == {"FINISHED"}  # rebuilt: exported
    assert bpy.ops.mpar.export_scene(filepath=str(out)) == {"FINISHED"}
    assert not (tmp_path / "never.json").exists()


def test_observer_silhouettes_know_their_eye(scene):
    from operators import ifc_bridge

    demo_scene(scene)
    wall = adapters.wall_frame(adapters.the_wall(scene))
    scene.cursor.location = tuple(wall.to_world_m(np.array([[2000.0, 0.0, 2500.0]]))[0])
    assert bpy.ops.mpar.add_observer() == {"FINISHED"}
    obs = scene.mpar.observer
    assert bpy.ops.mpar.compute_silhouettes(mode="OBSERVER") == {"FINISHED"}
    assert ifc_bridge.stale_silhouettes(scene) == []
    obs.location.x += 0.2
    bpy.context.view_layer.update()
    stale = ifc_bridge.stale_silhouettes(scene)
    assert stale and all(r == ["the observer moved"] for _, r in stale)
    assert ifc_bridge.stale_silhouettes(scene, ("orthographic",)) == []  # only that observer's curves
    name = obs.name
    bpy.data.objects.remove(obs, do_unlink=True)
    assert all(r == [f"its observer {name!r} is gone"] for _, r in ifc_bridge.stale_silhouettes(scene))


# -- Bonsai: its open project in memory, its objects, no duplicates -------------------------------
#
# Bonsai itself is a Blender extension outside the package registries; tests/blender/bonsai_standin
# is a minimal package behaving as its documented ``bonsai.tool.Ifc`` interface does.


@pytest.fixture
def bonsai(scene):
    import sys

    standin = str(Path(__file__).resolve().parent / "bonsai_standin")
    sys.path.insert(0, standin)
    import bonsai as bonsai_mod

    bonsai_mod.register()
    try:
        yield bonsai_mod
    finally:
        bonsai_mod.unregister()
        sys.path.remove(standin)
        for name in [m for m in sys.modules if m == "bonsai" or m.startswith("bonsai.")]:
            del sys.modules[name]


def _meshes(sc) -> int:
    return sum(1 for o in sc.objects if o.type == "MESH")


def test_bonsai_project_is_used_in_memory_with_its_objects(scene, bonsai, shared_ifc, tmp_path):
    from operators import ifc_bridge

    hvac = shared_ifc / "PCERT_Building-Hvac.ifc"
    bonsai.load_project(str(hvac))
    f = bonsai.tool.Ifc.get()
    # an edit not saved yet: one air terminal removed from Bonsai's model (and its object)
    gone = f.by_type("IfcAirTerminal")[0]
    gone_id = gone.GlobalId
    bpy.data.objects.remove(bonsai.tool.Ifc.get_object(gone), do_unlink=True)
    bonsai.tool.Ifc.run("root.remove_product", product=gone)
    meshes = _meshes(scene)
    assert ifc_bridge.bonsai_ifc_path() == str(hvac)
    assert bpy.ops.mpar.import_ifc() == {"FINISHED"}
    objs = tools.objects_with_role(scene, cv.ROLE_IFC)
    assert len(objs) == 4 and gone_id not in {o[cv.IFC_GLOBAL_ID] for o in objs}  # the disk has 5
    assert _meshes(scene) == meshes  # no second mesh: Bonsai's own objects carry MPAR's properties
    for o in objs:
        assert o[cv.IFC_FROM_BONSAI] and bonsai.tool.Ifc.get_entity(o).GlobalId == o[cv.IFC_GLOBAL_ID]
    assert scene.mpar.ifc_path == str(hvac)  # so Wall from IFC and the lists know the model
    assert bpy.ops.mpar.import_ifc() == {"FINISHED"}  # again: still no duplicates, nothing deleted
    assert len(tools.objects_with_role(scene, cv.ROLE_IFC)) == 4 and _meshes(scene) == meshes
    # an explicit other file is read from the disk; Bonsai's objects lose MPAR's properties only
    duct = shared_ifc / "1269--Project_IfcDuctFitting.ifc"
    assert bpy.ops.mpar.import_ifc(filepath=str(duct)) == {"FINISHED"}
    objs = tools.objects_with_role(scene, cv.ROLE_IFC)
    assert len(objs) == 3 and not any(o.get(cv.IFC_FROM_BONSAI) for o in objs)
    assert _meshes(scene) == meshes + 3 and scene.mpar.ifc_path == str(duct)
    # the explicit path of Bonsai's own file is its model in memory, not the disk copy
    assert bpy.ops.mpar.import_ifc(filepath=str(hvac)) == {"FINISHED"}
    assert len(tools.objects_with_role(scene, cv.ROLE_IFC)) == 4 and _meshes(scene) == meshes
    # the silhouettes read Bonsai's objects where they are (object coordinates and matrix)
    assert len(ifc_bridge.element_meshes(scene)) == 4


def test_bonsai_wall_from_the_model_in_memory(scene, bonsai):
    import ifcopenshell.util.placement as up

    bonsai.load_project(str(SAMPLES / "demo_wall.ifc"))
    f = bonsai.tool.Ifc.get()
    (wall,) = f.by_type("IfcWall")
    m = np.asarray(up.get_local_placement(wall.ObjectPlacement), float)
    m[:3, 3] += (0.0, 0.0, 0.5)  # raised 0.5 m in Bonsai, not saved
    bonsai.tool.Ifc.run("geometry.edit_object_placement", product=wall, matrix=m, is_si=True)
    assert bpy.ops.mpar.add_wall_from_ifc.poll()  # Bonsai's project counts as imported
    assert bpy.ops.mpar.add_wall_from_ifc() == {"FINISHED"}
    obj = adapters.the_wall(scene)
    assert obj["ifc_global_id"] == wall.GlobalId
    assert obj.matrix_world.translation.z == pytest.approx(m[2, 3], abs=1e-6)


def test_import_ifczip(scene, tmp_path, shared_ifc):
    import zipfile

    z = tmp_path / "ducts.ifczip"
    with zipfile.ZipFile(z, "w", zipfile.ZIP_DEFLATED) as zf:
        zf.write(shared_ifc / "1269--Project_IfcDuctFitting.ifc", "ducts.ifc")
    assert bpy.ops.mpar.import_ifc(filepath=str(z)) == {"FINISHED"}
    assert len(tools.objects_with_role(scene, cv.ROLE_IFC)) == 3


def test_record_pipe_into_the_file_or_bonsai(scene, tmp_path, request):
    import shutil

    import ifcopenshell

    model = tmp_path / "demo.ifc"
    shutil.copy(SAMPLES / "demo_wall.ifc", model)
    before = model.read_bytes()
    assert bpy.ops.mpar.import_ifc(filepath=str(model)) == {"FINISHED"}
    n = len(tools.objects_with_role(scene, cv.ROLE_IFC))
    kw = dict(start_m=(0.5, 0.3, 1.0), end_m=(2.5, 0.3, 1.0), diameter_mm=40.0, confidence=0.8)
    expect_error(
        bpy.ops.mpar.record_pipe, r"^detection start_m and end_m coincide", start_m=(1, 1, 1), end_m=(1, 1, 1)
    )
    assert model.read_bytes() == before
    assert bpy.ops.mpar.record_pipe(**kw) == {"FINISHED"}
    objs = tools.objects_with_role(scene, cv.ROLE_IFC)
    assert len(objs) == n + 1
    new = next(
        o for o in objs if o[cv.IFC_CLASS] in ("IfcPipeSegment", "IfcFlowSegment") and "Detected" in o.name
    )
    new_gid = new[cv.IFC_GLOBAL_ID]
    on_disk = ifcopenshell.open(str(model)).by_guid(new_gid)  # written to the file
    assert on_disk.is_a() == new[cv.IFC_CLASS]
    lo, hi = np.min([o for o in new.bound_box], axis=0), np.max([o for o in new.bound_box], axis=0)
    assert hi[0] - lo[0] == pytest.approx(2.0 + 0.0, abs=0.05)  # 2 m along x

    # with Bonsai's project open: into its model in memory, the disk copy untouched, linked
    bonsai = request.getfixturevalue("bonsai")
    bonsai.load_project(str(model))
    saved = model.read_bytes()
    assert bpy.ops.mpar.import_ifc() == {"FINISHED"}
    assert bpy.ops.mpar.record_pipe(**{**kw, "start_m": (0.5, 0.3, 2.0), "end_m": (2.5, 0.3, 2.0)}) == {
        "FINISHED"
    }
    assert model.read_bytes() == saved
    f = bonsai.tool.Ifc.get()
    gids = {o[cv.IFC_GLOBAL_ID] for o in tools.objects_with_role(scene, cv.ROLE_IFC)}
    recorded = [e for e in f.by_type("IfcFlowSegment") if e.GlobalId in gids and e.Name == "Detected pipe"]
    assert len(recorded) == 2  # the first one (from the file) and the new one (in memory only)
    in_memory_only = [e for e in recorded if e.GlobalId != new_gid]
    (entity,) = in_memory_only
    obj = bonsai.tool.Ifc.get_object(entity)
    assert obj is not None and bonsai.tool.Ifc.get_entity(obj) == entity and obj[cv.IFC_FROM_BONSAI]


def test_record_pipe_into_bonsai_is_seen_by_bonsais_undo_and_save(scene, bonsai, tmp_path):
    """Blender's undo and redo (driven here as Blender drives them after an operator run from the
    UI: an undo step pushed after it) take the recorded entity out of Bonsai's model and put it
    back, through Bonsai's undo_post / redo_post handlers; Bonsai's save writes it."""
    import shutil

    import ifcopenshell
    from bonsai.bim.ifc import IfcStore

    model = tmp_path / "demo.ifc"
    shutil.copy(SAMPLES / "demo_wall.ifc", model)
    bonsai.load_project(str(model))
    assert bpy.ops.mpar.import_ifc() == {"FINISHED"}
    f = bonsai.tool.Ifc.get()
    entities = len(list(f))
    bpy.ops.ed.undo_push(message="before")
    kw = dict(start_m=(0.5, 0.3, 2.0), end_m=(2.5, 0.3, 2.0), diameter_mm=40.0, confidence=0.8)
    assert bpy.ops.mpar.record_pipe(**kw) == {"FINISHED"}
    bpy.ops.ed.undo_push(message="Record Detected Pipe")
    (obj,) = [o for o in tools.objects_with_role(bpy.context.scene, cv.ROLE_IFC) if "Detected" in o.name]
    gid, name = obj[cv.IFC_GLOBAL_ID], obj.name
    entity = f.by_guid(gid)
    assert bonsai.tool.Ifc.get_object(entity) == obj and len(list(f)) > entities
    # one step of Bonsai's history, MPAR's operator's, keyed in the scene
    step = IfcStore.history[-1]
    assert (
        step["key"].endswith("MPAR_OT_record_pipe")
        and bpy.context.scene.BIMProperties.last_transaction == step["key"]
    )

    assert bpy.ops.ed.undo() == {"FINISHED"}
    with pytest.raises(RuntimeError):
        f.by_guid(gid)  # Bonsai's undo took the entity (and what came with it) out
    assert len(list(f)) == entities and name not in bpy.data.objects
    assert IfcStore.future and not IfcStore.history
    assert bpy.ops.ed.redo() == {"FINISHED"}
    entity = f.by_guid(gid)  # and its redo put it back, linked to the object Blender restored
    obj = bpy.data.objects[name]
    assert bonsai.tool.Ifc.get_object(entity) == obj and bonsai.tool.Ifc.get_entity(obj) == entity
    assert entity.Name == "Detected pipe"
    bonsai.save_project()
    assert ifcopenshell.open(str(model)).by_guid(gid).Name == "Detected pipe"
    # undone again, Bonsai's save no longer writes it
    assert bpy.ops.ed.undo() == {"FINISHED"}
    bonsai.save_project()
    with pytest.raises(RuntimeError):
        ifcopenshell.open(str(model)).by_guid(gid)


# -- long work shows progress; Simulate Rig renders what the worker registers ---------------------


def test_long_operations_report_progress(scene, tmp_path, shared_ifc):
    from operators.ops import Progress

    assert bpy.ops.mpar.import_ifc(filepath=str(shared_ifc / "1269--Project_IfcDuctFitting.ifc")) == {
        "FINISHED"
    }
    assert Progress.last and Progress.last[-1] == 1000 and Progress.last == sorted(Progress.last)
    wall_with_grid(scene, 3, 2)
    scene.mpar.sheet_dpi = 72
    assert bpy.ops.mpar.print_tag_sheet(directory=str(tmp_path)) == {"FINISHED"}
    pages = len(list(tmp_path.glob("tags_page_*.png")))
    assert len(Progress.last) == 6 + pages + 1  # each tag drawn, each page and the PDF written
    assert Progress.last[-1] == 1000 and Progress.last == sorted(Progress.last)
    for op in ("simulate_rig", "preview_observer", "add_tag_grid", "import_ifc"):
        assert "UNDO" in getattr(bpy.types, f"MPAR_OT_{op}").bl_options, op


@pytest.mark.slow
def test_simulate_rig_renders_frames_the_worker_registers(scene, tmp_path, capfd):
    import subprocess
    import sys

    root = Path(__file__).resolve().parents[2]
    wall_with_grid(scene, 10, 6)
    assert bpy.ops.mpar.add_rig() == {"FINISHED"}
    scene.mpar.sim_frames, scene.mpar.sim_samples = 4, 4
    out = tmp_path / "rig"
    capfd.readouterr()
    assert bpy.ops.mpar.simulate_rig(directory=str(out)) == {"FINISHED"}
    report = capfd.readouterr().out
    with capfd.disabled():
        print(report.strip().splitlines()[-1])  # the measured figures, for the record
    cams = sorted((out / "camera").glob("*.png"))
    projs = sorted((out / "projector").glob("*.png"))
    assert [p.name for p in cams] == [f"camera_{i:04d}.png" for i in range(4)]
    assert [p.name for p in projs] == [f"projector_{i:04d}.png" for i in range(4)]
    # frame 0 is lit by a dark projector; from frame 1 on the session's markers are on the wall
    assert cv2.imread(str(projs[0])).max() == 0 and cv2.imread(str(projs[1])).max() > 0
    m = re.search(r"(\d) fresh, ([0-9.]+) mm RMS against the rig's true pose", report)
    assert m and int(m.group(1)) >= 2 and float(m.group(2)) <= 2.0, report
    # the worker itself on the camera frames
    assert bpy.ops.mpar.export_scene(filepath=str(tmp_path / "scene.json")) == {"FINISHED"}
    summary = tmp_path / "summary.json"
    cmd = [
        sys.executable,
        str(root / "run_projection.py"),
        str(tmp_path / "scene.json"),
        "--source",
        str(out / "camera"),
    ]
    res = subprocess.run(
        cmd + ["--sink", "null", "--no-progress", "--summary-json", str(summary)],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=tmp_path,
    )
    assert res.returncode == 0, res.stderr[-3000:]
    states = json.loads(summary.read_text())["states"]
    assert states.get("fresh", 0) >= 2, (states, res.stdout[-2000:])


# -- the projector in the viewport ------------------------------------------------------------


def test_viewport_lines_of_the_rig(scene):
    from operators import viewport

    assert viewport.world_lines(scene) == {"frustum": [], "picture": [], "overlay": []}  # no rig
    wall_with_grid(scene, 10, 6)
    bpy.ops.mpar.add_rig(distance_m=2.5)
    lines = viewport.world_lines(scene)
    wall = adapters.wall_frame(adapters.the_wall(scene))
    rig_obj = adapters.the_rig(scene)
    apex = np.array(rig_obj.matrix_world.translation)
    assert len(lines["frustum"]) == 4 and len(lines["picture"]) == 1 and lines["overlay"] == []
    for seg, _ in lines["frustum"]:
        np.testing.assert_allclose(seg[0], apex, atol=1e-6)  # from the projector...
        assert abs(wall.to_wall_mm(seg[1:])[0, 2]) < 1e-6  # ...to the wall
    ring = wall.to_wall_mm(lines["picture"][0][0])
    # the picture is centred on the tags (Add Rig aims it there)
    centre = adapters.tag_layout(scene, wall).center_mm
    np.testing.assert_allclose(ring[:4, :2].mean(axis=0), centre, atol=30.0)
    # an orthographic overlay curve crossing the picture is drawn clipped to it
    coll = tools.ensure_collection(scene, cv.COLLECTION_OVERLAY)
    line = wall.to_world_m(np.array([[-3000.0, centre[1], 0.0], [9000.0, centre[1], 0.0]]))
    tools.make_polyline_curves(
        coll, "hand-drawn", [line], {cv.ROLE: cv.ROLE_OVERLAY, cv.OVERLAY_KIND: "orthographic"}, closed=False
    )
    bpy.context.view_layer.update()
    ((strip, rgba),) = viewport.world_lines(scene)["overlay"]
    xs = wall.to_wall_mm(strip)[:, 0]
    assert xs.min() == pytest.approx(ring[:4, 0].min(), abs=1.0) and xs.max() == pytest.approx(
        ring[:4, 0].max(), abs=1.0
    )
    # a rig turned away: nothing to draw, no error
    rig_obj.rotation_euler.x += math.pi
    bpy.context.view_layer.update()
    assert viewport.world_lines(scene) == {"frustum": [], "picture": [], "overlay": []}


def test_viewport_handlers_are_removed(scene):
    from operators import viewport

    assert viewport._handle is not None and viewport._mark_dirty in bpy.app.handlers.depsgraph_update_post
    operators.unregister()
    assert viewport._handle is None and viewport._mark_dirty not in bpy.app.handlers.depsgraph_update_post
    operators.register()
    assert viewport._handle is not None


def test_observer_eye_height(scene):
    wall_with_grid(scene)
    scene.cursor.location = (1.0, -2.0, 0.0)
    assert bpy.ops.mpar.add_observer(eye_height_m=1.1) == {"FINISHED"}
    assert scene.mpar.observer.location.z == pytest.approx(1.1)


def test_viewport_snapshot(scene, tmp_path):
    """The draw handler's lines as a picture (no GPU in background mode): the rig's frustum and
    picture in their colours over the wall and tags."""
    from operators import viewport

    demo_scene(scene)
    bpy.ops.mpar.compute_silhouettes(mode="ORTHOGRAPHIC")
    bpy.ops.mpar.add_rig(distance_m=3.0)
    wall = adapters.wall_frame(adapters.the_wall(scene))
    eye = wall.to_world_m(np.array([[-1500.0, 2500.0, 4500.0]]))[0]
    img = viewport.snapshot(scene, eye)
    cv2.imwrite(str(tmp_path / "viewport.png"), img)

    def has(rgba):
        bgr = np.array([int(255 * c) for c in rgba[2::-1]])
        return np.count_nonzero(np.all(np.abs(img.astype(int) - bgr) <= 2, axis=2))

    assert has(viewport.FRUSTUM_RGBA) > 500 and has(viewport.PICTURE_RGBA) > 500
    cyan = np.array([255, 224, 0])  # the orthographic silhouettes' #00e0ff, as BGR
    assert np.count_nonzero(np.all(np.abs(img.astype(int) - cyan) <= 2, axis=2)) > 200


def test_place_tag_by_ray(scene):
    from operators.ops import tag_at_ray

    wall_with_grid(scene, 2, 1)  # tags 0, 1 at (300, 300), (700, 300) mm; the wall at y = 0, room at -y
    assert not bpy.ops.mpar.place_tag.poll()  # a modal tool of the 3D View: not from a script
    scene.mpar.tag_id = 7
    tag = tag_at_ray(bpy.context, (2.0, -3.0, 1.5), (0.1034, 1.0, 0.0))  # a view ray towards the wall
    assert tag.id == 7 and tag.center_mm == pytest.approx((2310.0, 1500.0))  # 310.2 mm over, snapped
    assert tag_at_ray(bpy.context, (2.0, -3.0, 1.5), (0.0, -1.0, 0.0)) is None  # away from the wall
    with pytest.raises(operators._core.ConfigError, match="tags 0 and 7 overlap"):
        tag_at_ray(bpy.context, (0.3, -3.0, 0.32), (0.0, 1.0, 0.0))
    with pytest.raises(operators._core.ConfigError, match="mm off the wall"):
        tag_at_ray(bpy.context, (2.0, -3.0, 1.5), (3.0, 1.0, 0.0))  # 9 m along a 4.4 m wall


@pytest.mark.slow
def test_a_stopped_rig_simulation_restores_the_scene(scene, tmp_path):
    """What Esc does in Simulate Rig's modal run: the frame generator closed after one frame
    leaves one camera frame and the scene's render settings as they were."""
    from operators import rig_sim

    wall_with_grid(scene, 10, 6)
    bpy.ops.mpar.add_rig()
    engine, camera, res = (
        scene.render.engine,
        scene.camera,
        (scene.render.resolution_x, scene.render.resolution_y),
    )
    gen = rig_sim.iter_session(
        scene, 5, samples=1, save_dir=tmp_path / "camera", projector_dir=tmp_path / "projector"
    )
    first = next(gen)
    assert first["state"] in ("blank", "fresh")
    assert scene.render.engine == "CYCLES"  # rendering
    gen.close()
    assert (scene.render.engine, scene.camera) == (engine, camera)
    assert (scene.render.resolution_x, scene.render.resolution_y) == res
    assert len(list((tmp_path / "camera").glob("*.png"))) == 1
