"""Tests of mpar_addon.rf.detect: lines and points in fused maps, full and incremental."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.errors import GeometryError
from mpar_addon.rf.detect import MapDetector, detect, detect_map
from mpar_addon.rf.detections import polyline_distance, sample_segment
from mpar_addon.rf.fusion import MapGeometry, WallMap, sensor_window
from mpar_addon.rf.sensor import ScannerSpec, sensor_from_image
from mpar_addon.rf.sim_scanner import HiddenPipe, HiddenTarget, SimulatedScanner, raster_sweep

GEOM = MapGeometry((0.0, 0.0, 600.0, 400.0), 4.0)


def _grid_points(geom=GEOM):
    h, w = geom.shape
    jj, ii = np.mgrid[0:h, 0:w]
    p = np.stack([ii.ravel(), jj.ravel(), np.ones(h * w)], axis=1) @ geom.wall_from_map.T
    return p[:, :2]


def _synthetic(pipes=(), blobs=(), noise=0.02, clutter=0.0, seed=0, depth=True):
    """value, weight, depth arrays: Gaussian ridges / blobs with noise over the whole map."""
    rng = np.random.default_rng(seed)
    pts = _grid_points()
    v = np.zeros(len(pts))
    d = np.full(len(pts), 50.0)
    best = np.zeros(len(pts))
    for (a, b), amp, sigma, dep in pipes:
        a, b = np.asarray(a, float), np.asarray(b, float)
        dist = polyline_distance(pts, np.array([a, b]))
        r = amp * np.exp(-0.5 * (dist / sigma) ** 2)
        v += r
        d = np.where(r > best, dep, d)
        best = np.maximum(best, r)
    for c, amp, sigma, dep in blobs:
        dist = np.linalg.norm(pts - np.asarray(c, float), axis=1)
        r = amp * np.exp(-0.5 * (dist / sigma) ** 2)
        v += r
        d = np.where(r > best, dep, d)
        best = np.maximum(best, r)
    v += clutter * np.cos(2 * np.pi * pts[:, 0] / 400.0 + 0.3) * np.cos(2 * np.pi * pts[:, 1] / 500.0)
    v += noise * rng.standard_normal(len(pts))
    h, w = GEOM.shape
    return (
        v.reshape(h, w).astype(np.float32),
        np.full((h, w), 5.0, np.float32),
        (d.reshape(h, w).astype(np.float32) if depth else None),
    )


def test_one_pipe_is_found_accurately():
    v, w, d = _synthetic([(((40, 120), (560, 180)), 0.6, 10.0, 35.0)])
    dets = detect(v, w, GEOM, d)
    lines = [x for x in dets if x.kind == "line"]
    assert len(lines) == 1 and not [x for x in dets if x.kind == "point"]
    line = lines[0]
    gt = np.array([[40.0, 120.0], [560.0, 180.0]])
    assert polyline_distance(sample_segment(line.points_mm), gt).mean() < 0.5
    assert abs(line.angle_deg - math.degrees(math.atan2(60, 520))) < 0.5
    assert line.depth_mm == pytest.approx(35.0, abs=0.5) and line.depth_source == "sensor"
    assert line.length_mm > 450 and 0.5 < line.confidence <= 1.0 and line.id == "L1"
    assert line.width_mm == pytest.approx(2.3548 * 10.0, rel=0.2)


def test_crossing_pipes_give_two_lines():
    v, w, d = _synthetic(
        [(((30, 200), (570, 200)), 0.7, 8.0, 20.0), (((300, 20), (330, 380)), 0.4, 12.0, 60.0)], seed=1
    )
    lines = [x for x in detect(v, w, GEOM, d) if x.kind == "line"]
    assert len(lines) == 2
    angles = sorted(x.angle_deg for x in lines)
    assert angles[0] < 2 or angles[0] > 178 or abs(angles[1] - 180) < 2
    vertical = min(lines, key=lambda x: abs(x.angle_deg - 85.2))
    assert vertical.length_mm > 300  # not cut in two at the crossing
    assert vertical.depth_mm == pytest.approx(60.0, abs=1.0)


def test_noise_and_clutter_give_nothing():
    v, w, d = _synthetic([], noise=0.03, clutter=0.08, seed=2)
    assert detect(v, w, GEOM, d) == []


def test_point_target():
    v, w, d = _synthetic([], [((250, 150), 0.5, 10.0, 30.0)], seed=3)
    dets = detect(v, w, GEOM, d)
    assert [x.kind for x in dets] == ["point"]
    assert np.linalg.norm(dets[0].points_mm[0] - [250, 150]) < 1.5
    assert dets[0].depth_mm == pytest.approx(30.0, abs=0.5) and dets[0].id == "P1"


def test_depth_from_width_without_a_depth_channel():
    spec = ScannerSpec()
    for depth_mm in (20.0, 70.0):
        sigma = spec.beam_sigma0_mm + spec.beam_sigma_per_mm * depth_mm
        v, w, _ = _synthetic([(((40, 200), (560, 200)), 0.6, sigma, depth_mm)], depth=False, seed=4)
        (line,) = detect(v, w, GEOM, None, beam=(spec.beam_sigma0_mm, spec.beam_sigma_per_mm))
        assert line.depth_source == "width"
        assert line.depth_mm == pytest.approx(depth_mm, abs=15.0)


def test_empty_and_bad_input():
    h, w = GEOM.shape
    assert detect(np.zeros((h, w), np.float32), np.zeros((h, w), np.float32), GEOM) == []
    with pytest.raises(GeometryError):
        detect(np.zeros((h, w)), np.zeros((h, w - 1)), GEOM)
    bad = np.zeros((h, w), np.float32)
    bad[0, 0] = np.nan
    with pytest.raises(GeometryError):
        detect(bad, np.ones((h, w)), GEOM)
    assert detect_map(WallMap(GEOM)) == []


def _swept_map(n=160, seed=0, mm_per_px=4.0):
    spec = ScannerSpec()
    pipes = [
        HiddenPipe(np.array([[20.0, 220.0, -25.0], [580.0, 200.0, -25.0]]), 8.0),
        HiddenPipe(np.array([[300.0, 20.0, -55.0], [320.0, 380.0, -55.0]]), 12.0),
    ]
    sim = SimulatedScanner(spec, pipes, [HiddenTarget(np.array([150.0, 100.0, -30.0]), 12.0)], seed=seed)
    poses, times = raster_sweep((80, 70, 520, 330), n, 90.0, seed=seed)
    m = WallMap(MapGeometry((0.0, 0.0, 600.0, 400.0), mm_per_px))
    win = sensor_window(spec.shape)
    rois = []
    for p, t in zip(poses, times, strict=True):
        f = sim.sense(p, t)
        m.add(f.image, p @ sensor_from_image(spec), win, f.depth_mm, t)
        rois.append(m.last_roi)
    return m, pipes, rois, spec


def test_swept_map_detections():
    m, pipes, _, spec = _swept_map()
    dets = detect_map(m, beam=(spec.beam_sigma0_mm, spec.beam_sigma_per_mm))
    lines = [d for d in dets if d.kind == "line"]
    assert len(lines) == 2
    for p in pipes:
        best = min(polyline_distance(sample_segment(d.points_mm), p.centreline_2d()).mean() for d in lines)
        assert best < 2.0
    pts = [d for d in dets if d.kind == "point"]
    assert len(pts) == 1 and np.linalg.norm(pts[0].points_mm[0] - [150, 100]) < 3.0


def test_incremental_detector_matches_full_pass():
    m, _, rois, spec = _swept_map(n=120, seed=1)
    full = detect_map(m)
    det = MapDetector()
    det.detect(m, None)
    assert det.last_pass == "full"
    inc = det.detect(m, rois[-1])
    assert det.last_pass == "partial"
    # the window around the change is re-extracted and joined with the cached runs: the same
    # detections, ends within a fraction of a millimetre (a joined run's ends are the union)
    assert [d.kind for d in inc] == [d.kind for d in full]
    for a, b in zip(inc, full, strict=True):
        np.testing.assert_allclose(a.points_mm, b.points_mm, atol=0.25)
    # a map at another resolution than the detector's works, by full passes
    m2, _, _, _ = _swept_map(n=60, seed=1, mm_per_px=2.0)
    det2 = MapDetector()
    det2.detect(m2, (0, 0, 10, 10))
    assert det2.last_pass == "full"
