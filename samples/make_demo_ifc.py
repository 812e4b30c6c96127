"""Generate the demo BIM sample: ``samples/demo_wall.ifc`` and its tag anchors ``samples/demo_layout.json``.

A 4 m x 2.7 m x 150 mm partition wall along world +X (its room face is the plane y = 0, the room
is at y < 0) with building services at different depths behind it (depth = world y):

====================  ==============================  =========================  ===========
element               class / predefined type         system                     depth (mm)
====================  ==============================  =========================  ===========
P-CW-1, F-CW-1,       IfcPipeSegment / IfcPipeFitting Domestic cold water        213 .. 247
P-CW-2, T-CW-1        (bend, junction), DN25
P-HF-1                IfcPipeSegment DN20             Heating flow               247 .. 273
P-HR-1                IfcPipeSegment DN20             Heating return             287 .. 313
D-SA-1                IfcDuctSegment 400x200          Supply air                 300 .. 700
C-L1-1                IfcCableCarrierSegment          Power circuit L1            50 ..  70
                      CONDUITSEGMENT D20
O-L1-1                IfcOutlet POWEROUTLET           Power circuit L1             0 ..  45
S-1                   IfcSanitaryTerminal (basin)     Domestic cold water        in the room
====================  ==============================  =========================  ===========

The junction T-CW-1 has a stub through the face into the room (it feeds the basin), so it
pokes out of the wall: its nearest depth is negative.  The basin is entirely in front of the
wall and is left out of the silhouettes ("in front of the wall face").

The wall frame of :func:`mpar_addon.bim.wall_face.wall_face` for this wall: origin at world
(0, 0, 0) (bottom-left of the room face), x = world +X, y = world +Z, normal = world -Y, so
wall mm ``(x, y)`` = world ``(X, Z)`` in mm and depth = world Y in mm.  The tag anchors in
``demo_layout.json`` are in that frame: 120 mm tag36h11 tags on a 400 mm grid (ids 0..59),
placed between the pipe runs.

Deterministic: GlobalIds are derived from element names, the header time stamp is fixed, so
running the script twice gives byte-identical files.  ``build_demo(path, unit=...)`` also writes
the same model in metres or feet (used by the tests for the unit handling).

Run from the repository root:  ``.venv/bin/python samples/make_demo_ifc.py``
"""

from __future__ import annotations

import argparse
import math
import sys
import uuid
from pathlib import Path

import ifcopenshell
import ifcopenshell.guid

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from mpar_addon.fileio import atomic_write, atomic_write_json  # noqa: E402
from mpar_addon.tags import Tag, TagLayout  # noqa: E402

_NAMESPACE = uuid.UUID("6f1c1b9e-3f7a-4e39-9a8e-2d7f5f1a0c11")
TIME_STAMP = "2025-01-01T00:00:00"
MM_PER_UNIT = {"mm": 1.0, "m": 1000.0, "ft": 304.8}

WALL_LENGTH_MM = 4000.0
WALL_HEIGHT_MM = 2700.0
WALL_THICKNESS_MM = 150.0


def guid(name: str) -> str:
    """A stable IFC GlobalId from a name."""
    return ifcopenshell.guid.compress(uuid.uuid5(_NAMESPACE, name).hex)


class _Builder:
    """Small helpers over ``ifcopenshell.file`` writing lengths given in mm in the file's unit."""

    def __init__(self, unit: str):
        if unit not in MM_PER_UNIT:
            raise ValueError(f"unit must be one of {sorted(MM_PER_UNIT)}, got {unit!r}")
        self.f = ifcopenshell.file(schema="IFC4")
        self.k = 1.0 / MM_PER_UNIT[unit]  # file units per mm
        self.unit = unit

    def L(self, mm: float) -> float:  # noqa: N802 - a length in file units
        return float(mm) * self.k

    def pt(self, *mm: float):
        return self.f.create_entity("IfcCartesianPoint", Coordinates=tuple(self.L(v) for v in mm))

    def dir(self, *xyz: float):
        return self.f.create_entity("IfcDirection", DirectionRatios=tuple(float(v) for v in xyz))

    def a2p3(self, origin_mm=(0.0, 0.0, 0.0), z=(0.0, 0.0, 1.0), x=(1.0, 0.0, 0.0)):
        return self.f.create_entity(
            "IfcAxis2Placement3D", Location=self.pt(*origin_mm), Axis=self.dir(*z), RefDirection=self.dir(*x)
        )

    def a2p2(self, x_mm: float = 0.0, y_mm: float = 0.0):
        return self.f.create_entity("IfcAxis2Placement2D", Location=self.pt(x_mm, y_mm))


def _units(b: _Builder):
    f = b.f
    if b.unit == "ft":
        si = f.create_entity("IfcSIUnit", UnitType="LENGTHUNIT", Name="METRE")
        factor = f.create_entity(
            "IfcMeasureWithUnit", ValueComponent=f.create_entity("IfcLengthMeasure", 0.3048), UnitComponent=si
        )
        dims = f.create_entity("IfcDimensionalExponents", 1, 0, 0, 0, 0, 0, 0)
        length = f.create_entity(
            "IfcConversionBasedUnit",
            Dimensions=dims,
            UnitType="LENGTHUNIT",
            Name="FOOT",
            ConversionFactor=factor,
        )
    else:
        length = f.create_entity(
            "IfcSIUnit", UnitType="LENGTHUNIT", Prefix="MILLI" if b.unit == "mm" else None, Name="METRE"
        )
    angle = f.create_entity("IfcSIUnit", UnitType="PLANEANGLEUNIT", Name="RADIAN")
    area = f.create_entity("IfcSIUnit", UnitType="AREAUNIT", Name="SQUARE_METRE")
    volume = f.create_entity("IfcSIUnit", UnitType="VOLUMEUNIT", Name="CUBIC_METRE")
    return f.create_entity("IfcUnitAssignment", Units=(length, angle, area, volume))


def _box(b: _Builder, xdim_mm: float, ydim_mm: float, depth_mm: float, centre_mm=(0.0, 0.0)):
    """A rectangle ``xdim x ydim`` (centred at ``centre_mm`` in its plane) extruded ``depth`` along +z."""
    profile = b.f.create_entity(
        "IfcRectangleProfileDef",
        ProfileType="AREA",
        Position=b.a2p2(*centre_mm),
        XDim=b.L(xdim_mm),
        YDim=b.L(ydim_mm),
    )
    return b.f.create_entity(
        "IfcExtrudedAreaSolid",
        SweptArea=profile,
        Position=b.a2p3(),
        ExtrudedDirection=b.dir(0.0, 0.0, 1.0),
        Depth=b.L(depth_mm),
    )


def _cylinder(b: _Builder, start_mm, end_mm, diameter_mm: float, ref=(0.0, 0.0, 1.0)):
    """An extruded circle from ``start_mm`` to ``end_mm`` (world mm) as (placement, solid)."""
    s = [float(v) for v in start_mm]
    e = [float(v) for v in end_mm]
    d = [e[i] - s[i] for i in range(3)]
    length = math.sqrt(sum(c * c for c in d))
    z = tuple(c / length for c in d)
    x = tuple(ref)
    if abs(sum(z[i] * x[i] for i in range(3))) > 0.9:
        x = (1.0, 0.0, 0.0) if abs(z[0]) < 0.9 else (0.0, 1.0, 0.0)
    # make x exactly perpendicular to z
    dot = sum(z[i] * x[i] for i in range(3))
    x = tuple(x[i] - dot * z[i] for i in range(3))
    nx = math.sqrt(sum(c * c for c in x))
    x = tuple(c / nx for c in x)
    profile = b.f.create_entity(
        "IfcCircleProfileDef", ProfileType="AREA", Position=b.a2p2(), Radius=b.L(diameter_mm / 2.0)
    )
    solid = b.f.create_entity(
        "IfcExtrudedAreaSolid",
        SweptArea=profile,
        Position=b.a2p3(),
        ExtrudedDirection=b.dir(0.0, 0.0, 1.0),
        Depth=b.L(length),
    )
    return b.a2p3(s, z, x), solid


def build_demo(path: str | Path, unit: str = "mm") -> Path:
    """Write the demo model to ``path`` with lengths in ``unit`` (``mm``, ``m`` or ``ft``)."""
    b = _Builder(unit)
    f = b.f
    f.header.file_name.name = Path(path).name
    f.header.file_name.time_stamp = TIME_STAMP
    f.header.file_name.author = ("MPAR",)
    f.header.file_name.organization = ("MPAR project",)
    f.header.file_name.originating_system = "MPAR samples/make_demo_ifc.py"

    context = f.create_entity(
        "IfcGeometricRepresentationContext",
        ContextType="Model",
        CoordinateSpaceDimension=3,
        Precision=1e-5,
        WorldCoordinateSystem=b.a2p3(),
    )
    body = f.create_entity(
        "IfcGeometricRepresentationSubContext",
        ContextIdentifier="Body",
        ContextType="Model",
        ParentContext=context,
        TargetView="MODEL_VIEW",
    )
    project = f.create_entity(
        "IfcProject",
        GlobalId=guid("project"),
        Name="MPAR demo wall",
        RepresentationContexts=(context,),
        UnitsInContext=_units(b),
    )
    site_pl = f.create_entity("IfcLocalPlacement", RelativePlacement=b.a2p3())
    site = f.create_entity("IfcSite", GlobalId=guid("site"), Name="Demo site", ObjectPlacement=site_pl)
    bldg_pl = f.create_entity("IfcLocalPlacement", PlacementRelTo=site_pl, RelativePlacement=b.a2p3())
    building = f.create_entity(
        "IfcBuilding", GlobalId=guid("building"), Name="Demo building", ObjectPlacement=bldg_pl
    )
    storey_pl = f.create_entity("IfcLocalPlacement", PlacementRelTo=bldg_pl, RelativePlacement=b.a2p3())
    storey = f.create_entity(
        "IfcBuildingStorey",
        GlobalId=guid("storey"),
        Name="Ground floor",
        ObjectPlacement=storey_pl,
        Elevation=0.0,
    )
    f.create_entity(
        "IfcRelAggregates", GlobalId=guid("agg-project"), RelatingObject=project, RelatedObjects=(site,)
    )
    f.create_entity(
        "IfcRelAggregates", GlobalId=guid("agg-site"), RelatingObject=site, RelatedObjects=(building,)
    )
    f.create_entity(
        "IfcRelAggregates", GlobalId=guid("agg-building"), RelatingObject=building, RelatedObjects=(storey,)
    )

    def rep(items, kind="SweptSolid"):
        shape = f.create_entity(
            "IfcShapeRepresentation",
            ContextOfItems=body,
            RepresentationIdentifier="Body",
            RepresentationType=kind,
            Items=tuple(items),
        )
        return f.create_entity("IfcProductDefinitionShape", Representations=(shape,))

    def place(a2p):
        return f.create_entity("IfcLocalPlacement", PlacementRelTo=storey_pl, RelativePlacement=a2p)

    products = []
    materials: dict[str, object] = {}
    material_use: dict[str, list] = {}

    def material(name: str, product) -> None:
        if name not in materials:
            materials[name] = f.create_entity("IfcMaterial", Name=name)
        material_use.setdefault(name, []).append(product)

    def product(cls: str, name: str, predefined: str | None, placement, shape, **extra):
        e = f.create_entity(
            cls,
            GlobalId=guid(name),
            Name=name,
            ObjectPlacement=placement,
            Representation=shape,
            PredefinedType=predefined,
            **extra,
        )
        products.append(e)
        return e

    # --- the wall: a 4000 x 150 rectangle extruded 2700 up; room face at local y = 0 -----------
    wall_solid = _box(
        b, WALL_LENGTH_MM, WALL_THICKNESS_MM, WALL_HEIGHT_MM, (WALL_LENGTH_MM / 2.0, WALL_THICKNESS_MM / 2.0)
    )
    wall = product("IfcWall", "W-01 demo wall", "PARTITIONING", place(b.a2p3()), rep([wall_solid]))
    material("Gypsum partition on steel studs", wall)

    # --- types, with their sizes in the standard property sets --------------------------------
    types: dict[str, object] = {}
    type_use: dict[str, list] = {}

    def typed(cls: str, name: str, predefined: str, pset: str, props: dict, occurrence) -> None:
        if name not in types:
            t = f.create_entity(cls, GlobalId=guid("type " + name), Name=name, PredefinedType=predefined)
            values = []
            for k, (measure, v) in props.items():
                nominal = f.create_entity(measure, b.L(v) if measure.endswith("LengthMeasure") else v)
                values.append(f.create_entity("IfcPropertySingleValue", Name=k, NominalValue=nominal))
            ps = f.create_entity(
                "IfcPropertySet", GlobalId=guid("pset " + name), Name=pset, HasProperties=tuple(values)
            )
            t.HasPropertySets = (ps,)
            types[name] = t
        type_use.setdefault(name, []).append(occurrence)

    dn25 = {
        "NominalDiameter": ("IfcPositiveLengthMeasure", 25.0),
        "OuterDiameter": ("IfcPositiveLengthMeasure", 33.7),
    }
    dn20 = {
        "NominalDiameter": ("IfcPositiveLengthMeasure", 20.0),
        "OuterDiameter": ("IfcPositiveLengthMeasure", 26.9),
    }

    # --- domestic cold water: horizontal run, bend, riser, and a junction feeding the basin ----
    cw_y, cw_z, cw_od = 230.0, 900.0, 33.7
    p_cw1 = product(
        "IfcPipeSegment",
        "P-CW-1",
        "RIGIDSEGMENT",
        *_placed(b, place, rep, _cylinder(b, (200.0, cw_y, cw_z), (2950.0, cw_y, cw_z), cw_od)),
    )
    typed("IfcPipeSegmentType", "Steel pipe DN25", "RIGIDSEGMENT", "Pset_PipeSegmentTypeCommon", dn25, p_cw1)
    material("Galvanised steel", p_cw1)
    bend_r = 50.0
    bend_profile = f.create_entity(
        "IfcCircleProfileDef", ProfileType="AREA", Position=b.a2p2(bend_r, 0.0), Radius=b.L(cw_od / 2.0)
    )
    bend_solid = f.create_entity(
        "IfcRevolvedAreaSolid",
        SweptArea=bend_profile,
        Position=b.a2p3(),
        Axis=f.create_entity("IfcAxis1Placement", Location=b.pt(0.0, 0.0, 0.0), Axis=b.dir(0.0, 1.0, 0.0)),
        Angle=math.pi / 2.0,
    )
    # local frame: origin at the bend's centre of curvature, local x = world -Z, local z = world -X
    bend_pl = place(b.a2p3((2950.0, cw_y, cw_z + bend_r), (-1.0, 0.0, 0.0), (0.0, 0.0, -1.0)))
    f_cw1 = product("IfcPipeFitting", "F-CW-1", "BEND", bend_pl, rep([bend_solid]))
    typed("IfcPipeFittingType", "Steel bend DN25", "BEND", "Pset_PipeFittingTypeCommon", dn25, f_cw1)
    material("Galvanised steel", f_cw1)
    p_cw2 = product(
        "IfcPipeSegment",
        "P-CW-2",
        "RIGIDSEGMENT",
        *_placed(
            b,
            place,
            rep,
            _cylinder(b, (3000.0, cw_y, cw_z + bend_r), (3000.0, cw_y, 2600.0), cw_od, ref=(1.0, 0.0, 0.0)),
        ),
    )
    typed("IfcPipeSegmentType", "Steel pipe DN25", "RIGIDSEGMENT", "Pset_PipeSegmentTypeCommon", dn25, p_cw2)
    material("Galvanised steel", p_cw2)
    # junction: a sleeve on the run plus a stub through the face (y from 230 to -20)
    sleeve_pl, sleeve = _cylinder(b, (1470.0, cw_y, cw_z), (1530.0, cw_y, cw_z), 40.0)
    stub_pl, stub = _cylinder(b, (1500.0, cw_y, cw_z), (1500.0, -20.0, cw_z), cw_od)
    for solid, pl in ((sleeve, sleeve_pl), (stub, stub_pl)):
        unused = solid.Position
        solid.Position = pl  # the item carries the placement; the product sits at the origin
        f.remove(unused)
    t_cw1 = product("IfcPipeFitting", "T-CW-1", "JUNCTION", place(b.a2p3()), rep([sleeve, stub]))
    typed("IfcPipeFittingType", "Steel tee DN25", "JUNCTION", "Pset_PipeFittingTypeCommon", dn25, t_cw1)
    material("Galvanised steel", t_cw1)

    # --- heating flow and return, low on the wall -------------------------------------------
    p_hf = product(
        "IfcPipeSegment",
        "P-HF-1",
        "RIGIDSEGMENT",
        *_placed(b, place, rep, _cylinder(b, (400.0, 260.0, 250.0), (3800.0, 260.0, 250.0), 26.9)),
    )
    typed("IfcPipeSegmentType", "Copper pipe DN20", "RIGIDSEGMENT", "Pset_PipeSegmentTypeCommon", dn20, p_hf)
    material("Copper", p_hf)
    p_hr = product(
        "IfcPipeSegment",
        "P-HR-1",
        "RIGIDSEGMENT",
        *_placed(b, place, rep, _cylinder(b, (400.0, 300.0, 170.0), (3800.0, 300.0, 170.0), 26.9)),
    )
    typed("IfcPipeSegmentType", "Copper pipe DN20", "RIGIDSEGMENT", "Pset_PipeSegmentTypeCommon", dn20, p_hr)
    material("Copper", p_hr)

    # --- supply air duct 400 (deep) x 200 (high) under the ceiling --------------------------
    duct_solid = _box(b, 400.0, 200.0, WALL_LENGTH_MM)
    # local z along world +X, local x = world +Y (depth), so the profile's XDim is the depth
    duct = product(
        "IfcDuctSegment",
        "D-SA-1",
        "RIGIDSEGMENT",
        place(b.a2p3((0.0, 500.0, 2350.0), (1.0, 0.0, 0.0), (0.0, 1.0, 0.0))),
        rep([duct_solid]),
    )
    typed(
        "IfcDuctSegmentType",
        "Rectangular duct 400x200",
        "RIGIDSEGMENT",
        "Pset_DuctSegmentTypeCommon",
        {
            "NominalDiameterOrWidth": ("IfcPositiveLengthMeasure", 400.0),
            "NominalHeight": ("IfcPositiveLengthMeasure", 200.0),
        },
        duct,
    )
    material("Galvanised sheet steel", duct)

    # --- power: conduit inside the wall cavity and the outlet it feeds ----------------------
    conduit = product(
        "IfcCableCarrierSegment",
        "C-L1-1",
        "CONDUITSEGMENT",
        *_placed(
            b,
            place,
            rep,
            _cylinder(b, (800.0, 60.0, 345.0), (800.0, 60.0, 2400.0), 20.0, ref=(1.0, 0.0, 0.0)),
        ),
    )
    typed(
        "IfcCableCarrierSegmentType",
        "PVC conduit D20",
        "CONDUITSEGMENT",
        "Pset_CableCarrierSegmentTypeConduitSegment",
        {"NominalDiameter": ("IfcPositiveLengthMeasure", 20.0)},
        conduit,
    )
    material("PVC", conduit)
    box = _box(b, 70.0, 80.0, 45.0)
    # extruded from the face (y = 0) into the wall (+Y); profile x = world X, profile y = world Z
    outlet = product(
        "IfcOutlet",
        "O-L1-1",
        "POWEROUTLET",
        place(b.a2p3((800.0, 0.0, 305.0), (0.0, 1.0, 0.0), (1.0, 0.0, 0.0))),
        rep([box]),
    )
    material("PVC", outlet)

    # --- a wash basin in the room (in front of the wall) -----------------------------------
    basin_solid = _box(b, 500.0, 420.0, 150.0)
    basin = product(
        "IfcSanitaryTerminal",
        "S-1 wash basin",
        "WASHHANDBASIN",
        place(b.a2p3((1500.0, -215.0, 700.0))),
        rep([basin_solid]),
    )
    material("Ceramic", basin)

    # --- systems --------------------------------------------------------------------------
    def system(name: str, predefined: str, members) -> None:
        s = f.create_entity(
            "IfcDistributionSystem", GlobalId=guid("system " + name), Name=name, PredefinedType=predefined
        )
        f.create_entity(
            "IfcRelAssignsToGroup",
            GlobalId=guid("group " + name),
            RelatedObjects=tuple(members),
            RelatingGroup=s,
        )
        f.create_entity(
            "IfcRelServicesBuildings",
            GlobalId=guid("serves " + name),
            RelatingSystem=s,
            RelatedBuildings=(building,),
        )

    system("Domestic cold water", "DOMESTICCOLDWATER", [p_cw1, f_cw1, p_cw2, t_cw1, basin])
    system("Heating flow", "HEATING", [p_hf])
    system("Heating return", "HEATING", [p_hr])
    system("Supply air", "VENTILATION", [duct])
    system("Power circuit L1", "ELECTRICAL", [conduit, outlet])

    for name, t in types.items():
        f.create_entity(
            "IfcRelDefinesByType",
            GlobalId=guid("typed " + name),
            RelatedObjects=tuple(type_use[name]),
            RelatingType=t,
        )
    for name, m in materials.items():
        f.create_entity(
            "IfcRelAssociatesMaterial",
            GlobalId=guid("material " + name),
            RelatedObjects=tuple(material_use[name]),
            RelatingMaterial=m,
        )
    f.create_entity(
        "IfcRelContainedInSpatialStructure",
        GlobalId=guid("contained"),
        RelatedElements=tuple(products),
        RelatingStructure=storey,
    )
    path = Path(path)
    atomic_write(path, lambda p: f.write(str(p)))
    return path


def _placed(b: _Builder, place, rep, placement_and_solid):
    a2p, solid = placement_and_solid
    return place(a2p), rep([solid])


def demo_layout() -> TagLayout:
    """The tag anchors in the demo wall's frame: 120 mm tags, 400 mm pitch, clear of the pipes."""
    xs = [100.0 + 400.0 * i for i in range(10)]  # 100 .. 3700: misses the conduit (800) and riser (3000)
    ys = [400.0, 800.0, 1200.0, 1600.0, 2000.0, 2600.0]  # between the heating, water and duct runs
    tags = []
    for r, y in enumerate(ys):
        for c, x in enumerate(xs):
            tags.append(Tag(r * len(xs) + c, 120.0, (x, y)))
    return TagLayout(tags)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=HERE / "demo_wall.ifc", help="IFC file to write")
    ap.add_argument("--layout", type=Path, default=HERE / "demo_layout.json", help="tag layout JSON to write")
    ap.add_argument("--unit", choices=sorted(MM_PER_UNIT), default="mm", help="length unit of the file")
    args = ap.parse_args(argv)
    build_demo(args.out, args.unit)
    atomic_write_json(args.layout, demo_layout().to_dict())
    print(f"wrote {args.out} and {args.layout}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
