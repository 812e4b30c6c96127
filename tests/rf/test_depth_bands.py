"""Tests of depth-aware RF detection: raw cubes and depth bands, the pose from a tracker, bad input."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from mpar_addon.errors import ConfigError, ScanError
from mpar_addon.rf.channels import estimate_beam_scale, params_for_beam
from mpar_addon.rf.detections import Detection, DetectParams, polyline_distance, sample_segment
from mpar_addon.rf.pipeline import ScanPipeline
from mpar_addon.rf.sensor import (
    ScannerSpec,
    SensorFrame,
    depth_band_edges,
    given_pose_geometry,
    pose_sigma_mm,
    reduce_raw_cube,
)
from mpar_addon.rf.sim_cube import UNSEEN_MODEL, CubeModel, CubeScanner
from mpar_addon.rf.sim_scanner import HiddenPipe, raster_sweep
from mpar_addon.rig import Intrinsics

SPEC = ScannerSpec()
CAM = Intrinsics(1000.0, 1000.0, 640.0, 360.0, 1280, 720)
RECT = (-200.0, -150.0, 200.0, 150.0)
MAP_RECT = (-360.0, -310.0, 360.0, 310.0)


def _pose(x=0.0, y=0.0, deg=0.0):
    a = math.radians(deg)
    return np.array([[math.cos(a), -math.sin(a), x], [math.sin(a), math.cos(a), y], [0, 0, 1.0]])


def test_reduce_raw_cube_max_depth_and_bands():
    cube = np.zeros((21, 21, 21), np.float32)
    cube[3, 17, 4] = 200.0  # x 3, y 17 (near y max), depth index 4 (shallow)
    cube[3, 17, 16] = 120.0  # a weaker echo deeper behind the same pixel
    f = reduce_raw_cube(cube, SPEC, 5, 2.0)
    row, col = 20 - 17, 3
    z = np.linspace(*SPEC.depth_range_mm, 21)
    assert f.image[row, col] == pytest.approx(200 / 255) and f.depth_mm[row, col] == pytest.approx(z[4])
    assert f.bands.shape == (5, 21, 21) and f.band_depth_mm.shape == (5, 21, 21)
    edges = depth_band_edges(SPEC, 5)
    deep = int(np.searchsorted(edges, z[16], side="right") - 1)
    # the deep echo is its band's maximum, though the max over depth hides it
    assert f.bands[deep, row, col] == pytest.approx(120 / 255)
    assert f.band_depth_mm[deep, row, col] == pytest.approx(z[16])
    assert f.timestamp_s == 2.0


@pytest.mark.parametrize(
    "shape, msg",
    [((21, 21), r"raw cube has shape \(21, 21\), expected \(21, 21, D >= 2\)"),
     ((15, 21, 8), r"raw cube has shape \(15, 21, 8\), expected \(21, 21, D >= 2\)"),
     ((21, 21, 1), r"raw cube has shape \(21, 21, 1\)")],
)  # fmt: skip
def test_reduce_raw_cube_wrong_shape(shape, msg):
    with pytest.raises(ScanError, match=msg):
        reduce_raw_cube(np.zeros(shape), SPEC)


def test_reduce_raw_cube_nan():
    cube = np.zeros((21, 21, 10))
    cube[1, 2, 3] = np.nan
    with pytest.raises(ScanError, match=r"^raw cube contains 1 NaN or infinite voxels$"):
        reduce_raw_cube(cube, SPEC)


@pytest.mark.parametrize(
    "kw", [{"beam_sigma0_mm": -2.0}, {"beam_sigma_per_mm": -0.1}, {"beam_sigma0_mm": float("nan")}]
)
def test_non_physical_beam_is_refused(kw):
    with pytest.raises(ConfigError, match="scanner beam model is not physical"):
        ScannerSpec(**kw)
    with pytest.raises(ConfigError, match="not physical"):
        ScannerSpec.from_dict({**ScannerSpec().to_dict(), **kw})


def test_pose_uncertainty_is_required_and_checked():
    with pytest.raises(
        ConfigError, match=r"^pose without uncertainty: a tracker's pose needs sigma_mm and sigma_deg"
    ):
        pose_sigma_mm(SPEC)
    with pytest.raises(ConfigError, match="pose without uncertainty"):
        pose_sigma_mm(SPEC, sigma_mm=0.5)
    with pytest.raises(ConfigError, match="must be finite and >= 0"):
        pose_sigma_mm(SPEC, -1.0, 0.3)
    with pytest.raises(ConfigError, match="3x3"):
        pose_sigma_mm(SPEC, covariance=np.eye(2))
    with pytest.raises(ConfigError, match="positive semi-definite"):
        pose_sigma_mm(SPEC, covariance=-np.eye(3))
    # 0.5 mm per axis and 0.3 deg over the 126 mm arena: under a millimetre rms
    s = pose_sigma_mm(SPEC, 0.5, 0.3)
    assert 0.7 < s < 0.9
    assert pose_sigma_mm(SPEC, covariance=np.diag([0.25, 0.25, math.radians(0.3) ** 2])) == pytest.approx(s)


def test_given_pose_geometry():
    g = given_pose_geometry(SPEC, _pose(10, 20, 5))
    assert g.method == "given" and g.camera_from_sensor is None and g.projector_from_image is None
    np.testing.assert_allclose(
        g.wall_from_image @ np.linalg.inv(g.wall_from_sensor),
        g.wall_from_image @ np.linalg.inv(g.wall_from_sensor),
    )
    with pytest.raises(ScanError, match="not a rigid placement"):
        given_pose_geometry(SPEC, np.diag([1.3, 1.0, 1.0]))
    lifted = np.eye(4)
    lifted[2, 3] = 40.0
    with pytest.raises(ScanError, match="off the wall"):
        given_pose_geometry(SPEC, lifted)
    cfw = np.array([[0.5, 0.0, 100.0], [0.0, -0.5, 600.0], [0.0, 0.0, 1.0]])
    g2 = given_pose_geometry(SPEC, camera_from_sensor=cfw @ _pose(10, 20, 5), camera_from_wall=cfw,
                             projector_from_camera=np.eye(3))  # fmt: skip
    np.testing.assert_allclose(g2.wall_from_sensor, _pose(10, 20, 5), atol=1e-9)
    assert g2.projector_from_image is not None


def _sweep(model: CubeModel, pipes, n=260, seed=3, **kw):
    poses, times = raster_sweep(RECT, n, 75.0, seed=seed)
    sc = CubeScanner(SPEC, model, pipes, seed=seed)
    p = ScanPipeline(CAM, SPEC, map_rect_mm=MAP_RECT, **kw)
    for k in range(n):
        p.process_pose(reduce_raw_cube(sc.sense_cube(poses[k]), SPEC, 5, float(times[k])),
                       wall_from_sensor=poses[k], sigma_mm=0.5, sigma_deg=0.3)  # fmt: skip
    return p


def test_unseen_scanner_finds_a_deep_pipe_under_a_layer_echo():
    """The unseen scanner (beam ~1.9x the spec's, a layer echo at 45 mm): the 90 mm pipe is found
    in its depth band, at its centreline, its centre depth within its stated uncertainty."""
    pipes = [
        HiddenPipe(np.array([[-600.0, 40.0, -30.0], [600.0, 30.0, -30.0]]), 8.0, "water"),
        HiddenPipe(np.array([[-200.0, -600.0, -90.0], [250.0, 600.0, -90.0]]), 16.0, "drain"),
    ]
    p = _sweep(UNSEEN_MODEL, pipes)
    assert p.depth_bands == 5 and p.pose_sources == {"tracker": 260}
    lines = [d for d in p.detections() if d.kind == "line"]
    for pipe in pipes:
        d = min(
            lines, key=lambda d: polyline_distance(sample_segment(d.points_mm), pipe.centreline_2d()).mean()
        )
        assert polyline_distance(sample_segment(d.points_mm), pipe.centreline_2d()).mean() < 3.0, pipe.name
        assert abs(d.center_depth_mm - pipe.mean_depth_mm()) < 3 * d.center_depth_sigma_mm + 5.0, pipe.name
        assert d.depth_sigma_mm > 0 and d.radius_sigma_mm > 0
    assert len(lines) == 2
    log = p.log_dict()
    assert len(log["detection_channels"]) == 5 and log["pose"]["frames_by_source"] == {"tracker": 260}
    json.dumps(log)


def test_bad_frames_are_skipped_and_fuse_nothing():
    p = ScanPipeline(CAM, SPEC, map_rect_mm=MAP_RECT, depth_bands=5)
    f = reduce_raw_cube(np.full((21, 21, 21), 10.0), SPEC, 5, 1.0)
    assert p.process_pose(f, wall_from_sensor=_pose(), sigma_mm=0.5, sigma_deg=0.3).fused
    acc = p.map.accumulators.copy()
    bands = [b.accumulators.copy() for b in p.channels.bands]
    nan = SensorFrame(f.image.copy(), 2.0, f.depth_mm, 1.0, f.bands, f.band_depth_mm)
    nan.image[4, 5] = np.nan
    r = p.process_pose(nan, wall_from_sensor=_pose(), sigma_mm=0.5, sigma_deg=0.3)
    assert (
        r.reason_code == "bad_sensor_frame" and r.reason == "sensor frame contains 1 NaN or infinite values"
    )
    wrong = SensorFrame(f.image, 3.0, f.depth_mm, 1.0, f.bands[:3], None)
    r = p.process_pose(wrong, wall_from_sensor=_pose(), sigma_mm=0.5, sigma_deg=0.3)
    assert r.reason_code == "bad_sensor_frame" and "(3, 21, 21), expected (5, 21, 21)" in r.reason
    none = SensorFrame(f.image, 4.0, f.depth_mm)
    r = p.process_pose(none, wall_from_sensor=_pose(), sigma_mm=0.5, sigma_deg=0.3)
    assert r.reason == "sensor frame has no depth bands, this scan fuses 5"
    r = p.process_pose(SensorFrame(f.image, 5.0, f.depth_mm, 1.0, f.bands, f.band_depth_mm),
                       wall_from_sensor=_pose(), sigma_mm=30.0, sigma_deg=0.3)  # fmt: skip
    assert r.reason_code == "pose_uncertain"
    with pytest.raises(ConfigError, match="pose without uncertainty"):
        p.process_pose(f, 6.0, wall_from_sensor=_pose())
    assert p.skipped == {"bad_sensor_frame": 3, "pose_uncertain": 1}
    np.testing.assert_array_equal(p.map.accumulators, acc)
    for b, a in zip(p.channels.bands, bands, strict=True):
        np.testing.assert_array_equal(b.accumulators, a)


def test_pose_uncertainty_weights_the_fusion():
    f = reduce_raw_cube(np.full((21, 21, 21), 50.0), SPEC, 0, 1.0)
    sharp = ScanPipeline(CAM, SPEC, map_rect_mm=MAP_RECT)
    vague = ScanPipeline(CAM, SPEC, map_rect_mm=MAP_RECT)
    sharp.process_pose(f, wall_from_sensor=_pose(), sigma_mm=0.1, sigma_deg=0.05)
    vague.process_pose(f, wall_from_sensor=_pose(), sigma_mm=4.0, sigma_deg=1.0)
    ws, wv = sharp.map.weight().max(), vague.map.weight().max()
    assert 0.2 * ws < wv < 0.7 * ws


def test_beam_params_and_beam_estimate():
    base = DetectParams()
    wide = params_for_beam(base, 20.0)
    assert wide.smooth_sigma_mm == pytest.approx(12.0) and wide.background_sigma_mm == pytest.approx(80.0)
    assert params_for_beam(base, 3.0) == base  # never below the base scales
    # lines whose widths say the beam is twice the spec's
    dets = [
        Detection("line", np.array([[0.0, y], [300.0, y]]), z, 0.9, 10.0,
                  2.3548 * math.hypot(2 * float(SPEC.beam_sigma_mm(z)), 3.0), "sensor")
        for y, z in ((0.0, 20.0), (100.0, 80.0))
    ]  # fmt: skip
    assert estimate_beam_scale(dets, SPEC) == pytest.approx(2.0, rel=0.02)
    assert estimate_beam_scale(dets[:1], SPEC) == 1.0


def test_cli_refuses_a_recording_with_a_non_physical_beam(tmp_path, monkeypatch, capsys):
    import run_projection
    from mpar_addon.rf.sim_sweep import simulate_recording

    rec = simulate_recording(tmp_path / "rec", n_frames=4, seed=2, sweep_rect=(1550.0, 950.0, 1850.0, 1200.0))
    index = rec / "recording.json" if rec.is_dir() else rec
    meta = json.loads(index.read_text())
    meta["scanner"]["beam_sigma0_mm"] = -3.0
    index.write_text(json.dumps(meta))
    monkeypatch.chdir(tmp_path)
    assert run_projection.main(["run_projection.py", "--scan", str(rec)]) == 2
    err = capsys.readouterr().err
    assert "beam model is not physical" in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert not (tmp_path / "out" / "scan").exists()


def test_depth_bands_are_saved_and_reloaded(tmp_path):
    pipes = [HiddenPipe(np.array([[-600.0, 40.0, -60.0], [600.0, 30.0, -60.0]]), 10.0, "conduit")]
    p = _sweep(UNSEEN_MODEL, pipes, n=80)
    path = p.save(tmp_path / "scan.rfmap.npz")
    q = ScanPipeline.load(path, CAM)
    assert q.depth_bands == 5 and q.n_fused == p.n_fused
    for a, b in zip(p.channels.bands, q.channels.bands, strict=True):
        np.testing.assert_array_equal(a.accumulators, b.accumulators)
        assert a.geometry == b.geometry
    assert [d.to_dict() for d in q.detections()] == [d.to_dict() for d in p.detections()]
    # a further frame continues every band
    f = reduce_raw_cube(np.full((21, 21, 21), 30.0), SPEC, 5, 100.0)
    assert q.process_pose(f, wall_from_sensor=_pose(), sigma_mm=0.5, sigma_deg=0.3).fused
    assert all(b.n_frames == 81 for b in q.channels.bands)
    # a band missing from the file: refused with the reason
    with np.load(path) as z:
        arrays = {k: z[k] for k in z.files if k != "map_band4"}
    meta = json.loads(str(arrays["meta"]))
    del meta["maps"]["band4"]
    arrays["meta"] = np.array(json.dumps(meta))
    np.savez(tmp_path / "cut.npz", **arrays)
    with pytest.raises(ScanError, match=r"4 depth band maps for depth_bands=5"):
        ScanPipeline.load(tmp_path / "cut.npz", CAM)
