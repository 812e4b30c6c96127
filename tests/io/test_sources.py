"""Frame sources: folders, video files, live captures (newest frame, reopen), open_source."""

from __future__ import annotations

import sys
import threading
import time
import types
from pathlib import Path

import cv2
import numpy as np
import pytest

from mpar_addon.errors import SourceError
from mpar_addon.io.sources import CaptureSource, FolderSource, Frame, Source, open_source


def _write_video(path: Path, n: int, fps: float = 30.0, size: tuple[int, int] = (64, 48)) -> Path:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, size)
    assert writer.isOpened()
    for i in range(n):
        writer.write(np.full((size[1], size[0], 3), 10 + 20 * i, np.uint8))
    writer.release()
    return path


class FakeCamera:
    """A camera world shared by every capture the factory opens: can go offline and come back."""

    def __init__(self, fps: float = 200.0, size: tuple[int, int] = (32, 24)) -> None:
        self.online = True
        self.period = 1.0 / fps
        self.size = size
        self.counter = 0
        self.open_times: list[float] = []
        self.props: dict[int, float] = {}
        self.refuse: set[int] = set()
        self.gives_frames = True
        self.lock = threading.Lock()

    def factory(self, target, api, params):
        self.open_times.append(time.monotonic())
        return FakeCapture(self)


class FakeCapture:
    def __init__(self, cam: FakeCamera) -> None:
        self.cam = cam
        self.opened = cam.online
        self.next_t = time.monotonic()

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's name
        return self.opened

    def getBackendName(self) -> str:  # noqa: N802
        return "FAKE"

    def set(self, prop: int, value: float) -> bool:
        if prop in self.cam.refuse:
            return False
        self.cam.props[prop] = value
        return True

    def get(self, prop: int) -> float:
        if prop == cv2.CAP_PROP_FRAME_WIDTH:
            return float(self.cam.size[0])
        if prop == cv2.CAP_PROP_FRAME_HEIGHT:
            return float(self.cam.size[1])
        return float(self.cam.props.get(prop, -1.0))

    def grab(self) -> bool:
        if not (self.cam.online and self.opened and self.cam.gives_frames):
            time.sleep(0.002)
            return False
        delay = self.next_t - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        self.next_t = max(self.next_t + self.cam.period, time.monotonic())
        with self.cam.lock:
            self.cam.counter += 1
        return True

    def retrieve(self):
        w, h = self.cam.size
        img = np.zeros((h, w, 3), np.uint8)
        img[0, 0:4] = np.frombuffer(np.uint32(self.cam.counter).tobytes(), np.uint8)[:, None]
        return True, img

    def release(self) -> None:
        self.opened = False


def _counter(frame: Frame) -> int:
    return int(np.frombuffer(frame.image[0, 0:4, 0].tobytes(), np.uint32)[0])


# -- folder ------------------------------------------------------------------------------------
def test_folder_source_natural_order_and_end(tmp_path: Path) -> None:
    for i in (10, 2, 1):
        cv2.imwrite(str(tmp_path / f"frame_{i}.png"), np.full((8, 8, 3), i, np.uint8))
    (tmp_path / "notes.txt").write_text("not an image")
    src = FolderSource(tmp_path)
    assert isinstance(src, Source)
    values = [int(f.image[0, 0, 0]) for f in src]
    assert values == [1, 2, 10]
    assert src.ended and src.read(0.1) is None
    stamps = src.stats()
    assert stamps["frames"] == 3


def test_folder_source_skips_unreadable_and_loops(tmp_path: Path) -> None:
    cv2.imwrite(str(tmp_path / "a1.png"), np.full((8, 8, 3), 50, np.uint8))
    (tmp_path / "a2.png").write_bytes(b"broken")
    src = FolderSource(tmp_path, loop=True)
    got = [src.read(0.1) for _ in range(3)]
    assert all(f is not None and f.image[0, 0, 0] == 50 for f in got)
    assert src.stats()["skipped"] >= 1 and src.warnings
    ts = [f.timestamp_s for f in got]
    assert ts == sorted(ts)


def test_folder_source_errors(tmp_path: Path) -> None:
    with pytest.raises(SourceError, match="no images"):
        FolderSource(tmp_path)
    with pytest.raises(SourceError, match="does not exist"):
        FolderSource(tmp_path / "missing")
    (tmp_path / "x.png").write_bytes(b"junk")
    with pytest.raises(SourceError, match="cannot read x.png"):
        FolderSource(tmp_path)


def test_folder_source_paced(tmp_path: Path) -> None:
    for i in range(4):
        cv2.imwrite(str(tmp_path / f"{i}.png"), np.zeros((4, 4, 3), np.uint8))
    src = FolderSource(tmp_path, fps=50.0)
    t0 = time.monotonic()
    frames = list(src)
    assert len(frames) == 4
    assert time.monotonic() - t0 >= 3 * 0.02 * 0.8


# -- video file --------------------------------------------------------------------------------
def test_video_file_every_frame_in_order(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "v.avi", 8)
    with open_source(str(video)) as src:
        assert isinstance(src, CaptureSource) and not src.live
        frames = list(src)
    assert len(frames) == 8
    levels = [float(f.image.mean()) for f in frames]
    assert np.allclose(levels, [10 + 20 * i for i in range(8)], atol=4)
    assert all(f.image.shape == (48, 64, 3) and f.image.dtype == np.uint8 for f in frames)
    ts = [f.timestamp_s for f in frames]
    assert ts == sorted(ts) and abs(ts[-1] - time.monotonic()) < 5
    assert src.ended and src.read(0.05) is None


def test_video_file_realtime_is_paced_and_ends(tmp_path: Path) -> None:
    video = _write_video(tmp_path / "v.avi", 6, fps=30.0)
    t0 = time.monotonic()
    src = CaptureSource(str(video), realtime=True)
    got = []
    while not src.ended and time.monotonic() - t0 < 5:
        f = src.read(0.2)
        if f is not None:
            got.append(f)
    src.close()
    assert src.ended
    assert 1 <= len(got) <= 6
    assert time.monotonic() - t0 >= 5 / 30 * 0.7


def test_image_sequence_pattern(tmp_path: Path) -> None:
    for i in range(3):
        cv2.imwrite(str(tmp_path / f"img_{i:04d}.png"), np.full((10, 12, 3), 40 * i, np.uint8))
    frames = list(open_source(str(tmp_path / "img_%04d.png")))
    assert len(frames) == 3


# -- open_source errors: one line each ---------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "pattern"),
    [
        ("definitely-not-a-source", "unknown source"),
        ("ftp://example.invalid/x", "unsupported URL scheme"),
        ("", "empty source"),
        ("63", "cannot open camera 63"),
    ],
)
def test_open_source_errors_are_one_line(spec: str, pattern: str) -> None:
    with pytest.raises(SourceError, match=pattern) as info:
        open_source(spec)
    assert "\n" not in str(info.value)


def test_not_a_video_file(tmp_path: Path) -> None:
    bad = tmp_path / "bad.avi"
    bad.write_bytes(b"\x00" * 100)
    with pytest.raises(SourceError, match="bad.avi") as info:
        open_source(str(bad))
    assert "\n" not in str(info.value)


def test_unreachable_stream_url() -> None:
    import socket

    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()  # nothing listens there now
    with pytest.raises(SourceError, match="cannot open stream"):
        open_source(f"http://127.0.0.1:{port}/stream", open_timeout_s=2.0)


# -- live capture ------------------------------------------------------------------------------
def test_camera_opens_but_gives_no_frames() -> None:
    cam = FakeCamera()
    cam.gives_frames = False
    t0 = time.monotonic()
    with pytest.raises(SourceError, match="opened but gave no frame within 0.3 s") as info:
        CaptureSource(0, capture_factory=cam.factory, first_frame_timeout_s=0.3)
    assert time.monotonic() - t0 < 3
    assert "\n" not in str(info.value)


def test_camera_that_does_not_open() -> None:
    cam = FakeCamera()
    cam.online = False
    with pytest.raises(SourceError, match="cannot open camera 0"):
        CaptureSource(0, capture_factory=cam.factory)


def test_newest_frame_only_no_backlog() -> None:
    cam = FakeCamera(fps=300.0)
    src = CaptureSource(0, capture_factory=cam.factory)
    try:
        seen = []
        for _ in range(5):
            time.sleep(0.05)  # a slow consumer
            f = src.read(1.0)
            assert f is not None
            seen.append(_counter(f))
            # what we get is (nearly) the newest, not the next in a queue (which would be ~15
            # frames behind after the first 50 ms, and further behind each time)
            assert cam.counter - seen[-1] <= 8
            assert time.monotonic() - f.timestamp_s < 0.25
        assert all(b - a > 3 for a, b in zip(seen, seen[1:], strict=False))
        assert src.stats()["dropped"] > 10
        # a frame is never returned twice: with nothing new, read times out
        cam.online = False
        time.sleep(0.05)
        src.read(0.0)
        assert src.read(0.05) is None and not src.ended
    finally:
        src.close()
    assert src.ended and src.read(0.01) is None


def test_camera_gone_and_back_reopens_with_backoff() -> None:
    cam = FakeCamera(fps=100.0)
    src = CaptureSource(
        0, capture_factory=cam.factory, stall_timeout_s=0.2, backoff_initial_s=0.05, backoff_max_s=0.4
    )
    try:
        assert src.read(1.0) is not None
        cam.online = False  # unplugged: grabs fail, reopening fails
        t_gone = time.monotonic()
        nones = 0
        while time.monotonic() - t_gone < 1.5:
            if src.read(0.05) is None:
                nones += 1
        assert nones > 5 and src.state == "reopening" and not src.ended
        opens = [t for t in cam.open_times if t > t_gone]
        assert len(opens) >= 3
        gaps = np.diff(opens)
        assert gaps[-1] > gaps[0] * 1.5  # back-off grows
        assert gaps.max() < 0.4 * 1.5 + 0.2  # and is capped
        cam.online = True  # plugged back in
        t_back = time.monotonic()
        frame = None
        while frame is None and time.monotonic() - t_back < 3.0:
            frame = src.read(0.1)
        assert frame is not None and src.state == "ok"
        assert time.monotonic() - t_back < 0.4 * 1.5 + 0.5
        assert src.stats()["reopens"] >= 3
    finally:
        src.close()


def test_locks_focus_and_exposure_or_warns() -> None:
    cam = FakeCamera()
    src = CaptureSource(0, capture_factory=cam.factory, width=32, height=24, focus=10.0, exposure=-6.0)
    src.close()
    assert cam.props[cv2.CAP_PROP_AUTOFOCUS] == 0
    assert cam.props[cv2.CAP_PROP_FOCUS] == 10.0
    assert cam.props[cv2.CAP_PROP_EXPOSURE] == -6.0
    assert src.warnings == []

    cam2 = FakeCamera()
    cam2.refuse = {cv2.CAP_PROP_AUTOFOCUS, cv2.CAP_PROP_AUTO_EXPOSURE}
    src2 = CaptureSource(0, capture_factory=cam2.factory, width=1920, height=1080)
    src2.close()
    text = " ".join(src2.warnings)
    assert "cannot lock focus" in text and "cannot lock exposure" in text
    assert "asked for 1920x1080, the camera gives 32x24" in text


def test_real_stream_url_gone_and_back() -> None:
    """A real MJPEG stream over HTTP (FFmpeg backend): server stops, source reopens when it returns."""
    from mpar_addon.io.http import HttpSink

    sink = HttpSink(port=0)
    port = sink.port
    stop = threading.Event()
    current = {"sink": sink}

    def pusher() -> None:
        i = 0
        while not stop.is_set():
            current["sink"].push(np.full((48, 64, 3), i % 250, np.uint8), {"t_capture_s": time.monotonic()})
            i += 1
            time.sleep(1 / 60)

    th = threading.Thread(target=pusher, daemon=True)
    th.start()
    src = None
    try:
        src = open_source(sink.stream_url, stall_timeout_s=0.5, backoff_initial_s=0.1, backoff_max_s=0.5)
        assert src.read(2.0) is not None
        sink.close()
        t0 = time.monotonic()
        while src.state != "reopening" and time.monotonic() - t0 < 5:
            src.read(0.1)
        assert src.state == "reopening"
        current["sink"] = HttpSink(port=port)
        t0 = time.monotonic()
        frame = None
        while frame is None and time.monotonic() - t0 < 8:
            frame = src.read(0.2)
        assert frame is not None and frame.image.shape == (48, 64, 3)
    finally:
        stop.set()
        th.join(2)
        if src is not None:
            src.close()
        current["sink"].close()


# -- the sim hook ------------------------------------------------------------------------------
def test_open_source_sim_hook(monkeypatch: pytest.MonkeyPatch) -> None:
    created = {}

    class FakeSim:
        def __init__(self, seed: int = 0, spec: str | None = None) -> None:
            created.update(seed=seed, spec=spec)

    fake = types.ModuleType("mpar_addon.sim.rig")
    fake.SimSource = FakeSim
    monkeypatch.setitem(sys.modules, "mpar_addon.sim.rig", fake)
    src = open_source("sim", seed=3, width=640)  # width is not a SimSource option: ignored
    assert isinstance(src, FakeSim) and created == {"seed": 3, "spec": None}
    open_source("sim:orbit", seed=1)
    assert created == {"seed": 1, "spec": "orbit"}

    monkeypatch.setitem(sys.modules, "mpar_addon.sim.rig", types.ModuleType("mpar_addon.sim.rig"))
    with pytest.raises(SourceError, match="'sim' source is not available"):
        open_source("sim")
