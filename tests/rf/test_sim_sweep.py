"""Tests of mpar_addon.rf.sim_sweep: the simulated sweep, its parameters, a simulated recording."""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon.rf.recording import load_recording
from mpar_addon.rf.sensor import ScannerSpec, ScannerTagDetector
from mpar_addon.rf.sim_sweep import SweepSimulator, simulate_recording

SPEC = ScannerSpec()


def test_sweep_simulator_frames():
    sim = SweepSimulator(n_frames=6, seed=0)
    f = sim.frame(0, render=True)
    assert f.camera_gray.shape == (720, 1280) and len(f.wall_points_px) >= 8
    assert f.camera_from_wall.shape == (3, 3) and f.projector_from_camera.shape == (3, 3)
    det = ScannerTagDetector(sim.spec.tag_id).detect(f.camera_gray)
    assert det is not None and np.linalg.norm(det - f.scanner_corners_true, axis=1).max() < 0.4
    # the estimate is close to the truth, not equal to it
    d = np.abs(
        f.camera_from_wall / f.camera_from_wall[2, 2]
        - f.truth.camera_from_wall / f.truth.camera_from_wall[2, 2]
    )
    assert 0 < d.max()


@pytest.mark.slow
def test_simulate_recording(tmp_path):
    path = simulate_recording(tmp_path / "sim", n_frames=12, seed=2)
    rec = load_recording(path)
    assert len(rec.sensor_frames) == 12 and len(rec.camera_frames) == 12
    assert rec.meta["simulated"] and len(rec.meta["pipes"]) == 3
    assert sum(c.scanner_tag_px is not None for c in rec.camera_frames) >= 10


def test_sweep_params_and_keywords_give_the_same_sweep():
    from mpar_addon.rf.sim_sweep import SweepParams

    rect = (1500.0, 800.0, 2000.0, 1100.0)
    b = SweepSimulator(n_frames=8, seed=4, sweep_rect=rect, pass_spacing_mm=60.0)
    c = SweepSimulator(SweepParams(n_frames=8, seed=4, sweep_rect=rect), pass_spacing_mm=60.0)  # an override
    for s in (b, c):
        a = SweepSimulator(SweepParams(n_frames=8, seed=4, sweep_rect=rect, pass_spacing_mm=60.0))
        assert s.params == a.params and s.sweep_rect == rect and s.n_frames == 8
        np.testing.assert_array_equal(s.wall_from_sensor, a.wall_from_sensor)
        np.testing.assert_array_equal(s.poses, a.poses)
        fa, fs = a.frame(0, render=False), s.frame(0, render=False)
        np.testing.assert_array_equal(fs.sensor.image, fa.sensor.image)
        np.testing.assert_array_equal(fs.camera_from_wall, fa.camera_from_wall)
    other = SweepSimulator(n_frames=8, seed=5, sweep_rect=rect, pass_spacing_mm=60.0)
    assert not np.array_equal(other.wall_from_sensor, b.wall_from_sensor)  # the seed is used
    assert len(SweepSimulator(n_frames=8).pipes) == 3  # no pipes and no targets: the default scene
    assert (
        SweepSimulator(n_frames=8, pipes=[]).pipes == []
        and SweepSimulator(n_frames=8, pipes=[]).targets == []
    )


def test_sweep_params_reject_what_is_not_a_sweep():
    from mpar_addon.errors import ConfigError
    from mpar_addon.rf.sim_sweep import LiveSweepSource, SweepParams

    with pytest.raises(TypeError, match="params must be a SweepParams, got int"):
        SweepSimulator(12)
    with pytest.raises(TypeError, match="no_such_field"):
        SweepSimulator(no_such_field=1)
    with pytest.raises(ConfigError, match="at least 2 frames, got 1"):
        LiveSweepSource(SweepParams(n_frames=1))
