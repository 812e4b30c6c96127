"""mpar_addon.bim.model: loading real and generated IFC, selection, metadata, units, bad input."""

from __future__ import annotations

import importlib.util
from pathlib import Path

import ifcopenshell
import numpy as np
import pytest

from mpar_addon.bim.model import DEFAULT_CLASSES, check_classes, element_info, load_model, open_ifc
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


def test_bad_ifczip_raises_ifc_error(tmp_path):
    import zipfile

    (tmp_path / "text.ifczip").write_text("not a zip\n")
    with pytest.raises(IfcError, match=r"text\.ifczip: not a readable \.ifczip \(not a zip archive\)$"):
        open_ifc(tmp_path / "text.ifczip")
    with zipfile.ZipFile(tmp_path / "readme.ifczip", "w") as zf:
        zf.writestr("readme.txt", "no model")
    with pytest.raises(IfcError, match=r"readme\.ifczip: the archive holds no \.ifc file$"):
        load_model(tmp_path / "readme.ifczip")
    with zipfile.ZipFile(tmp_path / "demo.ifczip", "w") as zf:
        zf.write(DEMO, "demo.ifc")
    assert len(open_ifc(tmp_path / "demo.ifczip").by_type("IfcWall")) == 1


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


def test_file_contents_lists_classes_and_systems(tmp_path):
    from mpar_addon.bim.model import file_contents
    from tests.bim import ifc_builder as b

    f, body, storey = b.new_model()
    for i in range(3):
        w = b.add_wall(f, body, storey, f"W{i}", at_m=(0.0, 3.0 * i, 0.0))
    b.add_opening(f, body, w, 1.0, 0.0, 0.9, 2.1, filling="IfcDoor")
    b.add_opening(f, body, w, 2.5, 1.0, 1.0, 1.0, filling="IfcWindow")
    pipe = f.createIfcPipeSegment(ifcopenshell.guid.new(), None, "pipe")
    system = f.createIfcDistributionSystem(ifcopenshell.guid.new(), None, "Cold water")
    f.createIfcRelAssignsToGroup(ifcopenshell.guid.new(), None, None, None, [pipe, w], None, system)
    c = file_contents(f)
    # openings are not listed; by count, then name; default = a building-services class
    assert c.classes == (
        ("IfcWall", 3, False),
        ("IfcDoor", 1, False),
        ("IfcPipeSegment", 1, True),
        ("IfcWindow", 1, False),
    )
    assert c.systems == ((system.GlobalId, "Cold water", 2),)
    assert file_contents(ifcopenshell.file(schema="IFC4")) == type(c)((), ())


def test_load_model_from_an_open_file_sees_unsaved_edits(tmp_path):
    from tests.bim import ifc_builder as b

    f, body, storey = b.new_model()
    b.add_wall(f, body, storey, "W0")
    path = tmp_path / "w.ifc"
    f.write(str(path))
    b.add_wall(f, body, storey, "W1 (not saved)", at_m=(0.0, 3.0, 0.0))
    on_disk = load_model(path, classes=["IfcWall"], processes=2)
    in_memory = load_model(path, classes=["IfcWall"], processes=2, file=f)
    assert [e.info.name for e in on_disk.elements] == ["W0"]
    assert sorted(e.info.name for e in in_memory.elements) == ["W0", "W1 (not saved)"]
    assert in_memory.file is f and in_memory.processes == 1  # workers would read the disk
    with pytest.raises(IfcError, match="file must be an open ifcopenshell.file, got str"):
        load_model(path, file="w.ifc")
