"""Tests of mpar_addon.rf.sim_scanner: hidden elements, RF images, the raster sweep, the camera view."""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.rf.sensor import ScannerSpec, ScannerTagDetector
from mpar_addon.rf.sim_scanner import (
    HiddenPipe,
    HiddenTarget,
    SimulatedScanner,
    pipes_from_list,
    raster_sweep,
    render_scanner_view,
)
from mpar_addon.rig import Intrinsics, invert_rigid, look_at

SPEC = ScannerSpec()


def _at(x, y, deg=0.0):
    a = np.radians(deg)
    return np.array([[np.cos(a), -np.sin(a), x], [np.sin(a), np.cos(a), y], [0, 0, 1.0]])


def test_hidden_elements_validation():
    with pytest.raises(ConfigError):
        HiddenPipe(np.zeros((1, 3)), 5.0)
    with pytest.raises(ConfigError):
        HiddenPipe(np.zeros((2, 2)), 5.0)
    with pytest.raises(ConfigError):
        HiddenPipe(np.zeros((2, 3)), 0.0)
    with pytest.raises(ConfigError):
        HiddenTarget(np.array([0.0, np.nan, -3.0]))
    pipes = pipes_from_list([{"points_mm": [[0, 0, -20], [100, 0, -20]], "radius_mm": 8, "name": "a"}])
    assert pipes[0].name == "a" and pipes[0].mean_depth_mm() == 20.0
    with pytest.raises(ConfigError, match="radius_mm"):
        pipes_from_list([{"points_mm": [[0, 0, -20], [100, 0, -20]]}])


def test_response_peaks_on_the_pipe_and_falls_with_depth():
    shallow = HiddenPipe(np.array([[-500.0, 0, -20], [500.0, 0, -20]]), 8.0)
    deep = HiddenPipe(np.array([[-500.0, 0, -80], [500.0, 0, -80]]), 8.0)
    pts = np.stack([np.zeros(41), np.linspace(-100, 100, 41)], axis=1)
    r1, d1 = SimulatedScanner(SPEC, [shallow]).response(pts)
    r2, _ = SimulatedScanner(SPEC, [deep]).response(pts)
    assert np.argmax(r1) == 20 and np.argmax(r2) == 20
    assert r1.max() > 1.5 * r2.max()
    width = lambda r: np.sum(r > 0.5 * r.max())  # noqa: E731
    assert width(r2) > width(r1)
    assert d1[20] == pytest.approx(20.0 - 8.0)  # the near surface
    # a point target
    r3, d3 = SimulatedScanner(SPEC, [], [HiddenTarget(np.array([0.0, 30.0, -25.0]), 10.0)]).response(pts)
    assert pts[np.argmax(r3), 1] == pytest.approx(30.0, abs=5.1) and d3[np.argmax(r3)] == pytest.approx(
        25.0 - 10.0
    )


def test_sense_frame_shapes_and_determinism():
    pipe = HiddenPipe(np.array([[-500.0, 0, -30], [500.0, 0, -30]]), 8.0)
    a = SimulatedScanner(SPEC, [pipe], seed=5).sense(_at(0, 0, 20), 1.5)
    b = SimulatedScanner(SPEC, [pipe], seed=5).sense(_at(0, 0, 20), 1.5)
    assert a.image.shape == (21, 21) and a.image.dtype == np.float32 and a.depth_mm.shape == (21, 21)
    assert np.all(np.isfinite(a.image)) and a.image.min() >= 0 and a.timestamp_s == 1.5
    np.testing.assert_array_equal(a.image, b.image)
    # the pipe (y = 0) runs through the image centre: the centre row/column is brightest on average
    quiet = SimulatedScanner(SPEC, [pipe], noise_sigma=0, clutter=0, spike_rate=0, gain_jitter=0)
    img = quiet.sense(_at(0, 0), 0.0).image
    assert np.argmax(img.mean(axis=1)) == 10
    assert abs(float(np.median(quiet.sense(_at(0, 0), 0.0).depth_mm[10])) - (30 - 8)) < 5


def test_raster_sweep():
    poses, t = raster_sweep((0, 0, 600, 400), 200, pass_spacing_mm=100, seed=1)
    assert poses.shape == (200, 3, 3) and t.shape == (200,)
    assert np.all(np.diff(t) > 0)
    xy = poses[:, :2, 2]
    assert xy[:, 0].min() > -10 and xy[:, 0].max() < 610 and xy[:, 1].min() > -10 and xy[:, 1].max() < 410
    for p in poses[::20]:
        np.testing.assert_allclose(p[:2, :2] @ p[:2, :2].T, np.eye(2), atol=1e-12)
    with pytest.raises(ConfigError):
        raster_sweep((0, 0, 10, 10), 1)


def test_render_scanner_view_is_detectable():
    cam = Intrinsics.from_hfov(1280, 720, 75.0)
    cam3d_from_sensor3d = invert_rigid(look_at([50, 20, 1500], [0, 0, 0]))
    img = render_scanner_view(cam, cam3d_from_sensor3d, SPEC, np.random.default_rng(0))
    assert img.shape == (720, 1280) and img.dtype == np.uint8
    assert ScannerTagDetector(SPEC.tag_id).detect(img) is not None
    with pytest.raises(ConfigError):
        render_scanner_view(cam, cam3d_from_sensor3d, SPEC, background=np.zeros((10, 10), np.uint8))
