"""Benchmark: camera capture -> projector output latency of the whole worker, per output.

    .venv/bin/python bench/bench_site.py                 # 10 s per run
    .venv/bin/python bench/bench_site.py --seconds 5 --no-browser

The simulated rig's camera (1280x720) runs live at up to ``--fps`` (default 60) from pre-rendered
wall views plus the projector frame the worker pushed last (``bench/soak_site.py``'s
:class:`LiveRig`, cache in ``out/soak/``), through the real worker loop
(``run_projection.run_loop``: boundary checks, ``ProjectionSession.step``, push) into each sink at
1920x1080.  "Capture" is the moment the camera frame was ready, so rendering is not counted but
everything the worker does is.

Measured (median / p95, milliseconds):

* the session step alone (the reference every output latency contains);
* window sink, SDL dummy driver and, when installed, a real X server (Xvfb): capture -> flipped;
* http sink with a raw socket client: capture -> JPEG published, and -> written to the socket;
* http sink to headless Chromium (``tools/browser``): capture -> painted by the page (the page's
  own report, on the worker's clock), for page variants: ``bitmaprenderer`` canvas (default) and
  the 2D ``drawImage`` canvas, JPEG quality 85 (default) and 70.  The page's JPEG decode time and
  the lag to the next animation frame (when the compositor has presented it) are shown too.
"""

from __future__ import annotations

import argparse
import os
import platform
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

from bench_io import Drain, start_xvfb  # noqa: E402
from soak_site import SCENE, LiveRig, prerender_wall_views  # noqa: E402

import run_projection  # noqa: E402
from mpar_addon.scene import load_scene  # noqa: E402
from mpar_addon.session import ProjectionSession  # noqa: E402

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
    res = run_projection.run_loop(camera, sink, session, status_interval_s=0, stop=stop, handle_signals=False)
    timer.join()
    time.sleep(0.7)  # the last paint reports
    n_steps = len(res.step_ms)
    return {
        "res": res,
        "step_s": np.array(list(res.step_ms)[n_steps // 5 :]) / 1e3,
        "latency": sink.latency.values_s(),
        "fps_out": sink.stats()["latency"]["fps"],
        "loop_fps": res.frames / res.wall_clock_s,
        "states": res.states,
    }


def bench_window(frames: Any, fps: float, seconds: float, driver: str) -> dict | None:
    try:
        from mpar_addon.window_sink import WindowSink
    except ImportError:
        return None
    sink = WindowSink(0, driver=driver, size=(W, H), vsync=False)
    try:
        r = run_for(sink, frames, fps, seconds)
        r["size"] = sink.window_size
    finally:
        sink.close()
    return r


def bench_http(frames: Any, fps: float, seconds: float) -> dict:
    from mpar_addon.http_sink import HttpSink

    sink = HttpSink(port=0)
    drain = Drain(sink.port)
    try:
        time.sleep(0.2)
        r = run_for(sink, frames, fps, seconds)
        r["sent"] = sink.send_latency.values_s()
        r["encode"] = sink.encode_time.values_s()
        r["jpeg_kb"] = sink.stats()["jpeg_bytes"] / 1024
    finally:
        drain.close()
        sink.close()
    return r


def bench_browser(frames: Any, fps: float, seconds: float, canvas: str, quality: int) -> dict | None:
    from client import Browser, missing

    from mpar_addon.http_sink import HttpSink

    if missing():
        return None
    sink = HttpSink(port=0, jpeg_quality=quality)
    try:
        with Browser(W, H) as b:
            b.call("goto", url=sink.url + ("?canvas=2d" if canvas == "2d" else ""))
            out: dict[str, Any] = {}

            def go() -> None:
                out.update(run_for(sink, frames, fps, seconds))

            th = threading.Thread(target=go, daemon=True)
            th.start()
            b.call("wait", expr="window.mpar && window.mpar.frames >= 3", timeout_ms=30000, timeout_s=40)
            th.join(seconds + 60)
            page = b.call(
                "eval",
                expr="({d: window.mpar.decodeMs, p: window.mpar.presentLagMs, r: window.mpar.renderer, f: window.mpar.painted})",
            )
            out.update(
                paint=sink.paint_latency.values_s(),
                sent=sink.send_latency.values_s(),
                encode=sink.encode_time.values_s(),
                jpeg_kb=sink.stats()["jpeg_bytes"] / 1024,
                decode_ms=page["d"],
                present_lag_ms=page["p"],
                renderer=page["r"],
                version=b.version,
            )
            return out
    finally:
        sink.close()


def projector_frame_of_the_rig(views: Any) -> np.ndarray:
    """A real projector frame (overlay and markers) for the output-only runs."""
    session = make_session()
    camera = LiveRig(views, 1000.0)
    out = None
    for k in range(20):
        f = camera.read()
        out = session.step(f.image, k / 60).projector_frame.copy()
        camera.observe_output(out)
    return out


def bench_page_only(frame: np.ndarray, fps: float, seconds: float, canvas: str, quality: int) -> dict | None:
    """The output path alone: ``frame`` pushed at ``fps`` with its capture time set at push."""
    from client import Browser, missing

    from mpar_addon.http_sink import HttpSink

    if missing():
        return None
    sink = HttpSink(port=0, jpeg_quality=quality)
    stop = threading.Event()

    def pusher() -> None:
        while not stop.is_set():
            sink.push(frame, {"t_capture_s": time.monotonic()})
            stop.wait(1.0 / fps)

    th = threading.Thread(target=pusher, daemon=True)
    th.start()
    try:
        with Browser(W, H) as b:
            b.call("goto", url=sink.url + ("?canvas=2d" if canvas == "2d" else ""))
            b.call("wait", expr="window.mpar && window.mpar.frames >= 5", timeout_ms=30000, timeout_s=40)
            for stats in (sink.paint_latency, sink.send_latency, sink.encode_time):
                type(stats).__init__(stats)
            time.sleep(seconds)
            page = b.call(
                "eval",
                expr="({d: window.mpar.decodeMs, p: window.mpar.presentLagMs, r: window.mpar.renderer})",
            )
            time.sleep(0.7)
    finally:
        stop.set()
        th.join(2)
        sink.close()
    return {
        "paint": sink.paint_latency.values_s(),
        "sent": sink.send_latency.values_s(),
        "encode": sink.encode_time.values_s(),
        "jpeg_kb": sink.stats()["jpeg_bytes"] / 1024,
        "decode_ms": page["d"],
        "present_lag_ms": page["p"],
        "renderer": page["r"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=10.0, help="length of each run")
    ap.add_argument("--fps", type=float, default=60.0, help="replayed camera rate")
    ap.add_argument("--loop-frames", type=int, default=240, help="pre-rendered wall views (cached)")
    ap.add_argument("--no-window", action="store_true")
    ap.add_argument("--no-browser", action="store_true")
    ap.add_argument("--quick", action="store_true", help="browser: the default page only")
    args = ap.parse_args()

    frames = prerender_wall_views(args.loop_frames)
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

    r = bench_http(frames, args.fps, args.seconds)
    st = r["states"]
    fresh = st["fresh"] / max(sum(st.values()), 1)
    row(
        "session step (reference, inside every figure)",
        r["step_s"],
        f"loop {r['loop_fps']:.1f} frames/s (camera render included), {fresh:.0%} fresh",
    )
    row(
        "http  capture -> JPEG published", r["latency"], f"{r['fps_out']:.1f} fps out, {r['jpeg_kb']:.0f} KiB"
    )
    row("http  capture -> written to the client socket", r["sent"], f"encode {ms(r['encode']).strip()}")

    if not args.no_window:
        w = bench_window(frames, args.fps, args.seconds, "dummy")
        if w:
            row(
                f"window capture -> flipped (SDL dummy {w['size'][0]}x{w['size'][1]})",
                w["latency"],
                f"{w['fps_out']:.1f} fps out; step {ms(w['step_s']).strip()}",
            )
        xv = start_xvfb()
        if xv is None:
            print("window under Xvfb: skipped (Xvfb not installed)")
        else:
            proc, display = xv
            old = os.environ.get("DISPLAY")
            os.environ["DISPLAY"] = display
            try:
                w = bench_window(frames, args.fps, args.seconds, "x11")
                if w:
                    row(
                        f"window capture -> flipped (Xvfb x11 {w['size'][0]}x{w['size'][1]})",
                        w["latency"],
                        f"{w['fps_out']:.1f} fps out; step {ms(w['step_s']).strip()}",
                    )
            finally:
                if old is None:
                    os.environ.pop("DISPLAY", None)
                else:
                    os.environ["DISPLAY"] = old
                proc.terminate()
                proc.wait(5)

    if not args.no_browser:
        variants = [("bitmaprenderer", 85), ("2d", 85), ("bitmaprenderer", 70)]
        frame = projector_frame_of_the_rig(frames)
        print("output path alone (a projector frame of the rig pushed at 60 fps, capture time = push):")
        for canvas, q in variants:
            b = bench_page_only(frame, args.fps, args.seconds, canvas, q)
            if b is None:
                break
            dec = "n/a" if b["decode_ms"] is None else f"{b['decode_ms']:.1f}"
            lag = "n/a" if b["present_lag_ms"] is None else f"{b['present_lag_ms']:.1f}"
            row(
                f"  push -> painted ({b['renderer']}, q{q})",
                b["paint"],
                f"encode {ms(b['encode']).strip()}, sent {ms(b['sent']).strip()}, decode {dec}, "
                f"+{lag} to next frame, {b['jpeg_kb']:.0f} KiB",
            )
        print("whole worker (camera replay -> session -> http -> page):")
        variants = (
            [("bitmaprenderer", 85)]
            if args.quick
            else [("bitmaprenderer", 85), ("2d", 85), ("bitmaprenderer", 70)]
        )
        for canvas, q in variants:
            b = bench_browser(frames, args.fps, args.seconds, canvas, q)
            if b is None:
                print("browser paint: skipped (run scripts/ci_system_deps.sh)")
                break
            dec = "n/a" if b["decode_ms"] is None else f"{b['decode_ms']:.1f}"
            lag = "n/a" if b["present_lag_ms"] is None else f"{b['present_lag_ms']:.1f}"
            row(
                f"browser capture -> painted ({b['renderer']}, q{q})",
                b["paint"],
                f"step {ms(b['step_s']).strip()}, sent {ms(b['sent']).strip()}, decode {dec}, "
                f"+{lag} to next frame, {b['jpeg_kb']:.0f} KiB",
            )
        print(
            "  (headless Chromium, software rendering; 'painted' = the page's frame containing it was rendered)"
        )
    print(f"reproduce: .venv/bin/python bench/bench_site.py --seconds {args.seconds:g} --fps {args.fps:g}")


if __name__ == "__main__":
    main()
