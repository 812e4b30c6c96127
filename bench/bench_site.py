"""Benchmark: camera capture -> projector output latency of the whole worker, per output.

    .venv/bin/python bench/bench_site.py                 # 10 s per run
    .venv/bin/python bench/bench_site.py --seconds 5 --no-browser

The simulated rig's camera (1280x720) runs live at up to ``--fps`` (default 60) from pre-rendered
wall views plus the projector frame the worker pushed last (``bench/soak_site.py``'s
:class:`LiveRig`, cache in ``out/soak/``), through the real worker loop
(``mpar_addon.worker.loop.run_loop``: boundary checks, ``ProjectionSession.step``, push) into each sink at
1920x1080.  "Capture" is the moment the camera frame was ready, so rendering is not counted but
everything the worker does is.

Measured (median / p95, milliseconds):

* the session step alone (the reference every output latency contains);
* window sink, SDL dummy driver and, when installed, a real X server (Xvfb): capture -> flipped;
* http sink with a raw socket client, both modes: capture -> published (vector: the display
  list packed; mjpeg: JPEG encoded), and -> written to the socket;
* http sink to headless Chromium (``tools/browser``): capture -> painted by the page (the page's
  own report, on the worker's clock), for page variants: the vector page (it draws the display
  list on a 2D canvas; also with a ``desynchronized`` canvas), and the MJPEG page with a
  ``bitmaprenderer`` canvas, the 2D ``drawImage`` canvas, JPEG quality 85 (default) and 70.  The
  page's JPEG decode or vector draw time and the lag to the next animation frame (when the
  compositor has presented it) are shown too.

The first block ("output path alone") pushes one real projector frame of the rig (with its
display list) at ``--fps`` with the capture time set at push: the sink and the page without the
session.  The second runs the whole worker.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import sys
import threading
import time
from pathlib import Path
from typing import Any

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
for p in (REPO, REPO / "bench", REPO / "tools" / "browser"):
    if str(p) not in sys.path:
        sys.path.insert(0, str(p))

from bench_io import Drain, xvfb_display  # noqa: E402
from soak_site import SCENE, LiveRig, prerender_wall_views  # noqa: E402

from mpar_addon.scene import load_scene  # noqa: E402
from mpar_addon.session import ProjectionSession  # noqa: E402
from mpar_addon.worker.loop import run_loop  # noqa: E402

W, H = 1920, 1080


def ms(values: Any) -> str:
    v = np.asarray(values, dtype=np.float64) * 1e3
    if v.size == 0:
        return "      n/a /     n/a"
    return f"{np.median(v):7.1f} / {np.percentile(v, 95):7.1f}"


def make_session() -> ProjectionSession:
    scene = load_scene(SCENE)
    intr = scene.camera_intrinsics or scene.rig.camera
    return ProjectionSession(scene.layout, scene.projector_size, intr, scene.overlay, scene.session_config())


def run_for(sink: Any, frames: Any, fps: float, seconds: float, warmup_s: float = 1.5) -> dict:
    """Replay the camera at ``fps`` through a fresh session into ``sink`` for ``seconds``."""
    session = make_session()
    camera = LiveRig(frames, fps)
    stop = threading.Event()
    lat0 = {"n": None}

    def reset_after_warmup() -> None:
        if not stop.wait(warmup_s):
            lat0["n"] = sink.latency.count  # measure from here on
            type(sink.latency).__init__(sink.latency)
            if hasattr(sink, "send_latency"):
                type(sink.send_latency).__init__(sink.send_latency)
                type(sink.paint_latency).__init__(sink.paint_latency)
        stop.wait(seconds)
        stop.set()

    timer = threading.Thread(target=reset_after_warmup, daemon=True)
    timer.start()
    res = run_loop(camera, sink, session, status_interval_s=0, stop=stop, handle_signals=False)
    timer.join()
    time.sleep(0.7)  # the last paint reports
    n_steps = len(res.step_ms)
    return {
        "res": res,
        "step_s": np.array(list(res.step_ms)[n_steps // 5 :]) / 1e3,
        "wait_s": np.array(list(res.wait_ms)[n_steps // 5 :]) / 1e3,
        "latency": sink.latency.values_s(),
        "fps_out": sink.stats()["latency"]["fps"],
        "loop_fps": res.frames / res.wall_clock_s,
        "states": res.states,
    }


def bench_window(frames: Any, fps: float, seconds: float, driver: str) -> dict | None:
    try:
        from mpar_addon.io.window import WindowSink
    except ImportError:
        return None
    sink = WindowSink(0, driver=driver, size=(W, H), vsync=False)
    try:
        r = run_for(sink, frames, fps, seconds)
        r["size"] = sink.window_size
    finally:
        sink.close()
    return r


def bench_http(frames: Any, fps: float, seconds: float, mode: str = "mjpeg") -> dict:
    from mpar_addon.io.http import HttpSink

    sink = HttpSink(port=0, mode=mode)
    drain = Drain(sink.port, "/stream" if mode == "mjpeg" else "/vector")
    try:
        time.sleep(0.2)
        r = run_for(sink, frames, fps, seconds)
        r["sent"] = sink.send_latency.values_s()
        st = sink.stats()
        r["encode"] = (sink.encode_time if mode == "mjpeg" else sink.vector_encode_time).values_s()
        r["kb"] = (st["jpeg_bytes"] if mode == "mjpeg" else st["vector_bytes"]) / 1024
    finally:
        drain.close()
        sink.close()
    return r


class _RigCapture:
    """The live rig behind a ``cv2.VideoCapture``'s interface: ``grab`` waits for the next frame
    (at the rig's rate) and renders it, so :class:`~mpar_addon.io.sources.CaptureSource` runs its
    real capture thread (newest frame only, stale ones dropped and counted) on it."""

    def __init__(self, rig: LiveRig) -> None:
        self.rig = rig
        self._image: np.ndarray | None = None

    def isOpened(self) -> bool:  # noqa: N802 - OpenCV's names
        return True

    def grab(self) -> bool:
        f = self.rig.read(None)
        self._image = None if f is None else f.image
        return self._image is not None

    def retrieve(self) -> tuple[bool, np.ndarray | None]:
        return self._image is not None, self._image

    def get(self, prop: int) -> float:
        return self.rig.fps if prop == cv2.CAP_PROP_FPS else 0.0

    def set(self, prop: int, value: float) -> bool:
        return False

    def release(self) -> None:
        pass

    def getBackendName(self) -> str:  # noqa: N802
        return "simulated rig"


def bench_capture_wait(frames: Any, fps: float, seconds: float) -> dict:
    """The whole loop with the camera on its own capture thread (as a real camera is read): how
    much capture -> push adds to the session step, and how many stale frames were dropped."""
    from mpar_addon.io.sinks import NullSink
    from mpar_addon.io.sources import CaptureSource

    rig = LiveRig(frames, fps)

    class RigCamera(CaptureSource):
        def observe_output(self, projector_frame: np.ndarray) -> None:  # closed loop: the wall lit
            rig.observe_output(projector_frame)

    camera = RigCamera("rtsp://simulated-rig", capture_factory=lambda *_: _RigCapture(rig))
    stop = threading.Event()
    timer = threading.Timer(seconds, stop.set)
    timer.start()
    try:
        res = run_loop(
            camera, NullSink(), make_session(), status_interval_s=0, stop=stop, handle_signals=False
        )
    finally:
        timer.cancel()
        camera.close()
    skip = len(res.wait_ms) // 5  # warm-up
    return {
        "wait_s": np.array(list(res.wait_ms)[skip:]) / 1e3,
        "step_s": np.array(list(res.step_ms)[skip:]) / 1e3,
        "dropped": res.camera_dropped,
        "frames": res.frames,
        "captured": rig.delivered,
    }


# (label, mode, page query) of the page variants
VARIANTS = {
    "vector": ("vector", "vector", {}),
    "vector-desync": ("vector, desynchronized canvas", "vector", {"desync": 1}),
    "bmr85": ("mjpeg bitmaprenderer, q85", "mjpeg", {}),
    "2d85": ("mjpeg 2d canvas, q85", "mjpeg", {"canvas": "2d"}),
    "bmr70": ("mjpeg bitmaprenderer, q70", "mjpeg", {}),
}
QUALITY = {"bmr70": 70}
_PAGE_EXPR = (
    "({d: window.mpar.decodeMs, w: window.mpar.drawMs, p: window.mpar.presentLagMs, "
    "r: window.mpar.renderer, f: window.mpar.painted, e: window.mpar.errors})"
)


def _page_info(page: dict) -> dict:
    return {
        "decode_ms": page["d"],
        "draw_ms": page["w"],
        "present_lag_ms": page["p"],
        "renderer": page["r"],
        "page_errors": page["e"],
    }


def _sink_for(variant: str) -> Any:
    from mpar_addon.io.http import HttpSink

    _label, mode, _q = VARIANTS[variant]
    return HttpSink(port=0, mode=mode, jpeg_quality=QUALITY.get(variant, 85))


def _encode_stats(sink: Any) -> tuple[np.ndarray, float]:
    st = sink.stats()
    if sink.mode == "vector":
        return sink.vector_encode_time.values_s(), st["vector_bytes"] / 1024
    return sink.encode_time.values_s(), st["jpeg_bytes"] / 1024


def bench_browser(frames: Any, fps: float, seconds: float, variant: str) -> dict | None:
    from client import Browser, missing

    if missing():
        return None
    sink = _sink_for(variant)
    try:
        with Browser(W, H) as b:
            b.call("goto", url=sink.page_url(**VARIANTS[variant][2]))
            out: dict[str, Any] = {}

            def go() -> None:
                out.update(run_for(sink, frames, fps, seconds))

            th = threading.Thread(target=go, daemon=True)
            th.start()
            b.call("wait", expr="window.mpar && window.mpar.frames >= 3", timeout_ms=30000, timeout_s=40)
            th.join(seconds + 60)
            page = b.call("eval", expr=_PAGE_EXPR)
            enc, kb = _encode_stats(sink)
            out.update(
                paint=sink.paint_latency.values_s(),
                sent=sink.send_latency.values_s(),
                encode=enc,
                kb=kb,
                version=b.version,
                **_page_info(page),
            )
            return out
    finally:
        sink.close()


def projector_frame_of_the_rig(views: Any) -> tuple[np.ndarray, Any]:
    """A real projector frame (overlay and markers) and its display list, for the output-only runs."""
    session = make_session()
    camera = LiveRig(views, 1000.0)
    out = None
    for k in range(20):
        f = camera.read()
        res = session.step(f.image, k / 60)
        out = res.projector_frame.copy()
        camera.observe_output(out)
    return out, res.display


def bench_page_only(frame: np.ndarray, display: Any, fps: float, seconds: float, variant: str) -> dict | None:
    """The output path alone: ``frame`` (and its display list) pushed at ``fps``, capture time = push."""
    from client import Browser, missing

    if missing():
        return None
    sink = _sink_for(variant)
    stop = threading.Event()

    def pusher() -> None:
        while not stop.is_set():
            sink.push(frame, {"t_capture_s": time.monotonic(), "display": display})
            stop.wait(1.0 / fps)

    th = threading.Thread(target=pusher, daemon=True)
    th.start()
    try:
        with Browser(W, H) as b:
            b.call("goto", url=sink.page_url(**VARIANTS[variant][2]))
            b.call("wait", expr="window.mpar && window.mpar.frames >= 5", timeout_ms=30000, timeout_s=40)
            for stats in (sink.paint_latency, sink.send_latency, sink.encode_time, sink.vector_encode_time):
                type(stats).__init__(stats)
            time.sleep(seconds)
            page = b.call("eval", expr=_PAGE_EXPR)
            time.sleep(0.7)
    finally:
        stop.set()
        th.join(2)
        sink.close()
    enc, kb = _encode_stats(sink)
    return {
        "paint": sink.paint_latency.values_s(),
        "sent": sink.send_latency.values_s(),
        "encode": enc,
        "kb": kb,
        **_page_info(page),
    }


def half_occlusion(views: Any, frames: int, fps: float = 30.0) -> dict:
    """The moving rig with the left half of every camera frame hidden (grey), as the soak's
    ``occlude_half`` fault, deterministically: virtual timestamps at ``fps``, no real time.

    Returns the states and, for frames that were not fresh, the session's reasons."""
    from collections import Counter

    from mpar_addon.frames import Frame

    session = make_session()
    camera = LiveRig(views, 1000.0)
    states: Counter = Counter()
    reasons: Counter = Counter()
    tags, markers = [], []
    for k in range(frames + 10):
        f = camera.read()
        img = f.image
        if k >= 10:  # 10 frames unhidden first, so it starts from a settled pose
            img = img.copy()
            img[:, : img.shape[1] // 2] = 128
        res = session.step(Frame(img, f.timestamp_s).image, k / fps)
        camera.observe_output(res.projector_frame.copy())
        if k < 10:
            continue
        d = res.diag
        states[d.state] += 1
        if d.state == "fresh":
            tags.append(d.tags_used)
            markers.append(d.markers_used)
        elif d.reason:
            reasons[re.sub(r"\d+(\.\d+)?%?", "N", d.reason)] += 1
    return {
        "states": dict(states),
        "reasons": dict(reasons.most_common(6)),
        "tags_median": float(np.median(tags)) if tags else None,
        "markers_median": float(np.median(markers)) if markers else None,
    }


def screens(views: Any, out_dir: Path) -> list[str]:
    """One projector frame of the rig as the worker draws it, as the window sink shows it under
    Xvfb, and as the page paints it in both modes: PNGs in ``out_dir``; returns one line each."""
    import subprocess

    from client import Browser, missing

    from mpar_addon.io.http import HttpSink

    out_dir = out_dir.resolve()  # the browser driver runs in tools/browser
    out_dir.mkdir(parents=True, exist_ok=True)
    frame, display = projector_frame_of_the_rig(views)
    cv2.imwrite(str(out_dir / "worker_frame.png"), frame)
    lines = [f"{out_dir / 'worker_frame.png'}: the worker's projector frame"]

    def agree(path: Path) -> str:
        shot = cv2.imread(str(path))
        if shot is None or shot.shape != frame.shape:
            return f"size {None if shot is None else shot.shape[:2]}"
        a, b = frame.max(axis=2) > 96, shot.max(axis=2) > 96
        exact = float(np.mean(np.all(shot == frame, axis=2)))
        return f"lit-pixel IoU {(a & b).sum() / max((a | b).sum(), 1):.3f}, pixels identical {exact:.1%}"

    with xvfb_display() as disp:
        try:
            if disp is None:
                raise RuntimeError("Xvfb not installed")
            from mpar_addon.io.window import WindowSink

            sink = WindowSink(0, driver="x11", size=(W, H))
            try:
                for _ in range(5):
                    sink.push(frame, {"t_capture_s": time.monotonic()})
                    time.sleep(0.1)
                path = out_dir / "window_xvfb.png"
                subprocess.run(
                    ["import", "-display", disp, "-window", "root", str(path)],
                    check=True,
                    timeout=30,
                    capture_output=True,
                )
                lines.append(f"{path}: window sink under Xvfb ({agree(path)})")
            finally:
                sink.close()
        except Exception as exc:  # noqa: BLE001 - a missing tool skips that picture
            lines.append(f"window under Xvfb: skipped ({exc})")
    if missing() is None:
        for mode in ("vector", "mjpeg"):
            sink = HttpSink(port=0, mode=mode)
            stop = threading.Event()

            def push(sink: Any = sink, stop: threading.Event = stop) -> None:
                while not stop.is_set():
                    sink.push(frame, {"t_capture_s": time.monotonic(), "display": display})
                    stop.wait(1 / 30)

            th = threading.Thread(target=push, daemon=True)
            th.start()
            try:
                with Browser(W, H) as b:
                    b.call("goto", url=sink.url)
                    b.call(
                        "wait", expr="window.mpar && window.mpar.frames >= 5", timeout_ms=30000, timeout_s=40
                    )
                    path = out_dir / f"page_{mode}.png"
                    b.call("screenshot", path=str(path))
                lines.append(f"{path}: the browser page, {mode} ({agree(path)})")
            finally:
                stop.set()
                th.join(2)
                sink.close()
    return lines


def _page_note(b: dict) -> str:
    if b["renderer"] == "vector":
        work = "draw n/a" if b["draw_ms"] is None else f"draw {b['draw_ms']:.1f}"
    else:
        work = "decode n/a" if b["decode_ms"] is None else f"decode {b['decode_ms']:.1f}"
    lag = "n/a" if b["present_lag_ms"] is None else f"{b['present_lag_ms']:.1f}"
    errs = f", PAGE ERRORS {b['page_errors']}" if b.get("page_errors") else ""
    return f"{work}, +{lag} to next frame, {b['kb']:.1f} KiB{errs}"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each run")
    ap.add_argument("--fps", type=float, default=60.0, help="replayed camera rate")
    ap.add_argument("--loop-frames", type=int, default=240, help="pre-rendered wall views (cached)")
    ap.add_argument("--no-window", action="store_true")
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument(
        "--half-occlusion",
        type=int,
        default=0,
        metavar="N",
        help="only: N frames of the moving rig with half of each camera frame hidden (states, reasons)",
    )
    ap.add_argument(
        "--screens", metavar="DIR", help="only: write the pictures (worker frame, window, page) to DIR"
    )
    ap.add_argument(
        "--quick", action="store_true", help="whole worker: the vector and the default MJPEG page only"
    )
    ap.add_argument(
        "--capture-wait",
        action="store_true",
        help="only: capture -> push minus the session step, camera on its own thread (newest frame only)",
    )
    args = ap.parse_args()

    frames = prerender_wall_views(args.loop_frames)
    if args.screens:
        for line in screens(frames, Path(args.screens)):
            print(line)
        return
    if args.capture_wait:
        r = bench_capture_wait(frames, args.fps, args.seconds)
        print(
            f"camera at {args.fps:g} fps on its own capture thread (newest frame only) -> session -> null sink:"
        )
        print("                                                  median / p95 [ms]")
        print(f"{'  session step':<48}{ms(r['step_s'])}")
        print(f"{'  capture -> push minus the session step':<48}{ms(r['wait_s'])}")
        print(
            f"  {r['frames']} frames through the session of {r['captured']} captured; "
            f"stale frames dropped by the source: {r['dropped']}"
        )
        print(
            f"reproduce: .venv/bin/python bench/bench_site.py --capture-wait --seconds {args.seconds:g} --fps {args.fps:g}"
        )
        return
    if args.half_occlusion:
        r = half_occlusion(frames, args.half_occlusion)
        n = sum(r["states"].values())
        print(f"half of the camera frame hidden, moving rig, {n} frames at 30 frames/s (virtual clock):")
        print("  " + ", ".join(f"{k} {v} ({v / n:.0%})" for k, v in sorted(r["states"].items())))
        print(f"  fresh frames rest on median {r['tags_median']} wall tags, {r['markers_median']} markers")
        for why, count in r["reasons"].items():
            print(f"  not fresh, {count}x: {why}")
        print(f"reproduce: .venv/bin/python bench/bench_site.py --half-occlusion {args.half_occlusion}")
        return
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"MPAR site bench: 1280x720 camera replayed at {args.fps:g} fps -> session -> {W}x{H} projector output"
    )
    print(
        f"python {platform.python_version()}, opencv {cv2.__version__}, {os.cpu_count()} cores, load {load}"
    )
    print("                                                  median / p95 [ms]   notes")

    def row(label: str, values: Any, note: str = "") -> None:
        print(f"{label:<48}{ms(values)}   {note}")

    for mode in ("vector", "mjpeg"):
        r = bench_http(frames, args.fps, args.seconds, mode)
        st = r["states"]
        fresh = st["fresh"] / max(sum(st.values()), 1)
        row(
            f"session step (reference; {mode} run)",
            r["step_s"],
            f"loop {r['loop_fps']:.1f} frames/s (camera render included), {fresh:.0%} fresh",
        )
        what = "display list packed" if mode == "vector" else "JPEG published"
        row(
            f"http {mode:<6} capture -> {what}",
            r["latency"],
            f"{r['fps_out']:.1f} fps out, {r['kb']:.1f} KiB",
        )
        row(
            f"http {mode:<6} capture -> written to the socket",
            r["sent"],
            f"{'pack' if mode == 'vector' else 'encode'} {ms(r['encode']).strip()}",
        )
        row(
            f"http {mode:<6} capture -> push minus the step",
            r["wait_s"],
            "(the loop's own wait, checks, push)",
        )

    if not args.no_window:
        w = bench_window(frames, args.fps, args.seconds, "dummy")
        if w:
            row(
                f"window capture -> flipped (SDL dummy {w['size'][0]}x{w['size'][1]})",
                w["latency"],
                f"{w['fps_out']:.1f} fps out; step {ms(w['step_s']).strip()}",
            )
        with xvfb_display() as display:
            if display is None:
                print("window under Xvfb: skipped (Xvfb not installed)")
            else:
                w = bench_window(frames, args.fps, args.seconds, "x11")
                if w:
                    row(
                        f"window capture -> flipped (Xvfb x11 {w['size'][0]}x{w['size'][1]})",
                        w["latency"],
                        f"{w['fps_out']:.1f} fps out; step {ms(w['step_s']).strip()}",
                    )

    if not args.no_browser:
        frame, display = projector_frame_of_the_rig(frames)
        print(
            f"output path alone (a projector frame of the rig pushed at {args.fps:g} fps, capture time = push):"
        )
        for variant in ("vector", "vector-desync", "bmr85", "2d85", "bmr70"):
            b = bench_page_only(frame, display, args.fps, args.seconds, variant)
            if b is None:
                break
            row(
                f"  push -> painted ({VARIANTS[variant][0]})",
                b["paint"],
                f"{'pack' if b['renderer'] == 'vector' else 'encode'} {ms(b['encode']).strip()}, "
                f"sent {ms(b['sent']).strip()}, " + _page_note(b),
            )
        print("whole worker (camera replay -> session -> http -> page):")
        variants = (
            ["vector", "bmr85"] if args.quick else ["vector", "vector-desync", "bmr85", "2d85", "bmr70"]
        )
        for variant in variants:
            b = bench_browser(frames, args.fps, args.seconds, variant)
            if b is None:
                print("browser paint: skipped (run scripts/ci_system_deps.sh)")
                break
            step_med = float(np.median(b["step_s"]) * 1e3) if len(b["step_s"]) else float("nan")
            paint_med = float(np.median(b["paint"]) * 1e3) if len(b["paint"]) else float("nan")
            row(
                f"browser capture -> painted ({VARIANTS[variant][0]})",
                b["paint"],
                f"= {paint_med / step_med:.1f} x its step {ms(b['step_s']).strip()}, sent {ms(b['sent']).strip()}, "
                + _page_note(b),
            )
        print(
            "  (headless Chromium, software rendering; 'painted' = the page's frame containing it was rendered)"
        )
    print(f"load average at the end: {', '.join(f'{x:.1f}' for x in os.getloadavg())}")
    print(f"reproduce: .venv/bin/python bench/bench_site.py --seconds {args.seconds:g} --fps {args.fps:g}")


if __name__ == "__main__":
    main()
