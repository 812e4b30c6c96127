"""Tests of mpar_addon.rf.sources: simulated scanner, recordings, the Walabot adapter."""

from __future__ import annotations

import json
import sys
import types

import numpy as np
import pytest

from mpar_addon.errors import ConfigError, ScanError
from mpar_addon.rf.sensor import ScannerSpec, ScannerTagDetector, SensorFrame
from mpar_addon.rf.sources import (
    CameraRecord,
    HiddenPipe,
    HiddenTarget,
    RecordingWriter,
    SensorSource,
    SimulatedScanner,
    SweepSimulator,
    WalabotAdapter,
    load_recording,
    pipes_from_list,
    raster_sweep,
    render_scanner_view,
    simulate_recording,
    write_recording,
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
    assert d1[20] == pytest.approx(20.0)
    # a point target
    r3, d3 = SimulatedScanner(SPEC, [], [HiddenTarget(np.array([0.0, 30.0, -25.0]), 10.0)]).response(pts)
    assert pts[np.argmax(r3), 1] == pytest.approx(30.0, abs=5.1) and d3[np.argmax(r3)] == pytest.approx(25.0)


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
    assert abs(float(np.median(quiet.sense(_at(0, 0), 0.0).depth_mm[10])) - 30) < 5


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


def _frames(n=5):
    rng = np.random.default_rng(0)
    return [
        SensorFrame(
            rng.random((21, 21)).astype(np.float32), 0.1 * i, rng.random((21, 21)).astype(np.float32) * 90
        )
        for i in range(n)
    ]


def test_recording_round_trip(tmp_path):
    frames = _frames()
    corners = np.array([[100, 100], [150, 100], [150, 150], [100, 150.0]])
    cams = [
        CameraRecord(0.0, None, corners, True, np.eye(3), np.eye(3) * 2, {3: corners}),
        CameraRecord(0.2, None, None, False),
    ]
    write_recording(
        tmp_path / "rec",
        SPEC,
        frames,
        cams,
        Intrinsics.from_hfov(1280, 720, 75.0),
        "2024-05-01T10:00:00Z",
        {"wall_from_sensor": np.stack([np.eye(3)] * 5)},
    )
    rec = load_recording(tmp_path / "rec")
    assert rec.spec == SPEC and rec.started_utc == "2024-05-01T10:00:00Z" and rec.camera.width == 1280
    assert len(rec.sensor_frames) == 5
    np.testing.assert_array_equal(rec.sensor_frames[3].image, frames[3].image)
    np.testing.assert_allclose(rec.camera_frames[0].scanner_tag_px, corners)
    np.testing.assert_allclose(rec.camera_frames[0].wall_points_px[3], corners)
    assert rec.camera_frames[1].tag_seen is False and rec.camera_frames[1].scanner_tag_px is None
    assert rec.truth["wall_from_sensor"].shape == (5, 3, 3)
    paired = [c.timestamp_s if c else None for _, c in rec.pairs(max_age_s=0.15)]
    assert paired == [0.0, 0.0, 0.2, 0.2, None]


def test_recording_writer_with_images_and_failure(tmp_path):
    with RecordingWriter(tmp_path / "rec", SPEC, started_utc=None) as w:
        w.add_camera(0.0, np.full((48, 64), 100, np.uint8), None, False)
        w.add_sensor(_frames(1)[0], wall_from_sensor=np.eye(3))
    rec = load_recording(tmp_path / "rec")
    assert rec.camera_frames[0].load_image().shape == (48, 64)
    with pytest.raises(RuntimeError):
        with RecordingWriter(tmp_path / "broken", SPEC) as w:
            w.add_sensor(_frames(1)[0])
            raise RuntimeError("camera unplugged")
    with pytest.raises(ScanError, match="not a complete"):
        load_recording(tmp_path / "broken")


def _tamper(root, fn):
    doc = json.loads((root / "recording.json").read_text())
    fn(doc)
    (root / "recording.json").write_text(json.dumps(doc))


def test_recording_validation(tmp_path):
    def fresh(name, times=(0.0, 0.1, 0.2)):
        frames = [SensorFrame(np.zeros((21, 21), np.float32), t) for t in times]
        return write_recording(tmp_path / name, SPEC, frames, [CameraRecord(0.0), CameraRecord(0.1)])

    with pytest.raises(ScanError, match=r"sensor frame 2 timestamp 0\.050000 s is not after"):
        load_recording(fresh("ooo", (0.0, 0.1, 0.05)))
    with pytest.raises(ScanError, match="sensor frame 1 has no valid timestamp"):
        load_recording(fresh("nan", (0.0, float("nan"), 0.2)))
    r = fresh("camt")
    _tamper(r, lambda d: d["camera_frames"][1].pop("t"))
    with pytest.raises(ScanError, match="camera frame 1 has no timestamp"):
        load_recording(r)
    r = fresh("camo")
    _tamper(r, lambda d: d["camera_frames"][1].update(t=-1.0))
    with pytest.raises(ScanError, match="camera frame 1 timestamp"):
        load_recording(r)
    r = fresh("img")
    _tamper(r, lambda d: d["camera_frames"][0].update(image="camera/000000.png"))
    with pytest.raises(ScanError, match="image camera/000000.png missing"):
        load_recording(r)
    r = fresh("ver")
    _tamper(r, lambda d: d.update(version=7))
    with pytest.raises(ScanError, match="version"):
        load_recording(r)
    r = fresh("spec")
    _tamper(r, lambda d: d["scanner"].update(image_size=[20, 21]))
    with pytest.raises(ScanError, match="shape"):
        load_recording(r)
    r = fresh("npz")
    (r / "sensor.npz").write_bytes(b"PK\x03\x04 broken")
    with pytest.raises(ScanError, match="corrupt"):
        load_recording(r)
    r = fresh("json")
    (r / "recording.json").write_text("{ not json")
    with pytest.raises(ScanError, match="not valid JSON"):
        load_recording(r)
    with pytest.raises(ScanError):
        write_recording(tmp_path / "empty", SPEC, [])


def test_walabot_missing_sdk(monkeypatch):
    monkeypatch.delitem(sys.modules, "WalabotAPI", raising=False)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if "walabot" not in p.lower()])
    adapter = WalabotAdapter()
    assert isinstance(adapter, SensorSource)
    with pytest.raises(ScanError, match=r"^Walabot SDK not installed \(WalabotAPI module not found\)$"):
        adapter.open()
    with pytest.raises(ScanError, match="not open"):
        adapter.read()


def _fake_walabot(raster_xyz, calls):
    m = types.ModuleType("WalabotAPI")
    m.PROF_SHORT_RANGE_IMAGING, m.FILTER_TYPE_NONE, m.STATUS_CALIBRATING, m.STATUS_SCANNING = 0x10000, 0, 4, 3
    status = iter([(4, 10.0), (4, 80.0), (3, 0.0)])
    for name in (
        "Init",
        "SetSettingsFolder",
        "ConnectAny",
        "SetProfile",
        "SetThreshold",
        "SetDynamicImageFilter",
        "Start",
        "StartCalibration",
        "Trigger",
        "Stop",
        "Disconnect",
    ):
        setattr(m, name, lambda *a, _n=name: calls.append((_n, a)))
    for axis in "XYZ":
        setattr(m, f"SetArena{axis}", lambda *a, _n=f"SetArena{axis}": calls.append((_n, a)))
    m.GetStatus = lambda: next(status, (3, 0.0))
    sx, sy, sz = raster_xyz.shape
    m.GetRawImage = lambda: (raster_xyz.tolist(), sx, sy, sz, 1.0)
    return m


def test_walabot_adapter_with_fake_sdk(monkeypatch):
    cube = np.zeros((21, 21, 10), int)
    cube[3, 17, 6] = 255  # x index 3, y index 17 (near y max), depth index 6
    calls: list = []
    monkeypatch.setitem(sys.modules, "WalabotAPI", _fake_walabot(cube, calls))
    clock = iter(np.arange(0, 100, 0.5))
    with WalabotAdapter(clock=lambda: float(next(clock))) as w:
        f = w.read()
    names = [c[0] for c in calls]
    assert names[:4] == ["Init", "SetSettingsFolder", "ConnectAny", "SetProfile"] and names[-2:] == [
        "Stop",
        "Disconnect",
    ]
    arena_x = dict(calls)["SetArenaX"]
    assert arena_x == pytest.approx((-6.0, 6.0, 0.6))  # cm
    assert f.image.shape == (21, 21) and f.image.max() == pytest.approx(1.0)
    row, col = np.unravel_index(np.argmax(f.image), f.image.shape)
    assert (row, col) == (20 - 17, 3)  # rows run from y max down
    z0, z1 = SPEC.depth_range_mm
    assert f.depth_mm[row, col] == pytest.approx(z0 + 6 * (z1 - z0) / 9)


def test_walabot_adapter_wrong_size(monkeypatch):
    calls: list = []
    monkeypatch.setitem(sys.modules, "WalabotAPI", _fake_walabot(np.zeros((15, 21, 4), int), calls))
    w = WalabotAdapter()
    w.open()
    with pytest.raises(ScanError, match="15 x 21"):
        w.read()
    w.close()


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
