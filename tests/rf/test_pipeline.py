"""Tests of mpar_addon.rf.pipeline: the scan path end to end, bad input, persistence, logs, BIM."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mpar_addon.errors import ConfigError, IfcError, ScanError
from mpar_addon.overlay import Overlay, Polyline, Raster, Text, draw_overlay
from mpar_addon.rf.design import DesignedElement
from mpar_addon.rf.detections import polyline_distance, sample_segment
from mpar_addon.rf.pipeline import ScanPipeline, detections_to_records, replay
from mpar_addon.rf.recording import RecordingWriter, load_recording
from mpar_addon.rf.sensor import ScannerSpec, ScannerTagDetector, SensorFrame
from mpar_addon.rf.sim_sweep import SweepSimulator
from mpar_addon.wall import WallFrame

RECT = (1550.0, 950.0, 1850.0, 1200.0)
MAP_RECT = (1400.0, 800.0, 2000.0, 1350.0)


@pytest.fixture(scope="module")
def sweep():
    sim = SweepSimulator(n_frames=70, seed=3, sweep_rect=RECT, pass_spacing_mm=80.0)
    det = ScannerTagDetector(sim.spec.tag_id)
    frames = []
    for f in sim.frames(render=True):
        frames.append((f, det.detect(f.camera_gray)))
    return sim, frames


def _pipeline(sim, **kw):
    kw.setdefault("map_rect_mm", MAP_RECT)
    return ScanPipeline(sim.rig.camera, sim.spec, sim.layout, **kw)


def _run(p, frames, with_images=False):
    out = []
    for f, corners in frames:
        cam = f.camera_gray if with_images else corners
        out.append(
            p.process(
                cam, f.sensor, f.timestamp_s, f.camera_from_wall, f.projector_from_camera, f.wall_points_px
            )
        )
    return out


def _assert_finds(dets, pipes, tol_mm=3.0):
    lines = [d for d in dets if d.kind == "line"]
    for p in pipes:
        best = min(polyline_distance(sample_segment(d.points_mm), p.centreline_2d()).mean() for d in lines)
        assert best < tol_mm, p.name


def test_end_to_end_small_sweep(sweep):
    sim, frames = sweep
    design = [
        DesignedElement("water", sim.pipes[0].points_mm),
        DesignedElement("conduit", np.array([[1560.0, 1000.0], [1840.0, 1000.0]])),
    ]
    p = _pipeline(sim, designed=design, started_utc="2024-03-01T08:00:00Z")
    results = _run(p, frames, with_images=True)  # the pipeline finds the tag itself
    fused = [r for r in results if r.fused]
    assert len(fused) >= 60
    r = fused[-1]
    assert set(r.stage_ms) >= {"tag", "chain", "fusion", "detect"}
    assert r.geometry.projector_from_image.shape == (3, 3) and r.tag_corners_px.shape == (4, 2)
    poly = r.scanner_polygon_mm(sim.spec)
    truth_centre = next(f for f, _ in frames if f.timestamp_s == r.timestamp_s).wall_from_sensor[:2, 2]
    assert np.linalg.norm(poly.mean(axis=0) - truth_centre) < 2.0
    assert results[0].scanner_polygon_mm(sim.spec) is None or results[0].fused
    _assert_finds(p.detections(), sim.pipes[:2])
    statuses = {c.status for c in p.comparisons()}
    assert "agrees" in statuses and "missing" in statuses
    ov = p.overlay()
    assert isinstance(ov, Overlay)
    kinds = {type(x) for x in ov.primitives}
    assert {Raster, Polyline, Text} <= kinds
    canvas = np.zeros((1080, 1920, 3), np.uint8)
    last = frames[-1][0]
    draw_overlay(ov, last.projector_from_camera @ last.camera_from_wall, canvas)
    assert canvas.any()
    assert p.scan_time_utc().startswith("2024-03-01T08:00:0")


def test_bad_input_is_skipped_and_fuses_nothing(sweep):
    sim, frames = sweep
    p = _pipeline(sim)
    f, corners = frames[5]
    assert p.process(corners, f.sensor, f.timestamp_s, f.camera_from_wall, f.projector_from_camera).fused
    acc = p.map.accumulators.copy()
    g, c2 = frames[6]
    bad_nan = f.sensor.image.copy()
    bad_nan[2, 3] = np.nan
    cases = [
        ("tag_not_visible", (None, g.sensor, g.timestamp_s, g.camera_from_wall)),
        (
            "tag_not_visible",
            (np.full((720, 1280), 150, np.uint8), g.sensor, g.timestamp_s, g.camera_from_wall),
        ),
        ("bad_sensor_frame", (c2, np.zeros((20, 21)), g.timestamp_s, g.camera_from_wall)),
        ("bad_sensor_frame", (c2, SensorFrame(bad_nan, g.timestamp_s), None, g.camera_from_wall)),
        (
            "bad_sensor_frame",
            (c2, SensorFrame(g.sensor.image, g.timestamp_s, np.zeros((3, 3))), None, g.camera_from_wall),
        ),
        (
            "bad_sensor_frame",
            (c2, SensorFrame(g.sensor.image, g.timestamp_s, None, 1.5), None, g.camera_from_wall),
        ),
        ("timestamp", (c2, g.sensor, f.timestamp_s, g.camera_from_wall)),  # not after the last fused
        ("timestamp", (c2, SensorFrame(g.sensor.image, float("nan")), None, g.camera_from_wall)),
        ("no_registration", (c2, g.sensor, g.timestamp_s, None)),
        ("no_registration", (c2, g.sensor, g.timestamp_s, np.zeros((3, 3)))),
        ("implausible_pose", (c2 * 1.3, g.sensor, g.timestamp_s, g.camera_from_wall)),  # tag 30 % too large
        (
            "tag_not_visible",
            (np.full((4, 2), np.nan), g.sensor, g.timestamp_s, g.camera_from_wall),
        ),  # unusable corners
    ]
    for code, args in cases:
        res = p.process(*args)
        assert (res.status, res.reason_code) == ("skipped", code), (code, res.reason)
        assert res.reason
    np.testing.assert_array_equal(p.map.accumulators, acc)
    assert p.n_fused == 1 and sum(p.skipped.values()) == len(cases)
    msg = p.process(None, g.sensor, g.timestamp_s, g.camera_from_wall).reason
    assert "530" in msg and "not visible" in msg


def test_config_errors(sweep):
    sim, _ = sweep
    with pytest.raises(ConfigError, match="also on the wall layout"):
        ScanPipeline(sim.rig.camera, ScannerSpec(tag_id=7), sim.layout)
    for kw in (
        {"fusion": "three_frame"},
        {"pose_method": "guess"},
        {"detect_every": 0},
        {"rule": "median"},
        {"started_utc": "yesterday"},
    ):
        with pytest.raises(ConfigError):
            _pipeline(sim, **kw)
    with pytest.raises(ConfigError):
        ScanPipeline("camera", sim.spec, sim.layout)
    with pytest.raises(ConfigError, match="map_rect_mm or a tag layout"):
        ScanPipeline(sim.rig.camera, sim.spec, None)


def test_save_load_continue(sweep, tmp_path):
    sim, frames = sweep
    whole = _pipeline(sim)
    _run(whole, frames)
    first = _pipeline(sim)
    _run(first, frames[:35])
    path = first.save(tmp_path / "scan.rfmap.npz")
    again = ScanPipeline.load(path, sim.rig.camera, sim.layout)
    assert again.n_fused == first.n_fused and again.rule == "mean"
    np.testing.assert_array_equal(again.map.accumulators, first.map.accumulators)
    _run(again, frames[35:])
    np.testing.assert_allclose(again.map.accumulators, whole.map.accumulators, rtol=1e-5, atol=1e-5)
    assert [d.to_dict() for d in again.detections()] == [d.to_dict() for d in whole.detections()]
    with pytest.raises(ConfigError):
        ScanPipeline.load(path, sim.rig.camera, sim.layout, mm_per_px=2.0)
    (tmp_path / "bad.npz").write_bytes(b"garbage")
    with pytest.raises(ScanError, match="corrupt"):
        ScanPipeline.load(tmp_path / "bad.npz", sim.rig.camera, sim.layout)


def test_logs_are_deterministic(sweep, tmp_path):
    sim, frames = sweep
    outs = []
    for run in ("a", "b"):
        p = _pipeline(sim, started_utc="2024-03-01T08:00:00Z")
        _run(p, frames)
        d = tmp_path / run
        p.write_log(d / "scan.json", "map.png")
        p.write_log(d / "scan.csv")
        p.save(d / "scan.npz")
        outs.append([(d / n).read_bytes() for n in ("scan.json", "scan.csv", "scan.npz")])
    assert outs[0] == outs[1]
    log = json.loads((tmp_path / "a" / "scan.json").read_text())
    assert (
        log["format"] == "mpar-rf-scan-log"
        and log["sensor"] == sim.spec.name
        and log["map"]["image"] == "map.png"
    )
    assert log["frames"]["fused"] >= 60 and len(log["detections"]) >= 2
    csv_lines = (tmp_path / "a" / "scan.csv").read_text().splitlines()
    assert csv_lines[0].startswith("id,kind,x0_mm") and len(csv_lines) == len(log["detections"]) + 1
    with pytest.raises(ConfigError):
        p.write_log(tmp_path / "scan.txt")


def _record(sim, frames, path):
    """A recording of the sweep: tag corners and registration per camera frame, no images."""
    with RecordingWriter(path, sim.spec, sim.rig.camera, "2024-03-01T08:00:00Z") as w:
        for f, corners in frames:
            w.add_camera(
                f.timestamp_s,
                None,
                corners,
                corners is not None,
                f.camera_from_wall,
                f.projector_from_camera,
                f.wall_points_px,
            )
            w.add_sensor(f.sensor)


def test_replay_helper_and_summary(sweep, tmp_path):
    sim, frames = sweep
    _record(sim, frames, tmp_path / "rec")
    p = replay(load_recording(tmp_path / "rec"), map_rect_mm=MAP_RECT)
    lines = p.summary()
    assert lines[0].startswith("RF scan (") and "frames fused" in lines[0]
    assert sum(" line from " in x for x in lines) >= 2 and p.started_utc == "2024-03-01T08:00:00Z"


def test_recording_replay_gives_the_same_result(sweep, tmp_path):
    sim, frames = sweep
    _record(sim, frames, tmp_path / "rec")
    direct = _pipeline(sim)
    _run(direct, frames)
    logs = []
    for _ in range(2):
        rec = load_recording(tmp_path / "rec")
        p = _pipeline(sim, started_utc=rec.started_utc)
        for sf, cam in rec.pairs():
            p.process(
                cam.scanner_tag_px if cam else None,
                sf,
                None,
                cam.camera_from_wall if cam else None,
                cam.projector_from_camera if cam else None,
                cam.wall_points_px if cam else None,
            )
        logs.append(json.dumps(p.log_dict()))
    assert logs[0] == logs[1]
    assert [d["points_mm"] for d in json.loads(logs[0])["detections"]] == [
        d.to_dict()["points_mm"] for d in direct.detections()
    ]


def _tiny_model(path, schema="IFC4"):
    import ifcopenshell
    import ifcopenshell.api

    f = ifcopenshell.file(schema=schema)
    project = ifcopenshell.api.run("root.create_entity", f, ifc_class="IfcProject", name="P")
    ifcopenshell.api.run("unit.assign_unit", f)
    ctx = ifcopenshell.api.run("context.add_context", f, context_type="Model")
    ifcopenshell.api.run(
        "context.add_context",
        f,
        context_type="Model",
        context_identifier="Body",
        target_view="MODEL_VIEW",
        parent=ctx,
    )
    site = ifcopenshell.api.run("root.create_entity", f, ifc_class="IfcSite", name="S")
    storey = ifcopenshell.api.run("root.create_entity", f, ifc_class="IfcBuildingStorey", name="L0")
    ifcopenshell.api.run("aggregate.assign_object", f, products=[site], relating_object=project)
    ifcopenshell.api.run("aggregate.assign_object", f, products=[storey], relating_object=site)
    f.write(str(path))
    return path


def test_bim_save(sweep, tmp_path):
    import ifcopenshell
    import ifcopenshell.util.element as ue

    sim, frames = sweep
    p = _pipeline(
        sim,
        designed=[DesignedElement("water", sim.pipes[0].points_mm, guid="abc")],
        started_utc="2024-03-01T08:00:00Z",
    )
    _run(p, frames)
    wall = WallFrame.vertical([1.0, 2.0, 0.0], [0.0, -1.0])
    model = _tiny_model(tmp_path / "in.ifc")
    records = p.bim_save(model, tmp_path / "out.ifc", wall, log_path=tmp_path / "out.json")
    assert (tmp_path / "out_rfmap.png").is_file() and (tmp_path / "out.json").is_file()
    lines = [r for r in records if r["kind"] == "line"]
    assert len(lines) >= 2 and all(r["global_id"] for r in lines)
    f = ifcopenshell.open(str(tmp_path / "out.ifc"))
    pipes = f.by_type("IfcPipeSegment")
    assert len(pipes) == len(lines)
    el = f.by_guid(lines[0]["global_id"])
    psets = ue.get_psets(el)
    assert psets["MPAR_Detection"]["Source"] == sim.spec.name
    assert psets["MPAR_Detection"]["DetectedAt"].startswith("2024-03-01T08:00:0")
    assert 0 < psets["MPAR_Detection"]["Confidence"] <= 1
    assert psets["MPAR_RFScan"]["FusedMapImage"] == "out_rfmap.png" and psets["MPAR_RFScan"]["Status"] in (
        "agrees",
        "unexpected",
    )
    water = next(r for r in records if r["psets"]["MPAR_RFScan"]["DesignedElement"] == "water")
    assert water["designed_guid"] == "abc" and water["ifc_class"] == "IfcPipeSegment"
    # the axis lies at the pipe's centre: the measured near-surface depth plus the radius
    d0 = p.detections()[0]
    assert np.isfinite(d0.radius_mm) and d0.radius_mm >= 3.0
    np.testing.assert_allclose(
        wall.to_wall_mm(np.asarray(records[0]["axis_world_m"]))[:, 2],
        -(d0.depth_mm + d0.radius_mm),
        atol=0.01,
    )
    rf = ue.get_psets(f.by_guid(records[0]["global_id"]))["MPAR_RFScan"]
    assert rf["AxisDepthMm"] == pytest.approx(d0.depth_mm + d0.radius_mm, abs=0.01)
    assert rf["DepthMm"] == pytest.approx(d0.depth_mm, abs=0.01)
    assert (
        rf["AxisDepthSigmaMm"] == pytest.approx(d0.center_depth_sigma_mm, abs=0.01)
        and rf["AxisDepthSigmaMm"] > 0
    )
    log = json.loads((tmp_path / "out.json").read_text())
    assert log["map"]["image"] == "out_rfmap.png"


def test_bim_save_failure_leaves_the_model_alone(sweep, tmp_path, monkeypatch):
    from mpar_addon.bim import writeback as ifc_writeback

    sim, frames = sweep
    p = _pipeline(sim)
    _run(p, frames[:40])
    wall = WallFrame.vertical([0.0, 0.0, 0.0], [0.0, -1.0])
    model = _tiny_model(tmp_path / "in.ifc")
    (tmp_path / "out.ifc").write_text("previous model\n")

    def broken_write(self, path):
        with open(path, "w") as fh:
            fh.write("ISO-10303-21; half")
        raise OSError("disk full")

    import ifcopenshell

    monkeypatch.setattr(ifcopenshell.file, "write", broken_write)
    with pytest.raises(IfcError):
        p.bim_save(model, tmp_path / "out.ifc", wall)
    assert (tmp_path / "out.ifc").read_text() == "previous model\n"
    assert not [x for x in tmp_path.iterdir() if x.name.startswith(".")]
    monkeypatch.undo()
    with pytest.raises(IfcError):
        p.bim_save(tmp_path / "missing.ifc", tmp_path / "out2.ifc", wall)
    assert not (tmp_path / "out2.ifc").exists()
    assert ifc_writeback.DETECTION_PSET == "MPAR_Detection"


def test_records_without_scan_time():
    from mpar_addon.rf.design import Comparison
    from mpar_addon.rf.detections import Detection

    d = Detection("point", np.array([[100.0, 200.0]]), float("nan"), 0.5, 7.0, 15.0, "none", "P1")
    (rec,) = detections_to_records(
        [Comparison("unexpected", d, None)], WallFrame.vertical([0, 0, 0], [0, -1]), "s", None, None, 3.25
    )
    assert (
        rec["ifc_class"] == "IfcBuildingElementProxy"
        and rec["psets"]["MPAR_RFScan"]["ScanTime"] == "t=3.250 s (session clock)"
    )
    assert rec["psets"]["MPAR_RFScan"]["DepthMm"] is None


def test_two_frame_fusion_runs(sweep, tmp_path):
    sim, frames = sweep
    p = _pipeline(sim, fusion="two_frame", detect_every=1000)
    results = _run(p, frames)
    assert sum(r.fused for r in results) >= 60 and p.two_frame.n_advances >= 60
    _assert_finds(p.detections(), sim.pipes[:1], tol_mm=5.0)
    path = p.save(tmp_path / "tf.npz")
    q = ScanPipeline.load(path, sim.rig.camera, sim.layout, fusion="two_frame")
    f, c = frames[-1]
    q.process(
        c,
        SensorFrame(f.sensor.image, 100.0, f.sensor.depth_mm),
        None,
        f.camera_from_wall,
        f.projector_from_camera,
    )
    assert q.two_frame.value().max() > 0
    assert p.projector_size == (1920, 1080)
    assert (
        p.process(c, SensorFrame(f.sensor.image, 101.0), None, f.camera_from_wall, None).reason_code
        == "no_registration"
    )
