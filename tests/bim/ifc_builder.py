"""Small IFC4 models built with ``ifcopenshell.api`` for the tests: walls (one extrusion each,
metres, the wall along +X from its placement, thickness along +Y, height along +Z) with door or
window openings, in one storey."""

from __future__ import annotations

import ifcopenshell
import ifcopenshell.api as api
import numpy as np


def new_model() -> tuple[ifcopenshell.file, object, object]:
    """``(file, body context, storey)``: a project in metres with site, building and storey."""
    f = ifcopenshell.file(schema="IFC4")
    project = api.run("root.create_entity", f, ifc_class="IfcProject", name="Test")
    api.run("unit.assign_unit", f)
    model = api.run("context.add_context", f, context_type="Model")
    body = api.run(
        "context.add_context",
        f,
        context_type="Model",
        context_identifier="Body",
        target_view="MODEL_VIEW",
        parent=model,
    )
    site = api.run("root.create_entity", f, ifc_class="IfcSite", name="Site")
    building = api.run("root.create_entity", f, ifc_class="IfcBuilding", name="Building")
    storey = api.run("root.create_entity", f, ifc_class="IfcBuildingStorey", name="Ground")
    api.run("aggregate.assign_object", f, relating_object=project, products=[site])
    api.run("aggregate.assign_object", f, relating_object=site, products=[building])
    api.run("aggregate.assign_object", f, relating_object=building, products=[storey])
    return f, body, storey


def _placed(f, body, product, length_m, height_m, thickness_m, at_m):
    rep = api.run(
        "geometry.add_wall_representation",
        f,
        context=body,
        length=length_m,
        height=height_m,
        thickness=thickness_m,
    )
    api.run("geometry.assign_representation", f, product=product, representation=rep)
    m = np.eye(4)
    m[:3, 3] = at_m
    api.run("geometry.edit_object_placement", f, product=product, matrix=m)
    return product


def add_wall(f, body, storey, name, length_m=4.0, height_m=3.0, thickness_m=0.2, at_m=(0.0, 0.0, 0.0)):
    wall = api.run("root.create_entity", f, ifc_class="IfcWall", name=name)
    _placed(f, body, wall, length_m, height_m, thickness_m, at_m)
    api.run("spatial.assign_container", f, relating_structure=storey, products=[wall])
    return wall


def add_opening(f, body, wall, x_m, z_m, width_m, height_m, thickness_m=0.2, filling: str | None = None):
    """A box opening through ``wall`` (of ``thickness_m``; the box 0.1 m deeper each side) at
    wall-local ``(x_m, z_m)``; with ``filling`` (``"IfcDoor"``, ``"IfcWindow"``) a filling
    element without geometry too."""
    origin = np.array(wall.ObjectPlacement.RelativePlacement.Location.Coordinates, float)
    opening = api.run("root.create_entity", f, ifc_class="IfcOpeningElement", name=f"{wall.Name} opening")
    _placed(f, body, opening, width_m, height_m, thickness_m + 0.2, origin + (x_m, -0.1, z_m))
    api.run("feature.add_feature", f, feature=opening, element=wall)
    if filling is not None:
        el = api.run("root.create_entity", f, ifc_class=filling, name=f"{wall.Name} {filling[3:].lower()}")
        api.run("feature.add_filling", f, opening=opening, element=el)
    return opening
