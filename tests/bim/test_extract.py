"""mpar_addon.bim.extract: worker processes and their crashes, kernels, the fast passes (opening culling)."""

from __future__ import annotations

import time
from pathlib import Path

import ifcopenshell
import numpy as np
import pytest

from mpar_addon.bim.model import load_model, open_ifc, select_elements
from mpar_addon.errors import IfcError

REPO = Path(__file__).resolve().parents[2]
SHARED_IFC = Path(__file__).resolve().parents[3] / "shared" / "ifc"
DEMO = REPO / "samples" / "demo_wall.ifc"


def test_a_crashing_worker_is_retried(monkeypatch):
    import mpar_addon.bim.extract as extract

    monkeypatch.setattr(extract, "_TEST_CRASH_KERNEL", "cgal-simple")
    # a slow progress callback keeps this process busy, so the worker surely gets chunks too
    m = load_model(
        DEMO, processes=2, kernel="cgal-simple", min_parallel=1, progress=lambda done, total: time.sleep(0.05)
    )
    assert len(m.elements) == 10 and not m.skipped  # what the dead worker left was redone
    assert m.notes and "failed" in m.notes[0] and "retried with opencascade" in m.notes[0]


def test_crashing_workers_without_this_process(monkeypatch):
    import mpar_addon.bim.extract as extract

    monkeypatch.setattr(extract, "_TEST_CRASH_KERNEL", "cgal-simple")
    f = open_ifc(DEMO)
    elements, *_ = select_elements(f)
    notes: list[str] = []
    meshes, failures = extract.extract_meshes(
        DEMO, elements, processes=2, kernel="cgal-simple", min_parallel=1, notes=notes
    )
    assert len(meshes) == 10 and not failures  # both workers died; the retry did it all
    assert notes and notes[0].count("failed") == 2 and "retried with opencascade" in notes[0]


def test_unknown_kernel():
    with pytest.raises(IfcError, match="geometry kernel 'nope' is not available"):
        load_model(DEMO, kernel="nope")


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
    import mpar_addon.bim.extract as extract

    f = open_ifc(SHARED_IFC / "Duplex_A_20110907.ifc") if SHARED_IFC.is_dir() else None
    if f is None:
        pytest.skip("no shared models")
    hosts = [e for e in f.by_type("IfcElement") if e.HasOpenings]
    walls = [e for e in hosts if e.is_a("IfcWallStandardCase") and extract._straight_extrusions(e)]
    assert len(walls) >= 10  # rectangle and polyline profiles
    sinks = [e for e in hosts if e.Name and "Sink Hole" in e.Name]
    assert sinks and all(extract._straight_extrusions(e) for e in sinks)  # mapped extrusions
    arcs = [o for e in sinks for o in extract._openings_of(e)]
    assert arcs and not any(extract._straight_extrusions(o) for o in arcs)  # the sink: trimmed circles
    assert not extract._straight_extrusions(f.by_type("IfcRailing")[0])  # a surface model

    def cube(lo, hi):
        v = np.array([[x, y, z] for x in (lo, hi) for y in (lo, hi) for z in (lo, hi)], np.float64)
        faces = [
            [0, 1, 3], [0, 3, 2], [4, 6, 7], [4, 7, 5], [0, 4, 5], [0, 5, 1],
            [2, 3, 7], [2, 7, 6], [0, 2, 6], [0, 6, 4], [1, 5, 7], [1, 7, 3],
        ]  # fmt: skip
        return v.tobytes(), np.array(faces, np.int32).tobytes()

    whole = cube(0.0, 1.0)
    assert extract._subtraction_plausible(whole, cube(0.2, 0.8))
    assert not extract._subtraction_plausible(whole, cube(-0.5, 1.0))  # outside the box
    assert not extract._subtraction_plausible(whole, (b"", b""))  # nothing came out
    assert extract._volume_m3(*whole) == pytest.approx(1.0)


def test_openings_of_follow_the_decomposition():
    import mpar_addon.bim.extract as extract

    f = ifcopenshell.file(schema="IFC4")
    wall = f.createIfcWall(ifcopenshell.guid.new())
    part = f.createIfcBuildingElementPart(ifcopenshell.guid.new())
    hole = f.createIfcOpeningElement(ifcopenshell.guid.new())
    f.createIfcRelVoidsElement(ifcopenshell.guid.new(), None, None, None, wall, hole)
    f.createIfcRelAggregates(ifcopenshell.guid.new(), None, None, None, wall, [part])
    assert extract._openings_of(wall) == [hole]
    assert extract._openings_of(part) == [hole]  # ifcopenshell cuts the wall's openings from its parts
    assert extract._openings_of(hole) == []


def test_parallel_equals_single_process_on_a_real_file(duplex_fast_and_ordinary):
    fast, _ = duplex_fast_and_ordinary
    two = load_model(SHARED_IFC / "Duplex_A_20110907.ifc", classes=["IfcElement"], processes=2)
    assert two.processes == 2 and two.timings_s["workers"] > 0
    assert [e.info.global_id for e in two.elements] == [e.info.global_id for e in fast.elements]
    for a, b in zip(fast.elements, two.elements, strict=True):
        np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
        np.testing.assert_array_equal(a.faces, b.faces)


# -- no element lost: what ifcopenshell's default iterator shapes, the loader loads ----------------


def default_iterator_shapes(f, elements) -> set[str]:
    """GlobalIds of ``elements`` that ifcopenshell's iterator, with its default kernel, gives a
    non-empty mesh for (world coordinates, openings subtracted): the reference."""
    import ifcopenshell.geom

    settings = ifcopenshell.geom.settings()
    settings.set("use-world-coords", True)
    shaped: set[str] = set()
    it = ifcopenshell.geom.iterator(settings, f, 1, include=list(elements))
    if it.initialize():
        while True:
            shape = it.get()
            if len(shape.geometry.faces):
                shaped.add(f.by_id(int(shape.id)).GlobalId)
            if not it.next():
                break
    return shaped


def walls_with_openings(path: Path) -> Path:
    from tests.bim import ifc_builder as b

    f, body, storey = b.new_model()
    w = b.add_wall(f, body, storey, "W door window")
    b.add_opening(f, body, w, 0.5, 0.0, 0.9, 2.1, filling="IfcDoor")
    b.add_opening(f, body, w, 2.0, 1.0, 1.2, 1.0, filling="IfcWindow")
    w = b.add_wall(f, body, storey, "W window", at_m=(0.0, 3.0, 0.0))
    b.add_opening(f, body, w, 1.0, 1.0, 1.0, 1.0, filling="IfcWindow")
    b.add_wall(f, body, storey, "W plain", at_m=(0.0, 6.0, 0.0))
    f.write(str(path))
    return path


def test_an_empty_result_of_the_fast_kernel_goes_to_the_default_kernel(tmp_path):
    """cgal-simple meshes a wall with openings as nothing (no error, an empty buffer); with it as
    the kernel every pass but the last gives the walls empty, and the last, ifcopenshell's default
    kernel, shapes them: the same elements and solids as the default iterator."""
    import mpar_addon.bim.extract as extract

    path = walls_with_openings(tmp_path / "walls.ifc")
    f = open_ifc(path)
    holed = [w for w in f.by_type("IfcWall") if w.HasOpenings]
    settings = extract._geom_settings()
    # the premise: the chosen kernel really gives these walls nothing
    assert [fb for _, _, fb in extract._iterate(f, holed, settings, "cgal-simple")] == [b"", b""]
    elements, *_ = select_elements(f, ["IfcElement"])
    for kernel in ("cgal-simple", None):
        m = load_model(path, classes=["IfcElement"], processes=1, kernel=kernel)
        assert {e.info.global_id for e in m.elements} == default_iterator_shapes(f, elements)
        assert sorted(e.info.name for e in m.elements) == ["W door window", "W plain", "W window"]
        assert sorted((s.name, s.reason) for s in m.skipped) == [
            ("W door window door", "no representation"),
            ("W door window window", "no representation"),
            ("W window window", "no representation"),
        ]
        door_window = next(e for e in m.elements if e.info.name == "W door window")
        # the openings are cut: 4 m x 3 m x 0.2 m less the door (0.9 x 2.1) and window (1.2 x 1.0)
        vol = extract._volume_m3(
            door_window.vertices_m.tobytes(), door_window.faces.astype(np.int32).tobytes()
        )
        assert vol == pytest.approx((12.0 - 0.9 * 2.1 - 1.2 * 1.0) * 0.2, rel=1e-6)
    assert (
        "pass_default_kernel"
        in load_model(path, classes=["IfcWall"], processes=1, kernel="cgal-simple").timings_s
    )


def test_mesh_ok_refuses_what_is_not_a_mesh():
    import mpar_addon.bim.extract as extract

    v = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]], np.float64)
    tri = np.array([[0, 1, 2]], np.int32)
    assert extract._mesh_ok(v.tobytes(), tri.tobytes())
    assert not extract._mesh_ok(b"", b"")
    assert not extract._mesh_ok(v.tobytes(), b"")
    assert not extract._mesh_ok(np.where(v == 1, np.nan, v).tobytes(), tri.tobytes())  # NaN
    assert not extract._mesh_ok(v.tobytes(), np.array([[0, 1, 3]], np.int32).tobytes())  # index 3 of 3
    assert not extract._mesh_ok(v.tobytes(), np.array([[0, -1, 2]], np.int32).tobytes())


def test_every_shared_model_loads_what_the_default_iterator_shapes(shared_ifc):
    """On every shared model, every element (``IfcElement``): loaded == shaped by ifcopenshell's
    default iterator, and every other selected element is skipped with a reason."""
    files = sorted(shared_ifc.glob("*.ifc"))
    assert files
    for path in files:
        m = load_model(path, classes=["IfcElement"], processes=1)
        elements, *_ = select_elements(m.file, ["IfcElement"])
        loaded = {e.info.global_id for e in m.elements}
        assert loaded == default_iterator_shapes(m.file, elements), path.name
        skipped = {s.global_id: s.reason for s in m.skipped}
        assert set(skipped) == {e.GlobalId for e in elements} - loaded, path.name
        assert all(skipped.values()), path.name
