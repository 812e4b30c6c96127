"""Projection surfaces in Blender: add an IFC wall or slab as a surface, export it with its face."""

from __future__ import annotations

import json

import numpy as np
import pytest

bpy = pytest.importorskip("bpy")

from mpar_addon.scene import load_scene  # noqa: E402
from operators import conventions as cv  # noqa: E402
from tests.bim.test_surfaces import corner_model  # noqa: E402
from tests.blender.test_operators import expect_error, registered  # noqa: E402, F401 - registered: the module's autouse fixture


@pytest.fixture
def corner(tmp_path):
    for o in list(bpy.data.objects):
        bpy.data.objects.remove(o, do_unlink=True)
    sc = bpy.context.scene
    for k in list(sc.mpar.keys()):
        sc.mpar.property_unset(k)
    if cv.SURFACES in sc:
        del sc[cv.SURFACES]
    f, el = corner_model()
    path = tmp_path / "corner.ifc"
    f.write(str(path))
    sc.mpar.ifc_path = str(path)
    assert bpy.ops.mpar.add_wall_from_ifc(global_id=el["main"].GlobalId) == {"FINISHED"}
    sc.mpar.grid_cols, sc.mpar.grid_rows = 3, 2
    assert bpy.ops.mpar.add_tag_grid() == {"FINISHED"}
    return sc, el


def test_surfaces_are_added_and_exported_with_their_faces(corner, tmp_path):
    sc, el = corner
    assert bpy.ops.mpar.add_surface(global_id=el["side"].GlobalId, surface_name="side") == {"FINISHED"}
    assert bpy.ops.mpar.add_surface(global_id=el["slab"].GlobalId, surface_name="ceiling") == {"FINISHED"}
    assert [e["name"] for e in json.loads(sc[cv.SURFACES])] == ["side", "ceiling"]
    out = tmp_path / "scene.json"
    assert bpy.ops.mpar.export_scene(filepath=str(out)) == {"FINISHED"}
    scene = load_scene(out)
    by_name = {s.name: s for s in scene.surfaces}
    assert by_name["side"].ifc_global_id == el["side"].GlobalId
    assert np.allclose(by_name["side"].surface.normal_room, [-1, 0, 0], atol=1e-6)
    assert np.allclose(by_name["ceiling"].surface.normal_room, [0, -1, 0], atol=1e-6)
    assert bpy.ops.mpar.clear_surfaces() == {"FINISHED"} and cv.SURFACES not in sc


def test_an_element_without_usable_geometry_is_refused_in_one_line(corner):
    sc, el = corner
    expect_error(bpy.ops.mpar.add_surface, r"surface 'bare' .*has no body geometry; nothing drawn there$",
                 global_id=el["bare"].GlobalId, surface_name="bare")  # fmt: skip
    expect_error(bpy.ops.mpar.add_surface, r"an IfcPipeSegment is not a wall, slab or column",
                 global_id=el["pipe"].GlobalId)  # fmt: skip
    expect_error(
        bpy.ops.mpar.add_surface, r"^select an imported IFC wall, slab or column, or give its GlobalId$"
    )
    assert cv.SURFACES not in sc
    assert bpy.ops.mpar.add_surface(global_id=el["side"].GlobalId, surface_name="side") == {"FINISHED"}
    expect_error(
        bpy.ops.mpar.add_surface,
        r"is already a projection surface",
        global_id=el["side"].GlobalId,
        surface_name="x",
    )
