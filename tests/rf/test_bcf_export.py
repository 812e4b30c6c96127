"""Tests of mpar_addon.rf.bcf_export: scan-versus-design disagreements as BCF topics, read back
with IfcOpenShell's BCF library."""

from __future__ import annotations

import tempfile
from pathlib import Path

import bcf.bcfxml
import cv2
import numpy as np
import pytest
from bcf.v2.bcfxml import BcfXml

from mpar_addon.errors import ConfigError, GeometryError, ScanError
from mpar_addon.rf.bcf_export import (
    DEFAULT_EYE_DISTANCE_MM,
    disagreements,
    export_pipeline_bcf,
    guids_from_records,
    is_ifc_guid,
    viewpoint_camera,
    write_bcf,
)
from mpar_addon.rf.design import DesignedElement, compare_with_design
from mpar_addon.rf.detections import Detection
from mpar_addon.wall import WallFrame

WALL = WallFrame.vertical([1.0, 2.0, 0.0], [0.0, -1.0])  # x = world X, y = world Z, room at -Y
EYE = np.array([200.0, 1600.0, 1500.0])


def _comparisons():
    det_ok = Detection("line", np.array([[0.0, 100.0], [400.0, 102.0]]), 30.0, 0.9, 10, 20, id="L1")
    det_off = Detection("line", np.array([[200.0, 0.0], [200.0, 300.0]]), 50.0, 0.8, 9, 20, id="L2")
    det_new = Detection("line", np.array([[0.0, 300.0], [300.0, 0.0]]), 40.0, 0.7, 8, 20, id="L3")
    design = [
        DesignedElement("water", np.array([[-50.0, 100.0, -28.0], [500.0, 101.0, -28.0]]), guid="0water0000000000000000"),
        DesignedElement("heating", np.array([[240.0, -50.0, -45.0], [240.0, 350.0, -45.0]]), guid="0heat00000000000000000"),
        DesignedElement("gone", np.array([[0.0, 200.0, -60.0], [400.0, 200.0, -60.0]]), guid="0gone00000000000000000"),
        DesignedElement("elsewhere", np.array([[5000.0, 0.0], [5400.0, 0.0]]), guid="0else00000000000000000"),
    ]  # fmt: skip
    scanned = lambda p: (p[:, 0] >= 0) & (p[:, 0] <= 400) & (p[:, 1] >= 0) & (p[:, 1] <= 300)  # noqa: E731
    return compare_with_design([det_ok, det_off, det_new], design, scanned)


def _read(path: Path, version: str = "2.1") -> dict:
    """title -> (labels, description, camera, selected guids, snapshot image) as read by the
    library, through its version-agnostic loader (the one Bonsai's BCF panel opens files with)."""
    out = {}
    with bcf.bcfxml.load(path) as project:
        assert project.version.version_id == version
        for handler in project.topics.values():
            (vi,) = handler.viewpoints.values()
            cam = vi.visualization_info.perspective_camera
            img = (
                cv2.imdecode(np.frombuffer(vi.snapshot, np.uint8), cv2.IMREAD_COLOR) if vi.snapshot else None
            )
            out[handler.topic.title] = {
                "guid": handler.guid,
                "labels": list(handler.topic.labels.label if version == "3.0" else handler.topic.labels),
                "description": handler.topic.description,
                "position": np.array(
                    [cam.camera_view_point.x, cam.camera_view_point.y, cam.camera_view_point.z]
                ),
                "direction": np.array(
                    [cam.camera_direction.x, cam.camera_direction.y, cam.camera_direction.z]
                ),
                "up": np.array([cam.camera_up_vector.x, cam.camera_up_vector.y, cam.camera_up_vector.z]),
                "fov": cam.field_of_view,
                "selected": vi.get_selected_guids() or [],
                "snapshot": img,
                "model": (
                    (handler.header.files.file if version == "3.0" else handler.header.file)[0].filename
                    if handler.header
                    else None
                ),
            }
    return out


@pytest.mark.parametrize("version", ["2.1", "3.0"])
def test_topics_read_back(tmp_path, version):
    path = tmp_path / "issues.bcf"
    written = write_bcf(
        path, _comparisons(), WALL, eye_wall_mm=EYE, detection_guids={"L2": "0scanL2000000000000000"},
        model_path="model.ifc", scan_time_utc="2024-03-01T08:00:00Z", version=version,
    )  # fmt: skip
    assert [d.status for d in written] == ["offset", "unexpected", "missing"]
    topics = _read(path, version)
    assert sorted(topics) == [
        "Missing: gone",
        "Offset: heating, 40 mm from its design",
        "Unexpected: a 424 mm run at depth 40 mm (L3)",
    ]
    off = topics["Offset: heating, 40 mm from its design"]
    assert off["labels"] == ["offset", "MPAR scan"]
    assert off["selected"] == ["0heat00000000000000000", "0scanL2000000000000000"]
    assert "5 mm deeper than designed" in off["description"]
    assert topics["Missing: gone"]["selected"] == ["0gone00000000000000000"]
    assert topics["Unexpected: a 424 mm run at depth 40 mm (L3)"]["selected"] == []
    assert off["model"] == "model.ifc"
    # the camera: at the observer's eye (world m), looking at the disagreement at its depth
    eye_world = WALL.to_world_m(EYE[None])[0]
    for title, t in topics.items():
        np.testing.assert_allclose(t["position"], eye_world, atol=1e-9)
        assert np.linalg.norm(t["direction"]) == pytest.approx(1.0) and abs(t["direction"] @ t["up"]) < 1e-9
        # up the wall (no roll: the camera's right is horizontal); BCF 2.1's range of view angle
        assert t["up"][2] > 0.5 and abs(np.cross(t["direction"], t["up"])[2]) < 1e-9 and 45 <= t["fov"] <= 60
        img = t["snapshot"]
        assert img is not None and img.shape == (480, 640, 3), title
    d_off = next(d for d in written if d.status == "offset")
    target_world = WALL.to_world_m(d_off.target_mm[None])[0]
    ray = target_world - eye_world
    np.testing.assert_allclose(off["direction"], ray / np.linalg.norm(ray), atol=1e-9)
    assert d_off.target_mm[2] == pytest.approx(-50.0)  # the detection's depth behind the face
    # the same disagreements give the same topics again (a BCF tool updates them)
    again = tmp_path / "again.bcf"
    write_bcf(again, _comparisons(), WALL, eye_wall_mm=EYE, version=version)
    assert {t["guid"] for t in _read(again, version).values()} == {t["guid"] for t in topics.values()}
    if version == "3.0":  # the extensions declare what the topics use
        with bcf.bcfxml.load(path) as project:
            ext = project.extensions
            assert ext.topic_types.topic_type == ["Issue"] and "missing" in ext.topic_labels.topic_label
            (t,) = [h for h in project.topics.values() if h.topic.title.startswith("Missing")]
            (vi,) = t.viewpoints.values()
            assert vi.visualization_info.perspective_camera.aspect_ratio == pytest.approx(4 / 3)


def test_default_eye_and_no_overlay(tmp_path):
    path = tmp_path / "sub" / "dir" / "issues.bcfzip"  # missing folders are made
    written = write_bcf(path, _comparisons(), WALL)
    topics = _read(path)
    for d in written:
        t = next(t for t in topics.values() if t["labels"][0] == d.status)
        eye = WALL.to_wall_mm(t["position"][None])[0]
        np.testing.assert_allclose(eye, [d.target_mm[0], d.target_mm[1], DEFAULT_EYE_DISTANCE_MM], atol=1e-6)
        # straight at the wall: the view direction is the wall's inward normal
        np.testing.assert_allclose(t["direction"], -WALL.normal, atol=1e-9)
    assert write_bcf(tmp_path / "none.bcf", [c for c in _comparisons() if c.status == "agrees"], WALL) == []
    with bcf.bcfxml.load(tmp_path / "none.bcf") as project:
        assert project.topics == {}


def test_snapshot_shows_the_region(tmp_path):
    from mpar_addon.overlay import Overlay, Polyline

    comps = _comparisons()
    (missing,) = [d for d in disagreements(comps) if d.status == "missing"]
    x0, y0, x1, y1 = missing.region_mm()
    assert x0 < 0 and x1 > 400 and (x1 - x0) / (y1 - y0) == pytest.approx(4 / 3)
    ov = Overlay([Polyline(np.array([[0.0, 200.0], [400.0, 200.0]]), (255, 0, 0), 8.0)])
    write_bcf(tmp_path / "a.bcf", comps, WALL, overlay=ov)
    img = _read(tmp_path / "a.bcf")["Missing: gone"]["snapshot"]
    blue = (img[..., 0] > 200) & (img[..., 1] < 80) & (img[..., 2] < 80)
    ys, xs = np.nonzero(blue)
    assert blue.sum() > 500  # the overlay's line is drawn ...
    s = 640 / (x1 - x0)  # ... at its place in the region
    assert abs(np.median(ys) - s * (y1 - 200.0)) < 3 and abs(xs.min() - s * (0.0 - x0)) < 6
    yellow = (img[..., 1] > 200) & (img[..., 2] > 200) & (img[..., 0] < 60)
    assert yellow.sum() > 200  # the topic's items framed


def test_only_real_globalids_are_selected(tmp_path):
    assert is_ifc_guid("0heat00000000000000000") and is_ifc_guid("3cUkl32yn9qRSPvBJVyW$_")
    assert not is_ifc_guid("design-water") and not is_ifc_guid(None) and not is_ifc_guid("0" * 23)
    el = DesignedElement("conduit", np.array([[0.0, 0.0, -30.0], [400.0, 0.0, -30.0]]), guid="design-conduit")
    (d,) = write_bcf(tmp_path / "a.bcf", compare_with_design([], [el]), WALL)
    assert d.guids == ()
    (t,) = _read(tmp_path / "a.bcf").values()
    assert t["selected"] == [] and "GlobalId design-conduit" in t["description"]


def test_viewpoint_camera_checks():
    with pytest.raises(GeometryError, match="in front of the wall"):
        viewpoint_camera(WALL, [0.0, 0.0, -100.0], [0.0, 0.0, -30.0])
    with pytest.raises(GeometryError, match="3-vectors"):
        viewpoint_camera(WALL, [0.0, 0.0], [0.0, 0.0, -30.0])
    _, direction, up, fov = viewpoint_camera(WALL, [0.0, 3000.0, 10.0], [0.0, 0.0, -30.0], fov_deg=90.0)
    assert fov == 60.0 and abs(direction @ up) < 1e-9


def test_bad_targets_write_nothing(tmp_path, monkeypatch):
    comps = _comparisons()
    (tmp_path / "file").write_text("x")
    with pytest.raises(ScanError, match="cannot be made: .*file is a file") as e:
        write_bcf(tmp_path / "file" / "issues.bcf", comps, WALL)
    assert "\n" not in str(e.value) and "Traceback" not in str(e.value)
    with pytest.raises(ConfigError, match="must end in .bcf"):
        write_bcf(tmp_path / "issues.txt", comps, WALL)
    with pytest.raises(ConfigError, match="BCF version must be 2.1 or 3.0, got '2.0'"):
        write_bcf(tmp_path / "issues.bcf", comps, WALL, version="2.0")
    (tmp_path / "d.bcf").mkdir()
    with pytest.raises(ScanError, match="is a folder"):
        write_bcf(tmp_path / "d.bcf", comps, WALL)
    # a folder the process may not write to (root may write anywhere, so os.access is told so)
    ro = tmp_path / "ro"
    ro.mkdir()
    real_access = __import__("os").access
    monkeypatch.setattr("os.access", lambda p, m: False if Path(p) == ro else real_access(p, m))
    with pytest.raises(ScanError, match=f"BCF target folder {ro} is not writable"):
        write_bcf(ro / "issues.bcf", comps, WALL)
    monkeypatch.undo()
    assert list(ro.iterdir()) == []
    # the folder refuses the file when it is made: the previous file stays, no temporary is left
    (ro / "issues.bcf").write_bytes(b"previous")

    def refuse(*a, **k):
        raise PermissionError(13, "Permission denied")

    monkeypatch.setattr(tempfile, "mkstemp", refuse)
    with pytest.raises(ScanError, match="cannot be written: Permission denied"):
        write_bcf(ro / "issues.bcf", comps, WALL)
    monkeypatch.undo()
    # a failure half-way through writing the zip: same
    real_save = BcfXml.save

    def half(self, filename=None, keep_open=False):
        Path(filename).write_bytes(b"PK\x03\x04 half a zip")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(BcfXml, "save", half)
    with pytest.raises(ScanError, match="No space left on device"):
        write_bcf(ro / "issues.bcf", comps, WALL)
    monkeypatch.setattr(BcfXml, "save", real_save)
    assert (ro / "issues.bcf").read_bytes() == b"previous" and [p.name for p in ro.iterdir()] == [
        "issues.bcf"
    ]


def test_pipeline_scan_to_bcf(tmp_path):
    """A simulated sweep against a design with one pipe displaced and one never built."""
    from mpar_addon.rf.pipeline import ScanPipeline
    from mpar_addon.rf.sensor import ScannerTagDetector
    from mpar_addon.rf.sim_sweep import SweepSimulator

    sim = SweepSimulator(
        n_frames=70, seed=3, sweep_rect=(1550.0, 950.0, 1850.0, 1200.0), pass_spacing_mm=80.0
    )
    water, heating = sim.pipes[0], sim.pipes[1]
    design = [
        DesignedElement("water", water.points_mm, guid="0water0000000000000000"),
        DesignedElement("heating", heating.points_mm + [45.0, 0.0, 0.0], guid="0heat00000000000000000"),
        DesignedElement("conduit", np.array([[1560.0, 1000.0, -30.0], [1840.0, 1000.0, -30.0]]), guid="0cond00000000000000000"),
    ]  # fmt: skip
    p = ScanPipeline(
        sim.rig.camera, sim.spec, sim.layout, map_rect_mm=(1400.0, 800.0, 2000.0, 1350.0),
        designed=design, started_utc="2024-03-01T08:00:00Z",
    )  # fmt: skip
    det = ScannerTagDetector(sim.spec.tag_id)
    for f in sim.frames(render=True):
        p.process(det.detect(f.camera_gray), f.sensor, f.timestamp_s, f.camera_from_wall, f.projector_from_camera,
                  f.wall_points_px)  # fmt: skip
    # the detections written into a model first: their GlobalIds are selected too
    import ifcopenshell

    from tests.rf.test_pipeline import _tiny_model

    records = p.bim_save(_tiny_model(tmp_path / "in.ifc"), tmp_path / "out.ifc", WALL)
    guids = guids_from_records(records)
    assert len(guids) >= 2
    written = export_pipeline_bcf(
        p, tmp_path / "scan.bcf", WALL, eye_wall_mm=[1700.0, 1600.0, 1500.0], detection_guids=guids,
        model_path=str(tmp_path / "out.ifc"),
    )  # fmt: skip
    assert sorted(d.status for d in written) == ["missing", "offset"]
    topics = _read(tmp_path / "scan.bcf")
    off = next(t for t in topics.values() if t["labels"][0] == "offset")
    (det_id,) = [c.detection.id for c in p.comparisons() if c.status == "offset"]
    assert off["selected"] == ["0heat00000000000000000", guids[det_id]]
    model = ifcopenshell.open(str(tmp_path / "out.ifc"))
    assert model.by_guid(guids[det_id]).is_a("IfcPipeSegment")
    assert next(t for t in topics.values() if t["labels"][0] == "missing")["selected"] == [
        "0cond00000000000000000"
    ]
    img = off["snapshot"]
    assert img.std() > 10  # the fused map and the detections, not an empty frame
    with bcf.bcfxml.load(tmp_path / "scan.bcf") as project:
        assert project.project.name == f"MPAR RF scan ({sim.spec.name})"
        assert all(str(h.topic.creation_date).startswith("2024-03-01T08:00") for h in project.topics.values())
