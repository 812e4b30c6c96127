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
