"""The http sink's page in real headless Chromium (Debian's), driven by playwright-core.

Needs node, /usr/bin/chromium and tools/browser/node_modules (scripts/ci_system_deps.sh installs
all three); skipped with that reason otherwise.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pytest

from mpar_addon.http_sink import HttpSink

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tools" / "browser"))
from client import Browser, missing  # noqa: E402
from test_http_sink import Pusher  # noqa: E402  (tests/ is on sys.path under pytest)
from test_http_sink import quadrants as http_quadrants  # noqa: E402

pytestmark = pytest.mark.slow

W, H = 960, 540
COLOURS = {"tl": (0, 0, 255), "tr": (0, 255, 0), "bl": (255, 0, 0), "br": (255, 255, 255)}


def quadrants() -> np.ndarray:
    return http_quadrants(W, H)  # red, green / blue, white: COLOURS


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    reason = missing()
    if reason:
        pytest.skip(reason)
    b = Browser(W, H)
    yield b
    b.close()


def screenshot(b: Browser, path: Path) -> np.ndarray:
    b.call("screenshot", path=str(path))
    keep = os.environ.get("MPAR_KEEP_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(keep) / path.name)
    img = cv2.imread(str(path))
    assert img is not None and img.shape == (H, W, 3)
    return img


def colour_at(img: np.ndarray, where: str) -> np.ndarray:
    y = H // 4 if where[0] == "t" else 3 * H // 4
    x = W // 4 if where[1] == "l" else 3 * W // 4
    return img[y - 5 : y + 5, x - 5 : x + 5].reshape(-1, 3).mean(axis=0)


def test_page_shows_frames_goes_fullscreen_and_reports_paint(browser: Browser, tmp_path: Path) -> None:
    sink = HttpSink(port=0)
    pusher = Pusher(sink, quadrants(), fps=30.0)
    try:
        assert browser.call("goto", url=sink.url) == 200
        browser.call("wait", expr="window.mpar && window.mpar.frames >= 5", timeout_ms=15000)
        img = screenshot(browser, tmp_path / "page_frames.png")
        for where, bgr in COLOURS.items():
            assert np.abs(colour_at(img, where) - bgr).max() < 25, where
        st = browser.call("eval", expr="JSON.stringify(window.mpar)")
        assert '"state":"streaming"' in st and '"errors":0' in st
        # fullscreen: the page asks at once (refused without a user gesture) and again on a click
        assert browser.call("eval", expr="window.mpar.fullscreenRequested") is True
        browser.call("click", x=W // 2, y=H // 2)
        assert browser.call(
            "wait", expr="!!document.fullscreenElement && window.mpar.fullscreen", timeout_ms=5000
        )
        # paint reports come back to the server and give capture-to-paint latency
        deadline = time.monotonic() + 10
        while sink.stats()["paint_latency"]["n"] < 10 and time.monotonic() < deadline:
            time.sleep(0.1)
        paint = sink.stats()["paint_latency"]
        assert paint["n"] >= 10 and 0 < paint["median_ms"] < 1000
        logs = browser.call("logs")
        assert not [x for x in logs if x.startswith("pageerror")], logs
    finally:
        pusher.close()
        sink.close()


def test_page_reconnects_after_server_restart(browser: Browser, tmp_path: Path) -> None:
    sink = HttpSink(port=0)
    port = sink.port
    pusher = Pusher(sink, quadrants(), fps=30.0)
    try:
        browser.call("goto", url=sink.url + "?hold=800")
        browser.call("wait", expr="window.mpar.frames >= 3", timeout_ms=15000)
        connects = browser.call("eval", expr="window.mpar.connects")
        pusher.close()
        sink.close()  # the worker's server goes away
        browser.call("wait", expr="window.mpar.state === 'reconnecting'", timeout_ms=10000)
        browser.call("wait", expr="window.mpar.blank === true", timeout_ms=5000)
        img = screenshot(browser, tmp_path / "page_blank.png")
        assert img[: H - 40].max() < 30  # no stale overlay left on the wall (the corner has a status text)
        green = np.zeros((H, W, 3), np.uint8)
        green[:] = (0, 200, 0)
        sink = HttpSink(port=port)  # and comes back on the same port
        pusher = Pusher(sink, green, fps=30.0)
        browser.call(
            "wait", expr=f"window.mpar.connects > {connects} && !window.mpar.blank", timeout_ms=15000
        )
        browser.call("wait", expr="window.mpar.state === 'streaming'", timeout_ms=5000)
        time.sleep(0.3)
        img = screenshot(browser, tmp_path / "page_reconnected.png")
        assert np.abs(img[H // 2, W // 2].astype(int) - (0, 200, 0)).max() < 25
    finally:
        pusher.close()
        sink.close()


def test_token_page_in_browser(browser: Browser, tmp_path: Path) -> None:
    sink = HttpSink(port=0, token="tok-123")
    pusher = Pusher(sink, quadrants(), fps=30.0)
    try:
        assert browser.call("goto", url=sink.url.split("?")[0]) == 403
        assert browser.call("goto", url=sink.url) == 200
        browser.call("wait", expr="window.mpar.frames >= 2", timeout_ms=15000)
    finally:
        pusher.close()
        sink.close()
