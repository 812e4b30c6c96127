"""mpar_addon.bim.writeback: a detected pipe written into IFC4 and IFC2X3, atomically, read back."""

from __future__ import annotations

import importlib.util
import shutil
from pathlib import Path

import ifcopenshell
import ifcopenshell.validate
import numpy as np
import pytest

from mpar_addon.bim.model import load_model
from mpar_addon.bim.wall_face import wall_face
from mpar_addon.bim.writeback import (
    DETECTION_PSET,
    Detection,
    add_detected_pipe,
    record_detection,
    save_ifc_atomic,
)
from mpar_addon.errors import IfcError

REPO = Path(__file__).resolve().parents[2]
DEMO = REPO / "samples" / "demo_wall.ifc"
SHARED_IFC = Path(__file__).resolve().parents[3] / "shared" / "ifc"
needs_shared = pytest.mark.skipif(
    not SHARED_IFC.is_dir(), reason=f"the shared real IFC models are not at {SHARED_IFC}"
)

DET = Detection(
    start_m=(1.0, 0.35, 1.5),
    end_m=(2.2, 0.35, 1.5),
    diameter_mm=22.0,
    confidence=0.8,
    source="Walabot RF scan",
    time="2025-03-01T10:15:00",
    name="RF pipe 1",
)


def _check_pipe(element_mesh, det: Detection):
    v = element_mesh.vertices_m
    r = det.diameter_mm / 2000.0
    lo = np.minimum(det.start_m, det.end_m) - [0, r, r]
    hi = np.maximum(det.start_m, det.end_m) + [0, r, r]
    # a tessellated circle: its polygon lies up to r (1 - cos(pi / n)) inside the true one
    np.testing.assert_allclose(v.min(axis=0), lo, atol=1e-3)
    np.testing.assert_allclose(v.max(axis=0), hi, atol=1e-3)


def test_ifc4_record_and_read_back(tmp_path):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    before = load_model(path, processes=1)
    gid = record_detection(path, Detection(**{**DET.__dict__, "system": "Heating flow"}))
    after = load_model(path, processes=1)
    new = after.by_global_id(gid)
    i = new.info
    assert (i.ifc_class, i.kind, i.role, i.name, i.predefined_type) == (
        "IfcPipeSegment",
        "pipe",
        "segment",
        "RF pipe 1",
        "RIGIDSEGMENT",
    )
    assert i.properties[DETECTION_PSET] == {
        "DetectedAt": "2025-03-01T10:15:00",
        "Confidence": pytest.approx(0.8),
        "Source": "Walabot RF scan",
    }
    assert i.sizes_mm["OuterDiameter"] == pytest.approx(22.0)
    assert [s.name for s in i.systems] == ["Heating flow"]
    assert i.storey == "Ground floor"
    _check_pipe(new, DET)
    # everything that was there is still there, unchanged
    assert len(after.elements) == len(before.elements) + 1
    for a in before.elements:
        b = after.by_global_id(a.info.global_id)
        np.testing.assert_array_equal(a.vertices_m, b.vertices_m)
        assert a.info.systems == b.info.systems
    f = ifcopenshell.open(str(path))
    log = ifcopenshell.validate.json_logger()
    ifcopenshell.validate.validate(f, log)
    assert log.statements == []
    # and it projects: the wall frame puts it 350 mm deep, at 1.5 m height
    face = wall_face(after, "W-01 demo wall")
    wall_mm = face.frame.to_wall_mm(new.vertices_m)
    assert -wall_mm[:, 2].max() == pytest.approx(339.0, abs=0.5)


def test_record_twice_is_refused_and_a_second_detection_is_fine(tmp_path):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    record_detection(path, DET)
    with pytest.raises(IfcError, match="already used"):
        record_detection(path, DET)
    other = Detection(**{**DET.__dict__, "start_m": (0.5, 0.4, 2.0), "end_m": (0.5, 0.4, 2.5)})
    record_detection(path, other)
    m = load_model(path, classes=["IfcPipeSegment"], processes=1)
    assert sum(e.info.name == "RF pipe 1" for e in m.elements) == 2


def test_out_path_leaves_the_input_alone(tmp_path):
    src = tmp_path / "in.ifc"
    shutil.copy(DEMO, src)
    out = tmp_path / "sub" / "out.ifc"
    record_detection(src, DET, out)
    assert src.read_bytes() == DEMO.read_bytes()
    assert len(load_model(out, processes=1).elements) == 11


@needs_shared
def test_ifc2x3_gets_a_flow_segment_with_a_pipe_type(tmp_path):
    path = tmp_path / "duplex.ifc"
    shutil.copy(SHARED_IFC / "Duplex_A_20110907.ifc", path)
    gid = record_detection(path, DET)
    m = load_model(path, classes=["IfcFlowSegment"], processes=1)
    (new,) = m.elements
    i = new.info
    assert i.global_id == gid and i.ifc_class == "IfcFlowSegment"
    assert (i.type_class, i.type_name, i.kind) == ("IfcPipeSegmentType", "MPAR detected pipe", "pipe")
    assert i.properties[DETECTION_PSET]["DetectedAt"] == "2025-03-01T10:15:00"
    assert i.sizes_mm["OuterDiameter"] == pytest.approx(22.0)  # file in metres, size in mm
    _check_pipe(new, DET)
    f = ifcopenshell.open(str(path))
    e = f.by_guid(gid)
    assert e.OwnerHistory is not None  # required in IFC2X3
    # a second detection shares the type
    record_detection(
        path, Detection(**{**DET.__dict__, "start_m": (3.0, 0.3, 1.0), "end_m": (3.0, 0.3, 2.0)})
    )
    f = ifcopenshell.open(str(path))
    assert len([t for t in f.by_type("IfcPipeSegmentType") if t.Name == "MPAR detected pipe"]) == 1


def test_feet_file_gets_the_same_world_geometry(tmp_path):
    spec = importlib.util.spec_from_file_location("make_demo_ifc", REPO / "samples" / "make_demo_ifc.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    path = mod.build_demo(tmp_path / "feet.ifc", unit="ft")
    gid = record_detection(path, DET)
    new = load_model(path, processes=1).by_global_id(gid)
    _check_pipe(new, DET)
    assert new.info.sizes_mm["OuterDiameter"] == pytest.approx(22.0)


def test_a_crash_mid_save_leaves_the_original_intact(tmp_path, monkeypatch):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    original = path.read_bytes()
    f = ifcopenshell.open(str(path))
    add_detected_pipe(f, DET)

    def crash(self, target, *a, **k):
        Path(target).write_bytes(b"ISO-10303-21;\nHEADER;\n")  # half a file, then the crash
        raise KeyboardInterrupt("power cut")

    monkeypatch.setattr(ifcopenshell.file, "write", crash)
    with pytest.raises(KeyboardInterrupt):
        save_ifc_atomic(f, path)
    assert path.read_bytes() == original
    assert sorted(p.name for p in tmp_path.iterdir()) == ["demo.ifc"]  # no temporary left behind


@pytest.mark.parametrize(
    "change, message",
    [
        ({"start_m": (1.0, 0.35, np.nan)}, "finite"),
        ({"end_m": (1.0, 0.35, 1.5)}, "coincide"),
        ({"diameter_mm": -3.0}, "diameter"),
        ({"confidence": 1.5}, "confidence"),
        ({"time": "yesterday"}, "ISO 8601"),
        ({"system": "Gas"}, "system 'Gas' is not in the file"),
    ],
)
def test_bad_detections(tmp_path, change, message):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    with pytest.raises(IfcError, match=message):
        record_detection(path, Detection(**{**DET.__dict__, **change}))
    assert path.read_bytes() == DEMO.read_bytes()


def test_default_time_is_now_and_save_needs_ifc_suffix(tmp_path):
    det = Detection(**{**DET.__dict__, "time": None}).checked()
    assert det.time and det.time[4] == "-" and "T" in det.time
    f = ifcopenshell.open(str(DEMO))
    with pytest.raises(IfcError, match=r"\.ifc"):
        save_ifc_atomic(f, tmp_path / "x.json")


# -- safe write-back: a lock, a conflict check, a damaged model refused, leftovers cleaned --------
import os  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

from mpar_addon.bim.writeback import WriteBack, lock_path  # noqa: E402


def _record_cmd(path, k: int) -> list[str]:
    x = 0.5 + 0.3 * k
    return [
        sys.executable,
        "-m",
        "mpar_addon.bim.cli",
        "record",
        str(path),
        "--start",
        f"{x}",
        "0.35",
        "1.2",
        "--end",
        f"{x}",
        "0.35",
        "2.0",
        "--diameter-mm",
        "20",
        "--confidence",
        "0.7",
        "--time",
        "2025-03-01T10:15:00",
        "--name",
        f"RF pipe {k}",
    ]


def test_four_concurrent_recorders_lose_no_detection(tmp_path):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    before = len(ifcopenshell.open(str(path)).by_type("IfcPipeSegment"))
    procs = [
        subprocess.Popen(
            _record_cmd(path, k), cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        for k in range(4)
    ]
    results = [(p.wait(timeout=300), *p.communicate()) for p in procs]
    f = ifcopenshell.open(str(path))
    names = {e.Name for e in f.by_type("IfcPipeSegment")}
    for k, (code, out, err) in enumerate(results):
        assert "Traceback" not in err
        if code == 0:
            assert f"RF pipe {k}" in names and "recorded" in out
        else:  # a loser says so in one line, and its detection is not claimed
            assert len(err.strip().splitlines()) == 1 and err.startswith("error: "), err
    assert len(f.by_type("IfcPipeSegment")) == before + sum(code == 0 for code, _, _ in results)
    assert all(code == 0 for code, _, _ in results)  # with the lock they run one after the other
    assert not list(tmp_path.glob(".*.tmp.ifc"))


def test_a_model_the_parser_reads_only_in_part_is_not_written(tmp_path):
    path = tmp_path / "damaged.ifc"
    text = DEMO.read_text().replace("IFCDIRECTION(", "IFCDIRECTON(", 1)  # one misspelt entity
    path.write_text(text)
    r = subprocess.run(_record_cmd(path, 0), cwd=REPO, capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and "Traceback" not in r.stderr
    line = r.stderr.strip()
    assert len(line.splitlines()) == 1 and "1 of 294 entities were not read (#2=IFCDIRECTON" in line, line
    assert path.read_text() == text  # nothing written


def test_a_file_changed_by_another_writer_meanwhile_is_not_overwritten(tmp_path):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    with WriteBack(path) as wb:
        add_detected_pipe(wb.model, DET)
        # another program (that takes no lock) saves its own version meanwhile
        theirs = DEMO.read_text().replace("W-01 demo wall", "W-01 edited elsewhere")
        path.write_text(theirs)
        with pytest.raises(IfcError, match="changed since it was read .* nothing written"):
            wb.save()
    assert path.read_text() == theirs  # their change is not lost


def test_a_write_back_that_would_make_the_model_invalid_is_refused(tmp_path):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    with WriteBack(path) as wb:
        wb.model.create_entity("IfcCartesianPoint")  # its required Coordinates left empty
        with pytest.raises(IfcError, match="would not be valid after the write-back"):
            wb.save()
    assert path.read_bytes() == DEMO.read_bytes()


def test_the_lock_makes_a_second_writer_wait_then_fail_clearly(tmp_path):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    with WriteBack(path):
        t0 = time.monotonic()
        with pytest.raises(IfcError, match="is being written by another MPAR process"):
            record_detection(path, DET, lock_timeout_s=0.5)
        assert 0.4 < time.monotonic() - t0 < 5
    assert lock_path(path).exists()
    record_detection(path, DET)  # the lock is free again


def test_temporaries_of_killed_runs_are_removed_by_the_next_write_back(tmp_path):
    path = tmp_path / "demo.ifc"
    shutil.copy(DEMO, path)
    gone = subprocess.Popen([sys.executable, "-c", "pass"])
    gone.wait()  # a real pid that is no longer alive
    dead = tmp_path / f".demo.ifc.mpar-writeback-{gone.pid}-0a1b2c3d.tmp.ifc"
    old = tmp_path / ".demo.ifc.k2j3h4.tmp.ifc"  # a plain atomic save's, 20 minutes old
    fresh = tmp_path / ".demo.ifc.fresh.tmp.ifc"  # could be a live writer's that takes no lock
    other = tmp_path / ".other.ifc.mpar-writeback-1-00000000.tmp.ifc"  # another model's
    for p in (dead, old, fresh, other):
        p.write_bytes(b"x" * 2_000_000)
    os.utime(old, (time.time() - 1200, time.time() - 1200))
    record_detection(path, DET)
    assert not dead.exists() and not old.exists()
    assert fresh.exists() and other.exists()


@pytest.mark.parametrize(
    "damage, msg",
    [
        (
            lambda t: t.replace(
                "#3=IFCDIRECTION((1.,0.,0.));", "#3=IFCDIRECTION((1.,0.,0.));\n#3=IFCDIRECTION((0.,1.,0.));"
            ),
            "#3 is defined twice",
        ),
        (lambda t: t.replace("#3=IFCDIRECTION((1.,0.,0.));\n", ""), "#3 is referred to but not in the file"),
    ],
)
def test_duplicate_ids_and_dangling_references_are_refused(tmp_path, damage, msg):
    path = tmp_path / "damaged.ifc"
    text = damage(DEMO.read_text())
    assert text != DEMO.read_text()
    path.write_text(text)
    with pytest.raises(IfcError, match=msg):
        record_detection(path, DET)
    assert path.read_text() == text
