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

from mpar_addon.io.http import HttpSink

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "tools" / "browser"))
from client import Browser, missing  # noqa: E402

from tests.io.test_http import (
    Pusher,  # noqa: E402  (tests/ is on sys.path under pytest)
    simple_display,  # noqa: E402
)
from tests.io.test_http import quadrants as http_quadrants  # noqa: E402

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


def screenshot_any(b: Browser, path: Path, shape: tuple[int, int]) -> np.ndarray:
    b.call("screenshot", path=str(path))
    keep = os.environ.get("MPAR_KEEP_SCREENSHOTS")
    if keep:
        Path(keep).mkdir(parents=True, exist_ok=True)
        shutil.copy(path, Path(keep) / path.name)
    img = cv2.imread(str(path))
    assert img is not None and img.shape[:2] == shape
    return img


def screenshot(b: Browser, path: Path) -> np.ndarray:
    return screenshot_any(b, path, (H, W))


def colour_at(img: np.ndarray, where: str) -> np.ndarray:
    y = H // 4 if where[0] == "t" else 3 * H // 4
    x = W // 4 if where[1] == "l" else 3 * W // 4
    return img[y - 5 : y + 5, x - 5 : x + 5].reshape(-1, 3).mean(axis=0)


@pytest.mark.parametrize("mode", ["vector", "mjpeg"])
def test_page_shows_frames_goes_fullscreen_and_reports_paint(
    browser: Browser, tmp_path: Path, mode: str
) -> None:
    # in vector mode a frame pushed without a display list is sent whole (JPEG) on the vector stream
    sink = HttpSink(port=0, mode=mode)
    pusher = Pusher(sink, quadrants(), fps=30.0)
    try:
        assert browser.call("goto", url=sink.url) == 200
        browser.call("wait", expr="window.mpar && window.mpar.frames >= 5", timeout_ms=15000)
        img = screenshot(browser, tmp_path / f"page_frames_{mode}.png")
        for where, bgr in COLOURS.items():
            assert np.abs(colour_at(img, where) - bgr).max() < 25, where
        st = browser.call("eval", expr="JSON.stringify(window.mpar)")
        assert '"state":"streaming"' in st and '"errors":0' in st
        assert f'"mode":"{mode}"' in st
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


@pytest.mark.parametrize("mode", ["vector", "mjpeg"])
def test_page_reconnects_after_server_restart(browser: Browser, tmp_path: Path, mode: str) -> None:
    sink = HttpSink(port=0, mode=mode)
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
        img = screenshot(browser, tmp_path / f"page_blank_{mode}.png")
        assert img[: H - 40].max() < 30  # no stale overlay left on the wall (the corner has a status text)
        green = np.zeros((H, W, 3), np.uint8)
        green[:] = (0, 200, 0)
        sink = HttpSink(port=port, mode=mode)  # and comes back on the same port
        # a display list (green fill, line, text, raster patch, markers) with the same frame
        pusher = Pusher(sink, green, fps=30.0, meta={"display": simple_display(W, H, (0, 200, 0))})
        browser.call(
            "wait", expr=f"window.mpar.connects > {connects} && !window.mpar.blank", timeout_ms=15000
        )
        browser.call("wait", expr="window.mpar.state === 'streaming'", timeout_ms=5000)
        time.sleep(0.3)
        img = screenshot(browser, tmp_path / f"page_reconnected_{mode}.png")
        assert np.abs(img[H // 2, W // 2].astype(int) - (0, 200, 0)).max() < 25
        if mode == "vector":  # the raster patch was sent again on the new connection and drawn
            assert browser.call("eval", expr="window.mpar.patches") >= 1
            assert np.abs(img[160, 220].astype(int) - (255, 0, 0)).max() < 25
    finally:
        pusher.close()
        sink.close()


def test_token_page_in_browser(browser: Browser, tmp_path: Path) -> None:
    sink = HttpSink(port=0, token="tok-1234567890abcdef")
    pusher = Pusher(sink, quadrants(), fps=30.0)
    try:
        assert browser.call("goto", url=sink.url.split("?")[0]) == 403
        assert browser.call("goto", url=sink.url) == 200
        browser.call("wait", expr="window.mpar.frames >= 2", timeout_ms=15000)
    finally:
        pusher.close()
        sink.close()


# ---------------------------------------------------------------------------------------------
# The vector page against the worker's own raster frame


def session_frame_with_every_primitive() -> tuple[np.ndarray, object]:
    """A real session's projector frame and display list on the simulated rig: the pipes scene's
    overlay (lines, a dashed line, a filled outlined duct, labels) plus a raster image."""
    from mpar_addon.overlay import Overlay, Polygon, Polyline, Raster, Text
    from mpar_addon.scene import load_scene
    from mpar_addon.session import ProjectionSession

    sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "bench"))
    from soak_site import SCENE, LiveRig, prerender_wall_views

    scene = load_scene(SCENE)
    img = np.zeros((60, 90, 3), np.uint8)
    img[:] = (30, 140, 240)
    cv2.circle(img, (45, 30), 22, (255, 255, 255), -1)
    extra = [
        Raster(img, (1250.0, 1250.0, 1550.0, 1450.0)),
        Polyline([[900, 1450], [1300, 1350], [1350, 1700]], color=(0, 200, 255), width_mm=8, closed=True),
        Polygon([[1700, 900], [1950, 950], [1850, 1150]], color=(200, 60, 60)),
        Text("MPAR 42", [500, 1000], height_mm=60, color=(255, 255, 255)),
    ]
    overlay = Overlay(list(scene.overlay.primitives) + extra)
    intr = scene.camera_intrinsics or scene.rig.camera
    session = ProjectionSession(scene.layout, scene.projector_size, intr, overlay, scene.session_config())
    camera = LiveRig(prerender_wall_views(3, cache_dir=None), fps=1000.0)
    result = None
    for k in range(8):
        f = camera.read()
        result = session.step(f.image, k / 60)
        camera.observe_output(result.projector_frame.copy())
    assert result.diag.state == "fresh", result.diag
    kinds = {op.kind for op in result.display.ops}
    assert kinds == {"polyline", "polygon", "text", "raster"}, kinds
    return result.projector_frame.copy(), result.display


def compare_with_frame(shot: np.ndarray, frame: np.ndarray, display) -> dict:
    """How the page's picture agrees with the worker's raster frame (see the test's asserts)."""
    from mpar_addon.tags import CELLS_BLACK

    h, w = frame.shape[:2]
    q = display.quiet_px
    tiles_exact = []
    for t in display.tiles:
        s = CELLS_BLACK * t.cell_px
        x0, y0 = max(t.x0 - q, 0), max(t.y0 - q, 0)
        x1, y1 = min(t.x0 + s + q, w), min(t.y0 + s + q, h)
        tiles_exact.append(bool(np.array_equal(shot[y0:y1, x0:x1], frame[y0:y1, x0:x1])))
    text = np.zeros((h, w), bool)
    for op in display.ops:
        if op.kind == "text":
            x0, y0, x1, y1 = op.bbox
            text[y0:y1, x0:x1] = True
    lit_f, lit_s = frame.max(axis=2) > 96, shot.max(axis=2) > 96
    a, b = lit_f & ~text, lit_s & ~text
    k3 = np.ones((3, 3), np.uint8)
    near_b = cv2.dilate(b.astype(np.uint8), k3).astype(bool)
    near_a = cv2.dilate(a.astype(np.uint8), k3).astype(bool)
    both = cv2.erode((a & b).astype(np.uint8), k3).astype(bool)  # away from edges
    colour_err = np.abs(shot.astype(int) - frame.astype(int))[both].mean() if both.any() else 0.0
    return {
        "tiles_exact": tiles_exact,
        "iou": float((a & b).sum() / max((a | b).sum(), 1)),
        "frame_lit_not_near_page": float((a & ~near_b).sum() / max(a.sum(), 1)),
        "page_lit_not_near_frame": float((b & ~near_a).sum() / max(b.sum(), 1)),
        "colour_err": float(colour_err),
        "text_lit_frame": int((lit_f & text).sum()),
        "text_lit_page": int((lit_s & text).sum()),
        "page_lit_outside_everything": int((lit_s & ~near_a & ~text).sum()),
    }


def test_vector_page_paints_the_session_frame(tmp_path: Path) -> None:
    reason = missing()
    if reason:
        pytest.skip(reason)
    frame, display = session_frame_with_every_primitive()
    fh, fw = frame.shape[:2]
    sink = HttpSink(port=0, mode="vector")
    pusher = Pusher(sink, frame, fps=20.0, meta={"display": display})
    try:
        with Browser(fw, fh) as b:  # 1:1, so the screenshot is the canvas pixel for pixel
            b.call("goto", url=sink.url)
            b.call("wait", expr="window.mpar && window.mpar.frames >= 3", timeout_ms=20000)
            st = b.call("eval", expr="JSON.stringify(window.mpar)")
            assert '"renderer":"vector"' in st and '"errors":0' in st and '"fallbackFrames":0' in st, st
            assert b.call("eval", expr="window.mpar.patches") >= 1  # the raster came as a patch
            shot = screenshot_any(b, tmp_path / "vector_vs_frame.png", (fh, fw))
        cv2.imwrite(str(tmp_path / "worker_frame.png"), frame)
    finally:
        pusher.close()
        sink.close()
    c = compare_with_frame(shot, frame, display)
    print(
        "vector page vs the worker frame:",
        {k: v for k, v in c.items() if k != "tiles_exact"},
        sum(c["tiles_exact"]),
        "tiles exact",
    )
    assert all(c["tiles_exact"]) and len(c["tiles_exact"]) >= 4, c  # markers pixel for pixel
    assert c["iou"] > 0.97, c  # lines, fills, raster: the same lit pixels...
    assert c["frame_lit_not_near_page"] < 0.002 and c["page_lit_not_near_frame"] < 0.002, c  # ...within 1 px
    assert c["colour_err"] < 12, c
    # text: another font, in the same place (both light up the label's box, nothing outside it)
    assert c["text_lit_page"] > 0.4 * c["text_lit_frame"] > 0, c
    assert c["page_lit_outside_everything"] == 0, c
    # the sink's vector stream is small: a few KiB instead of a ~200 KiB JPEG
    assert 0 < sink.stats()["vector_bytes"] < 16 * 1024
