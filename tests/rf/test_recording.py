"""Tests of mpar_addon.rf.recording: writing, reading and validating recordings."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mpar_addon.errors import ScanError
from mpar_addon.rf.recording import CameraRecord, RecordingWriter, load_recording, write_recording
from mpar_addon.rf.sensor import ScannerSpec, SensorFrame
from mpar_addon.rig import Intrinsics

SPEC = ScannerSpec()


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
