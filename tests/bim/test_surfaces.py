"""Projection surfaces from IFC elements: the room-facing face of a wall, a slab, a column."""

from __future__ import annotations

import ifcopenshell.api as api
import numpy as np
import pytest

from mpar_addon.bim.model import ElementInfo, ElementMesh
from mpar_addon.bim.surfaces import resolve_scene_surfaces, surface_from_mesh, surfaces_from_ifc
from mpar_addon.errors import GeometryError
from mpar_addon.scene import SceneSurface, scene_from_dict
from mpar_addon.wall import WallFrame
from tests.bim.ifc_builder import _placed, add_wall, new_model

#: the main wall's face: world y = 0 plane facing -y (the room is at y < 0), x along +X
ROOM = WallFrame(np.zeros(3), [1.0, 0.0, 0.0], [0.0, -1.0, 0.0])
ROOM_POINT = np.array([2000.0, 1200.0, 1500.0])  # room mm: 1.5 m in front of the wall


def corner_model():
    """The main wall (along +X, its room face at y = 0 since it is 0.2 m thick towards +y), a
    side wall at x = 4 m turning into the room (-y), a ceiling slab at 3 m and a column."""
    f, body, storey = new_model()
    main = add_wall(f, body, storey, "main", length_m=4.0, height_m=3.0, thickness_m=0.2)
    side = add_wall(
        f, body, storey, "side", length_m=0.2, height_m=3.0, thickness_m=3.0, at_m=(4.0, -3.0, 0.0)
    )
    slab = api.run("root.create_entity", f, ifc_class="IfcSlab", name="ceiling")
    _placed(f, body, slab, 4.0, 0.2, 3.0, (0.0, -3.0, 3.0))
    column = api.run("root.create_entity", f, ifc_class="IfcColumn", name="column")
    _placed(f, body, column, 0.3, 3.0, 0.3, (1.85, -1.0, 0.0))
    bare = api.run("root.create_entity", f, ifc_class="IfcSlab", name="no geometry")
    pipe = api.run("root.create_entity", f, ifc_class="IfcPipeSegment", name="pipe")
    return f, {"main": main, "side": side, "slab": slab, "column": column, "bare": bare, "pipe": pipe}


def test_the_faces_turned_to_the_room():
    f, el = corner_model()
    wanted = [(k, el[k].GlobalId) for k in ("main", "side", "slab", "column")]
    surfaces, notes = surfaces_from_ifc(f, wanted, ROOM, ROOM_POINT)
    assert notes == []
    s = {x.name: x for x in surfaces}
    # the main wall's room face is the room frame's z = 0 plane, normal into the room
    assert np.allclose(s["main"].normal_room, [0, 0, 1], atol=1e-9)
    assert np.abs(s["main"].polygon_room_mm()[:, 2]).max() < 1e-6
    assert s["main"].ifc_global_id == el["main"].GlobalId
    # the side wall's face looking back along -x at x = 4000 mm (its inner face is at x = 4 m)
    assert np.allclose(s["side"].normal_room, [-1, 0, 0], atol=1e-9)
    assert np.allclose(s["side"].polygon_room_mm()[:, 0], 4000.0, atol=1e-6)
    # the ceiling's underside at 3 m, facing down; the column's face towards the room point
    assert np.allclose(s["slab"].normal_room, [0, -1, 0], atol=1e-9)
    assert np.allclose(s["slab"].polygon_room_mm()[:, 1], 3000.0, atol=1e-6)
    assert np.allclose(s["column"].normal_room, [0, 0, 1], atol=1e-9)
    assert np.allclose(s["column"].polygon_room_mm()[:, 2], 1000.0, atol=1e-6)  # its front face
    # content frames: y up on walls, x right seen from the room
    assert np.allclose(s["side"].room3d_from_surface3d[:3, 1], [0, 1, 0], atol=1e-9)
    assert np.allclose(s["side"].room3d_from_surface3d[:3, 0], [0, 0, 1], atol=1e-9)


def test_an_element_without_usable_geometry_is_one_line_and_no_surface():
    f, el = corner_model()
    wanted = [
        ("a", el["bare"].GlobalId),
        ("b", "0000000000000000000000"),
        ("c", el["pipe"].GlobalId),
        ("d", el["main"].GlobalId),
    ]
    surfaces, notes = surfaces_from_ifc(f, wanted, ROOM, ROOM_POINT)
    assert [s.name for s in surfaces] == ["d"]
    assert len(notes) == 3 and all("\n" not in n and "nothing drawn there" in n for n in notes)
    assert (
        "no body geometry" in notes[0]
        and "not in the file" in notes[1]
        and "not a wall, slab or column" in notes[2]
    )


def test_a_mesh_with_no_face_to_the_room_is_refused():
    # one quad whose face looks away from the room (world +y: behind the main wall)
    v = np.array([[0.0, 0.5, 0.0], [0.0, 0.5, 1.0], [1.0, 0.5, 1.0], [1.0, 0.5, 0.0]])
    m = ElementMesh(ElementInfo("g1", "IfcWall"), v, np.array([[0, 1, 2], [0, 2, 3]]))
    assert np.allclose(np.cross(v[1] - v[0], v[2] - v[0]), [0, 1, 0])  # normal +y world
    with pytest.raises(GeometryError, match="element g1 has no face turned to the room"):
        surface_from_mesh("x", m, ROOM.wall_from_world, ROOM_POINT)
    flipped = ElementMesh(m.info, v, np.array([[0, 2, 1], [0, 3, 2]]))
    s = surface_from_mesh("x", flipped, ROOM.wall_from_world, ROOM_POINT)
    assert np.allclose(s.normal_room, [0, 0, 1]) and abs(s.origin_room_mm[2] + 500.0) < 1e-9


def test_scene_surfaces_naming_ifc_elements_are_resolved(tmp_path):
    f, el = corner_model()
    path = tmp_path / "corner.ifc"
    f.write(str(path))
    scene = scene_from_dict(
        {
            "mpar_scene": 1,
            "layout": {"tags": [{"id": 0, "size_mm": 120, "center_mm": [2000, 1200]}]},
            "wall": ROOM.to_dict(),
            "ifc": {"path": str(path)},
            "surfaces": [
                {"name": "side", "ifc_global_id": el["side"].GlobalId},
                {"name": "bare", "ifc_global_id": el["bare"].GlobalId},
            ],
        }
    )
    assert [s.surface for s in scene.surfaces] == [None, None]
    notes = resolve_scene_surfaces(scene)
    assert [s.name for s in scene.surfaces] == ["side"] and isinstance(scene.surfaces[0], SceneSurface)
    assert len(notes) == 1 and "'bare'" in notes[0] and "nothing drawn there" in notes[0]
    assert np.allclose(scene.surfaces[0].surface.normal_room, [-1, 0, 0], atol=1e-9)
