"""Window sink: SDL's dummy driver for the logic, a real X server (Xvfb) and a screenshot for the picture."""

from __future__ import annotations

import os
import shutil
import subprocess
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

pygame = pytest.importorskip("pygame", reason="pygame-ce is in requirements.txt")

from mpar_addon.errors import SinkError  # noqa: E402
from mpar_addon.io.sinks import open_sink  # noqa: E402
from mpar_addon.io.window import DisplayInfo, WindowSink, list_displays, resolve_display  # noqa: E402

COLOURS = {"tl": (0, 0, 255), "tr": (0, 255, 0), "bl": (255, 0, 0), "br": (255, 255, 255)}


def quadrants(w: int, h: int) -> np.ndarray:
    f = np.zeros((h, w, 3), np.uint8)
    f[: h // 2, : w // 2] = COLOURS["tl"]
    f[: h // 2, w // 2 :] = COLOURS["tr"]
    f[h // 2 :, : w // 2] = COLOURS["bl"]
    f[h // 2 :, w // 2 :] = COLOURS["br"]
    cv2.circle(f, (w // 2, h // 2), min(w, h) // 8, (0, 255, 255), -1)  # a yellow disc in the middle
    return f


def assert_quadrants(img: np.ndarray, tol: int = 8) -> None:
    h, w = img.shape[:2]
    probes = {"tl": (h // 4, w // 4), "tr": (h // 4, 3 * w // 4), "bl": (3 * h // 4, w // 4)}
    probes["br"] = (3 * h // 4, 3 * w // 4)
    for name, (y, x) in probes.items():
        assert np.abs(img[y, x].astype(int) - COLOURS[name]).max() <= tol, (name, img[y, x])
    assert np.abs(img[h // 2, w // 2].astype(int) - (0, 255, 255)).max() <= tol
    for y, x in ((0, 0), (0, w - 1), (h - 1, 0), (h - 1, w - 1)):  # the window covers the screen
        assert img[y, x].max() > 200


def wait_output(sink: WindowSink, n: int, timeout_s: float = 5.0) -> None:
    deadline = time.monotonic() + timeout_s
    while sink.stats()["output"] < n and time.monotonic() < deadline:
        time.sleep(0.01)
    assert sink.stats()["output"] >= n


# -- the dummy driver --------------------------------------------------------------------------
def test_resolve_display_by_index_and_name() -> None:
    displays = [
        DisplayInfo(0, "eDP-1 laptop", (1920, 1200), 60),
        DisplayInfo(1, "HDMI-1 Epson", (1920, 1080), 60),
        DisplayInfo(2, "HDMI-2", (1280, 720), 60),
    ]
    assert resolve_display(1, displays).name == "HDMI-1 Epson"
    assert resolve_display("2", displays).index == 2
    assert resolve_display("epson", displays).index == 1
    assert resolve_display("hdmi-2", displays).index == 2  # exact beats partial
    with pytest.raises(SinkError, match="ambiguous"):
        resolve_display("HDMI", displays)
    with pytest.raises(SinkError, match=r"no display 5 .*1: 'HDMI-1 Epson' 1920x1080"):
        resolve_display(5, displays)
    with pytest.raises(SinkError, match="no display named 'DP-9'"):
        resolve_display("DP-9", displays)


def test_dummy_window_shows_frames_newest_only() -> None:
    sink = WindowSink(0, driver="dummy")
    try:
        w, h = sink.window_size
        assert (w, h) == sink.display_info.size and sink.stats()["driver"] == "dummy"
        frame = quadrants(w, h)
        t_push = []
        for _ in range(30):
            t = time.perf_counter()
            assert sink.push(frame, {"t_capture_s": time.monotonic()})
            t_push.append(time.perf_counter() - t)
        assert np.median(t_push) < 0.01 and max(t_push) < 0.2  # a hand-over; flips are on the SDL thread
        wait_output(sink, 1)
        time.sleep(0.1)
        assert_quadrants(sink.snapshot())
    finally:
        sink.close()
    st = sink.stats()
    assert st["output"] + st["dropped"] == 30  # each frame shown or dropped, none left waiting
    assert st["latency"]["median_ms"] is not None
    assert sink.snapshot() is None


def test_dummy_window_resizes_odd_frames_and_warns() -> None:
    with WindowSink("0", driver="dummy") as sink:
        w, h = sink.window_size
        sink.push(quadrants(w // 2, h // 2))
        wait_output(sink, 1)
        time.sleep(0.05)
        assert_quadrants(sink.snapshot(), tol=12)
        assert any("resizing" in m for m in sink.warnings)


def test_window_blanks_when_frames_stop() -> None:
    with WindowSink(0, driver="dummy", hold_s=0.2) as sink:
        w, h = sink.window_size
        sink.push(quadrants(w, h))
        wait_output(sink, 1)
        time.sleep(0.05)
        assert sink.snapshot().max() == 255 and not sink.blanked
        deadline = time.monotonic() + 3
        while not sink.blanked and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sink.blanked and sink.snapshot().max() == 0
        sink.push(quadrants(w, h))  # frames again: shown again
        wait_output(sink, 2)
        time.sleep(0.05)
        assert not sink.blanked and sink.snapshot().max() == 255


def test_one_window_per_process_and_reopen() -> None:
    sink = WindowSink(0, driver="dummy")
    try:
        with pytest.raises(SinkError, match="only one window"):
            WindowSink(0, driver="dummy")
        with pytest.raises(SinkError, match="window sink is open"):
            list_displays()
    finally:
        sink.close()
    again = open_sink("window:0", driver="dummy", jpeg_quality=50)
    assert isinstance(again, WindowSink)
    again.close()


def test_bad_display_is_a_sink_error() -> None:
    with pytest.raises(SinkError, match=r"no display 7 \(displays: 0: "):
        WindowSink(7, driver="dummy")
    with pytest.raises(SinkError, match="no display named"):
        WindowSink("no-such-projector", driver="dummy")
    displays = list_displays(driver="dummy")
    assert len(displays) >= 1 and displays[0].size[0] > 0


def test_no_display_at_all(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    with pytest.raises(SinkError, match="no display available") as info:
        WindowSink(0, driver="x11")
    assert "\n" not in str(info.value)


# -- a real X server -----------------------------------------------------------------------------
@pytest.fixture
def xvfb(monkeypatch: pytest.MonkeyPatch) -> Iterator[str]:
    if shutil.which("Xvfb") is None or shutil.which("import") is None:
        pytest.skip("Xvfb or imagemagick's import is not installed (scripts/ci_system_deps.sh installs them)")
    r, w = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", "-displayfd", str(w), "-screen", "0", "1280x720x24", "-nolisten", "tcp"],
        pass_fds=(w,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(w)
    try:
        with os.fdopen(r) as f:
            number = f.readline().strip()  # Xvfb writes its display number once it is ready
        assert number.isdigit(), "Xvfb did not start"
        display = f":{number}"
        monkeypatch.setenv("DISPLAY", display)
        yield display
    finally:
        proc.terminate()
        try:
            proc.wait(5)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)


def test_xvfb_fullscreen_window_screenshot(xvfb: str, tmp_path: Path) -> None:
    sink = WindowSink(0, driver="x11")
    try:
        assert sink.window_size == (1280, 720) and sink.stats()["driver"] == "x11"
        frame = quadrants(1280, 720)
        deadline = time.monotonic() + 3
        while sink.stats()["output"] < 5 and time.monotonic() < deadline:
            sink.push(frame, {"t_capture_s": time.monotonic()})
            time.sleep(1 / 30)
        wait_output(sink, 2)
        time.sleep(0.2)
        shot = tmp_path / "xvfb_window.png"
        subprocess.run(
            ["import", "-display", xvfb, "-window", "root", str(shot)],
            check=True,
            timeout=20,
            capture_output=True,
        )
        keep = os.environ.get("MPAR_KEEP_SCREENSHOTS")
        if keep:
            Path(keep).mkdir(parents=True, exist_ok=True)
            shutil.copy(shot, Path(keep) / shot.name)
        img = cv2.imread(str(shot))
        assert img.shape == (720, 1280, 3)
        assert_quadrants(img)  # the whole X screen shows the frame: borderless and fullscreen
        lat = sink.stats()["latency"]
        assert lat["n"] >= 2 and lat["median_ms"] < 500
    finally:
        sink.close()
