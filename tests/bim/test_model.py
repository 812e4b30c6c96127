"""mpar_addon.bim.model: loading real and generated IFC, selection, metadata, units, walls, bad input."""

from __future__ import annotations

import importlib.util
import time
from pathlib import Path

import ifcopenshell
import numpy as np
import pytest

from mpar_addon.bim.model import (
    DEFAULT_CLASSES,
    auto_wall_frame,
    check_classes,
    element_info,
    load_model,
    open_ifc,
    wall_face,
)
from mpar_addon.errors import IfcError

REPO = Path(__file__).resolve().parents[2]
SHARED_IFC = Path(__file__).resolve().parents[3] / "shared" / "ifc"
DEMO = REPO / "samples" / "demo_wall.ifc"
REAL_FILES = [
    "PCERT_Building-Hvac.ifc",
    "PCERT_Building-Architecture.ifc",
    "Duplex_A_20110907.ifc",
    "1269--Project_IfcDuctFitting.ifc",
]
needs_shared = pytest.mark.skipif(
    not SHARED_IFC.is_dir(), reason=f"the shared real IFC models are not at {SHARED_IFC}"
)


def _make_demo_module():
    spec = importlib.util.spec_from_file_location("make_demo_ifc", REPO / "samples" / "make_demo_ifc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


@pytest.fixture(scope="module")
def demo():
    return load_model(DEMO, processes=1)


def _by_name(model, name):
    return next(e for e in model.elements if e.info.name == name)


# --- the generated demo -------------------------------------------------------------------


def test_demo_loads_with_metadata(demo):
    assert demo.schema == "IFC4"
    assert demo.unit_scale_m == pytest.approx(0.001)
    assert len(demo.elements) == 10 and not demo.skipped
    p = _by_name(demo, "P-CW-1").info
    assert (p.ifc_class, p.kind, p.role, p.predefined_type) == (
        "IfcPipeSegment",
        "pipe",
        "segment",
        "RIGIDSEGMENT",
    )
    assert p.type_class == "IfcPipeSegmentType" and p.type_name == "Steel pipe DN25"
    assert [s.name for s in p.systems] == ["Domestic cold water"]
    assert p.systems[0].predefined_type == "DOMESTICCOLDWATER"
    assert p.material == "Galvanised steel" and p.storey == "Ground floor"
    assert p.sizes_mm == {"NominalDiameter": pytest.approx(25.0), "OuterDiameter": pytest.approx(33.7)}
    assert p.nominal_size_label() == "DN25"
    c = _by_name(demo, "C-L1-1").info
    assert c.kind == "conduit" and c.predefined_type == "CONDUITSEGMENT"
    d = _by_name(demo, "D-SA-1").info
    assert d.kind == "duct" and d.nominal_size_label() == "400x200"
    assert _by_name(demo, "F-CW-1").info.role == "fitting"
    assert _by_name(demo, "O-L1-1").info.kind == "terminal"


def test_demo_meshes_are_world_metres(demo):
    v = _by_name(demo, "P-CW-1").vertices_m
    # the pipe runs x 0.2 .. 2.95 m at y = 0.23 m, z = 0.9 m, outer diameter 33.7 mm
    np.testing.assert_allclose(v.min(axis=0), [0.2, 0.23 - 0.01685, 0.9 - 0.01685], atol=5e-4)
    np.testing.assert_allclose(v.max(axis=0), [2.95, 0.23 + 0.01685, 0.9 + 0.01685], atol=5e-4)
    duct = _by_name(demo, "D-SA-1").vertices_m
    np.testing.assert_allclose(
        [duct.min(axis=0), duct.max(axis=0)], [[0.0, 0.3, 2.25], [4.0, 0.7, 2.45]], atol=1e-6
    )


@pytest.mark.parametrize("unit", ["m", "ft"])
def test_any_length_unit_gives_the_same_metres(tmp_path, demo, unit):
    path = _make_demo_module().build_demo(tmp_path / f"demo_{unit}.ifc", unit=unit)
    other = load_model(path, processes=1)
    assert other.unit_scale_m == pytest.approx({"m": 1.0, "ft": 0.3048}[unit])
    for a in demo.elements:
        b = _by_name(other, a.info.name)
        lo_a, hi_a = a.vertices_m.min(axis=0), a.vertices_m.max(axis=0)
        np.testing.assert_allclose(b.vertices_m.min(axis=0), lo_a, atol=2e-4)
        np.testing.assert_allclose(b.vertices_m.max(axis=0), hi_a, atol=2e-4)
        for k, v in a.info.sizes_mm.items():
            assert b.info.sizes_mm[k] == pytest.approx(v, rel=1e-9)


def test_parallel_equals_single_process(demo):
    two = load_model(DEMO, processes=2, min_parallel=1)
    assert [e.info.global_id for e in two.elements] == [e.info.global_id for e in demo.elements]
    for a, b in zip(demo.elements, two.elements, strict=True):
        np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
        np.testing.assert_array_equal(a.faces, b.faces)


def test_progress_reports_up_to_total():
    calls = []
    load_model(DEMO, processes=2, min_parallel=1, progress=lambda done, total: calls.append((done, total)))
    assert calls and calls[-1] == (10, 10)
    assert all(b == 10 for _, b in calls)
    assert [a for a, _ in calls] == sorted(a for a, _ in calls)


def test_the_demo_is_deterministic(tmp_path):
    path = _make_demo_module().build_demo(tmp_path / "demo_wall.ifc")
    assert path.read_bytes() == DEMO.read_bytes()


# --- selection ---------------------------------------------------------------------------


def test_system_filter(demo):
    m = load_model(DEMO, systems=["Heating flow"], processes=1)
    assert [e.info.name for e in m.elements] == ["P-HF-1"]
    m = load_model(DEMO, systems=["heating"], processes=1)  # predefined type, any case
    assert sorted(e.info.name for e in m.elements) == ["P-HF-1", "P-HR-1"]
    assert m.counts["IfcFlowSegment"]["filtered"] == 4
    with pytest.raises(IfcError, match="system 'Gas' is not in the file"):
        load_model(DEMO, systems=["Gas"], processes=1)


def test_class_selection_and_defaults(demo):
    assert demo.classes == DEFAULT_CLASSES
    m = load_model(DEMO, classes=["IfcPipeSegment", "IfcFlowSegment"], processes=1)
    # an element under two selected classes is loaded once and counted under both
    assert len(m.elements) == 6
    assert m.counts["IfcPipeSegment"]["loaded"] == 4 and m.counts["IfcFlowSegment"]["loaded"] == 6


def test_class_checks():
    assert check_classes("IFC4", ["ifcpipesegment"]) == ("IfcPipeSegment",)
    with pytest.raises(IfcError, match="does not exist in schema IFC2X3"):
        check_classes("IFC2X3", ["IfcPipeSegment"])
    with pytest.raises(IfcError, match="does not exist"):
        check_classes("IFC4", ["IfcNoSuchThing"])
    with pytest.raises(IfcError, match="not an IfcProduct"):
        check_classes("IFC4", ["IfcPropertySet"])
    with pytest.raises(IfcError, match="no element classes"):
        check_classes("IFC4", [])


def test_ifc2x3_kind_comes_from_the_type_object():
    f = ifcopenshell.file(schema="IFC2X3")
    seg = f.create_entity("IfcFlowSegment", GlobalId=ifcopenshell.guid.new(), Name="c")
    t = f.create_entity(
        "IfcCableCarrierSegmentType",
        GlobalId=ifcopenshell.guid.new(),
        Name="conduit",
        PredefinedType="CONDUITSEGMENT",
    )
    f.create_entity(
        "IfcRelDefinesByType", GlobalId=ifcopenshell.guid.new(), RelatedObjects=(seg,), RelatingType=t
    )
    info = element_info(seg, 1.0)
    assert (info.kind, info.role, info.type_class) == ("conduit", "segment", "IfcCableCarrierSegmentType")
    fit = f.create_entity("IfcFlowFitting", GlobalId=ifcopenshell.guid.new(), Name="b")
    t2 = f.create_entity(
        "IfcPipeFittingType", GlobalId=ifcopenshell.guid.new(), Name="bend", PredefinedType="BEND"
    )
    f.create_entity(
        "IfcRelDefinesByType", GlobalId=ifcopenshell.guid.new(), RelatedObjects=(fit,), RelatingType=t2
    )
    info = element_info(fit, 1.0)
    assert (info.kind, info.role, info.predefined_type) == ("pipe", "fitting", "BEND")


# --- failures are per element --------------------------------------------------------------


def test_failed_geometry_is_skipped_with_reason(tmp_path):
    f = ifcopenshell.open(str(DEMO))
    bad = next(x for x in f.by_type("IfcPipeSegment") if x.Name == "P-HR-1")
    bad.Representation.Representations[0].Items[0].Depth = 0.0  # a zero-length extrusion
    bare = next(x for x in f.by_type("IfcPipeSegment") if x.Name == "P-HF-1")
    bare.Representation = None
    path = tmp_path / "broken.ifc"
    f.write(str(path))
    m = load_model(path, processes=2, min_parallel=1)
    assert len(m.elements) == 8
    reasons = {s.name: s.reason for s in m.skipped}
    assert reasons["P-HF-1"] == "no representation"
    assert reasons["P-HR-1"].startswith("geometry failed")
    assert m.counts["IfcFlowSegment"]["skipped"] == 2


# --- the real models ------------------------------------------------------------------------


@needs_shared
@pytest.mark.parametrize("name", REAL_FILES)
def test_real_file_counts_match_by_type(name):
    path = SHARED_IFC / name
    m = load_model(path, processes=2)
    f = ifcopenshell.open(str(path))
    for cls in m.classes:
        c = m.counts[cls]
        assert c["by_type"] == len(f.by_type(cls))
        assert c["loaded"] + c["skipped"] + c["filtered"] + c["never"] == c["by_type"]
    assert all(s.reason for s in m.skipped)
    for e in m.elements:
        assert np.all(np.isfinite(e.vertices_m)) and e.triangle_count > 0


@needs_shared
def test_real_millimetre_file_comes_out_in_metres():
    m = load_model(SHARED_IFC / "1269--Project_IfcDuctFitting.ifc", processes=1)
    assert m.length_unit == "millimetre" and m.unit_scale_m == pytest.approx(0.001)
    size = np.ptp(np.vstack([e.vertices_m for e in m.elements]), axis=0)
    assert 0.1 < size.max() < 50.0  # a duct run of metres, not of thousands


@needs_shared
def test_real_proxies_without_representation_are_listed():
    m = load_model(SHARED_IFC / "PCERT_Building-Architecture.ifc", processes=1)
    assert {s.reason for s in m.skipped} == {"no representation"}
    assert m.counts["IfcBuildingElementProxy"] == {
        "by_type": 5,
        "loaded": 3,
        "skipped": 2,
        "filtered": 0,
        "never": 0,
    }


@needs_shared
def test_ifc2x3_walls_and_a_wall_face():
    m = load_model(SHARED_IFC / "Duplex_A_20110907.ifc", classes=["IfcWall"], processes=2)
    assert m.schema == "IFC2X3" and len(m.elements) == m.counts["IfcWall"]["by_type"] == 57
    gid = m.elements[0].info.global_id
    face = wall_face(m, gid)
    assert 50 < face.thickness_mm < 600 and face.length_mm > 100 and face.height_mm > 100
    assert abs(face.frame.normal[2]) < 1e-9  # a vertical wall: horizontal normal, y up
    np.testing.assert_allclose(face.frame.y_axis, [0, 0, 1], atol=1e-9)


# --- the wall frame -------------------------------------------------------------------------


def test_demo_wall_face(demo):
    wall = demo.file.by_type("IfcWall")[0]
    face = wall_face(demo, wall.GlobalId)
    assert face.side == "-y"  # the services are at +y, so the room is at -y
    np.testing.assert_allclose(face.frame.origin_m, [0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(face.frame.x_axis, [1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(face.frame.normal, [0, -1, 0], atol=1e-12)
    assert (face.thickness_mm, face.length_mm, face.height_mm) == pytest.approx((150.0, 4000.0, 2700.0))
    # the other side: the frame flips, origin at the other end's bottom corner of the back face
    back = wall_face(demo, wall.GlobalId, side="+y")
    np.testing.assert_allclose(back.frame.origin_m, [4.0, 0.15, 0.0], atol=1e-9)
    np.testing.assert_allclose(back.frame.normal, [0, 1, 0], atol=1e-12)
    assert wall_face(demo, "W-01 demo wall").global_id == wall.GlobalId  # by name too


def test_wall_errors(demo):
    with pytest.raises(IfcError, match="not found"):
        wall_face(demo, "0000000000000000000000")
    pipe = _by_name(demo, "P-CW-1").info.global_id
    with pytest.raises(IfcError, match="not an IfcWall"):
        wall_face(demo, pipe)
    with pytest.raises(IfcError, match="side"):
        wall_face(demo, "W-01 demo wall", side="left")


def test_auto_wall_frame(demo):
    frame, window = auto_wall_frame(demo)
    wall_mm = frame.to_wall_mm(np.vstack([e.vertices_m for e in demo.elements]))
    assert wall_mm[:, 2].max() == pytest.approx(0.0, abs=1e-9)  # touches the model, all behind
    assert wall_mm[:, 0].min() == pytest.approx(0.0, abs=1e-9) and wall_mm[:, 0].max() == pytest.approx(
        window[2]
    )


# --- bad input ------------------------------------------------------------------------------


@pytest.mark.parametrize(
    "content, message",
    [
        (b"hello, this is not IFC\n", "not a readable IFC file"),
        (b"", "empty"),
        (None, "truncated"),
        ("schema", "unknown IFC schema"),
    ],
)
def test_bad_files_raise_ifc_error(tmp_path, content, message):
    path = tmp_path / "bad.ifc"
    if content is None:
        path.write_bytes(DEMO.read_bytes()[:5000])
    elif content == "schema":
        path.write_bytes(DEMO.read_bytes().replace(b"FILE_SCHEMA(('IFC4'))", b"FILE_SCHEMA(('IFC9X9'))"))
    else:
        path.write_bytes(content)
    with pytest.raises(IfcError, match=message):
        load_model(path)


def test_missing_file():
    with pytest.raises(IfcError, match="not found"):
        open_ifc("/nonexistent/model.ifc")


def test_trailing_whitespace_is_not_truncation(tmp_path):
    path = tmp_path / "ws.ifc"
    path.write_bytes(DEMO.read_bytes() + b"\r\n\r\n  \n")
    assert open_ifc(path).schema == "IFC4"


@needs_shared
def test_unknown_class_in_real_ifc2x3():
    with pytest.raises(IfcError, match="IfcPipeSegment' does not exist in schema IFC2X3"):
        load_model(SHARED_IFC / "Duplex_A_20110907.ifc", classes=["IfcPipeSegment"])


def test_copy_of_real_file_not_in_repository():
    # the real models are read from ../shared/ifc; none may be copied into the repository
    names = {p.name for p in REPO.rglob("*.ifc") if ".venv" not in p.parts}
    assert not names & set(REAL_FILES)


def test_a_crashing_worker_is_retried(monkeypatch):
    import mpar_addon.bim.model as ifc_model

    monkeypatch.setattr(ifc_model, "_TEST_CRASH_KERNEL", "cgal-simple")
    # a slow progress callback keeps this process busy, so the worker surely gets chunks too
    m = load_model(
        DEMO, processes=2, kernel="cgal-simple", min_parallel=1, progress=lambda done, total: time.sleep(0.05)
    )
    assert len(m.elements) == 10 and not m.skipped  # what the dead worker left was redone
    assert m.notes and "failed" in m.notes[0] and "retried with opencascade" in m.notes[0]


def test_crashing_workers_without_this_process(monkeypatch):
    import mpar_addon.bim.model as ifc_model

    monkeypatch.setattr(ifc_model, "_TEST_CRASH_KERNEL", "cgal-simple")
    f = open_ifc(DEMO)
    elements, *_ = ifc_model.select_elements(f)
    notes: list[str] = []
    meshes, failures = ifc_model.extract_meshes(
        DEMO, elements, processes=2, kernel="cgal-simple", min_parallel=1, notes=notes
    )
    assert len(meshes) == 10 and not failures  # both workers died; the retry did it all
    assert notes and notes[0].count("failed") == 2 and "retried with opencascade" in notes[0]


def test_unknown_kernel():
    with pytest.raises(IfcError, match="geometry kernel 'nope' is not available"):
        load_model(DEMO, kernel="nope")


# --- the fast geometry passes (cull_openings) --------------------------------------------------


def _surface_m2(e) -> float:
    t = e.vertices_m[e.faces]
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


@pytest.fixture(scope="module")
def duplex_fast_and_ordinary():
    path = SHARED_IFC / "Duplex_A_20110907.ifc"
    if not path.is_file():
        pytest.skip(f"the shared real IFC models are not at {SHARED_IFC}")
    fast = load_model(path, classes=["IfcElement"], processes=1)
    ordinary = load_model(path, classes=["IfcElement"], processes=1, cull_openings=False)
    return fast, ordinary


def test_fast_passes_give_the_ordinary_solids_on_a_real_file(duplex_fast_and_ordinary):
    fast, ordinary = duplex_fast_and_ordinary
    assert [e.info.global_id for e in fast.elements] == [e.info.global_id for e in ordinary.elements]
    assert [s.reason for s in fast.skipped] == [s.reason for s in ordinary.skipped]
    assert fast.counts == ordinary.counts
    for a, b in zip(fast.elements, ordinary.elements, strict=True):
        np.testing.assert_allclose(a.vertices_m.min(axis=0), b.vertices_m.min(axis=0), atol=1e-6)
        np.testing.assert_allclose(a.vertices_m.max(axis=0), b.vertices_m.max(axis=0), atol=1e-6)
        assert _surface_m2(a) == pytest.approx(_surface_m2(b), rel=1e-6)
    # every pass did some of the work: the walls' openings by manifold, the clipped walls the
    # ordinary way, the cabinets whose opening misses them in the first pass
    t = fast.timings_s
    assert t["pass_first"] > 0 and t["pass_booleans"] > 0 and t["pass_ordinary"] > 0
    assert "pass_first" not in ordinary.timings_s


def test_straight_extrusions_and_plausible_subtractions():
    import mpar_addon.bim.model as ifc_model

    f = open_ifc(SHARED_IFC / "Duplex_A_20110907.ifc") if SHARED_IFC.is_dir() else None
    if f is None:
        pytest.skip("no shared models")
    hosts = [e for e in f.by_type("IfcElement") if e.HasOpenings]
    walls = [e for e in hosts if e.is_a("IfcWallStandardCase") and ifc_model._straight_extrusions(e)]
    assert len(walls) >= 10  # rectangle and polyline profiles
    sinks = [e for e in hosts if e.Name and "Sink Hole" in e.Name]
    assert sinks and all(ifc_model._straight_extrusions(e) for e in sinks)  # mapped extrusions
    arcs = [o for e in sinks for o in ifc_model._openings_of(e)]
    assert arcs and not any(ifc_model._straight_extrusions(o) for o in arcs)  # the sink: trimmed circles
    assert not ifc_model._straight_extrusions(f.by_type("IfcRailing")[0])  # a surface model

    def cube(lo, hi):
        v = np.array([[x, y, z] for x in (lo, hi) for y in (lo, hi) for z in (lo, hi)], np.float64)
        faces = [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
            [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
        ]  # fmt: skip
        return v.tobytes(), np.array(faces, np.int32).tobytes()

    whole = cube(0.0, 1.0)
    assert ifc_model._subtraction_plausible(whole, cube(0.2, 0.8))
    assert not ifc_model._subtraction_plausible(whole, cube(-0.5, 1.0))  # outside the box
    assert not ifc_model._subtraction_plausible(whole, (b"", b""))  # nothing came out
    assert ifc_model._volume_m3(*whole) == pytest.approx(1.0)


def test_openings_of_follow_the_decomposition():
    import mpar_addon.bim.model as ifc_model

    f = ifcopenshell.file(schema="IFC4")
    wall = f.createIfcWall(ifcopenshell.guid.new())
    part = f.createIfcBuildingElementPart(ifcopenshell.guid.new())
    hole = f.createIfcOpeningElement(ifcopenshell.guid.new())
    f.createIfcRelVoidsElement(ifcopenshell.guid.new(), None, None, None, wall, hole)
    f.createIfcRelAggregates(ifcopenshell.guid.new(), None, None, None, wall, [part])
    assert ifc_model._openings_of(wall) == [hole]
    assert ifc_model._openings_of(part) == [hole]  # ifcopenshell cuts the wall's openings from its parts
    assert ifc_model._openings_of(hole) == []


def test_parallel_equals_single_process_on_a_real_file(duplex_fast_and_ordinary):
    fast, _ = duplex_fast_and_ordinary
    two = load_model(SHARED_IFC / "Duplex_A_20110907.ifc", classes=["IfcElement"], processes=2)
    assert two.processes == 2 and two.timings_s["workers"] > 0
    assert [e.info.global_id for e in two.elements] == [e.info.global_id for e in fast.elements]
    for a, b in zip(fast.elements, two.elements, strict=True):
        np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
        np.testing.assert_array_equal(a.faces, b.faces)
