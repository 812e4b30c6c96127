"""Benchmark of the worker's output path for 1920x1080 projector frames.

Measures, in one run:

* the reference: a plain ``cv2.imencode('.jpg', frame)`` of one 1080p frame (OpenCV defaults);
* the http sink: JPEG encode cost (ratio to the reference), capture-to-output latency (frame
  timestamp -> JPEG published to the stream clients, and -> written to a client's socket),
  the cost of ``push`` for the caller, and how fast a loop that pushes every frame can run;
* the window sink (SDL dummy driver, and a real X server under Xvfb when it is installed):
  frame timestamp -> ``flip()`` returned;
* the browser: frame timestamp -> painted in headless Chromium (when node, chromium and
  playwright-core are installed: ``scripts/ci_system_deps.sh``).

Frames are pushed at ``--fps`` (default 60) with their capture timestamp set at push time, so the
latencies are those of the output path alone.  Medians and p95 in milliseconds.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import platform
import shutil
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tools" / "browser"))

from mpar_addon.io.http import HttpSink  # noqa: E402
from mpar_addon.io.sink_base import ThreadedSink  # noqa: E402

W, H = 1920, 1080


def projector_frame(seed: int = 0) -> np.ndarray:
    """A typical projector frame: black, with overlay lines, fills and labels."""
    rng = np.random.default_rng(seed)
    f = np.zeros((H, W, 3), np.uint8)
    for _ in range(12):
        pts = rng.integers(0, [W, H], size=(6, 2)).astype(np.int32)
        cv2.polylines(f, [pts], False, tuple(int(c) for c in rng.integers(80, 255, 3)), 6, cv2.LINE_AA)
    cv2.rectangle(f, (300, 200), (900, 500), (0, 90, 160), -1)
    for i in range(6):
        cv2.putText(
            f, f"pipe DN{50 + 25 * i}  -{40 + 10 * i} mm", (320, 580 + 70 * i), 0, 1.6, (255, 255, 255), 3
        )
    return f


def ms(values: list[float] | np.ndarray) -> str:
    v = np.asarray(values, dtype=np.float64) * 1e3
    if v.size == 0:
        return "      n/a"
    return f"{np.median(v):7.2f} / {np.percentile(v, 95):7.2f}"


def timeit(fn, n: int) -> np.ndarray:
    out = []
    for _ in range(n):
        t = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t)
    return np.array(out)


class Drain:
    """A stream client on a raw socket that reads and discards everything."""

    def __init__(self, port: int, path: str = "/stream") -> None:
        self.sock = socket.create_connection(("127.0.0.1", port), timeout=5)
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        self.bytes = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        buf = bytearray(1 << 22)
        try:
            while True:
                n = self.sock.recv_into(buf)
                if not n:
                    return
                self.bytes += n
        except OSError:
            return

    def close(self) -> None:
        self.sock.close()
        self.thread.join(2)


def paced_push(sink: ThreadedSink, frame: np.ndarray, fps: float, seconds: float) -> np.ndarray:
    """Push ``frame`` at ``fps`` for ``seconds``; return the push() durations."""
    period = 1.0 / fps
    durations = []
    t_next = time.monotonic()
    t_end = t_next + seconds
    while time.monotonic() < t_end:
        t = time.perf_counter()
        sink.push(frame, {"t_capture_s": time.monotonic()})
        durations.append(time.perf_counter() - t)
        t_next += period
        delay = t_next - time.monotonic()
        if delay > 0:
            time.sleep(delay)
    return np.array(durations)


def bench_http(frame: np.ndarray, fps: float, seconds: float) -> dict:
    sink = HttpSink(port=0)
    drain = Drain(sink.port)
    try:
        time.sleep(0.2)
        pushes = paced_push(sink, frame, fps, seconds)
        time.sleep(0.2)
        st = sink.stats()
        published = sink.latency.values_s()
        sent = sink.send_latency.values_s()
        encode = sink.encode_time.values_s()
        # the loop rate: nothing but pushing (the session's work is not in this number)
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < min(2.0, seconds):
            sink.push(frame, {"t_capture_s": time.monotonic()})
            n += 1
        loop_fps = n / (time.perf_counter() - t0)
        out_fps = sink.stats()["latency"]["fps"]
    finally:
        drain.close()
        sink.close()
    return {
        "published": published,
        "sent": sent,
        "encode": encode,
        "pushes": pushes,
        "fps_out": st["latency"]["fps"],
        "dropped": st["dropped"],
        "pushed": st["pushed"],
        "jpeg_kb": st["jpeg_bytes"] / 1024,
        "loop_fps": loop_fps,
        "loop_out_fps": out_fps,
    }


def start_xvfb() -> tuple[subprocess.Popen, str] | None:
    if shutil.which("Xvfb") is None:
        return None
    r, w = os.pipe()
    proc = subprocess.Popen(
        ["Xvfb", "-displayfd", str(w), "-screen", "0", f"{W}x{H}x24", "-nolisten", "tcp"],
        pass_fds=(w,),
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    os.close(w)
    with os.fdopen(r) as f:
        number = f.readline().strip()
    if not number.isdigit():
        proc.kill()
        return None
    return proc, f":{number}"


@contextlib.contextmanager
def xvfb_display() -> Iterator[str | None]:
    """Run an Xvfb server with ``DISPLAY`` pointing at it for the block; yields its display name,
    or ``None`` when Xvfb is not installed (``DISPLAY`` and the server are restored/stopped after)."""
    xv = start_xvfb()
    if xv is None:
        yield None
        return
    proc, display = xv
    old = os.environ.get("DISPLAY")
    os.environ["DISPLAY"] = display
    try:
        yield display
    finally:
        if old is None:
            os.environ.pop("DISPLAY", None)
        else:
            os.environ["DISPLAY"] = old
        proc.terminate()
        proc.wait(5)


def bench_window(
    frame: np.ndarray, fps: float, seconds: float, driver: str, vsync: bool = True
) -> dict | None:
    try:
        from mpar_addon.io.window import WindowSink
    except ImportError:
        return None
    size = (W, H) if driver == "x11" else None
    sink = WindowSink(0, driver=driver, size=size, vsync=vsync)
    try:
        w, h = sink.window_size
        f = frame if (w, h) == (W, H) else cv2.resize(frame, (w, h))
        pushes = paced_push(sink, f, fps, seconds)
        time.sleep(0.2)
        st = sink.stats()
        return {
            "latency": sink.latency.values_s(),
            "pushes": pushes,
            "fps_out": st["latency"]["fps"],
            "dropped": st["dropped"],
            "pushed": st["pushed"],
            "size": (w, h),
            "vsync": st["vsync"],
        }
    finally:
        sink.close()


def bench_browser(frame: np.ndarray, fps: float, seconds: float) -> dict | None:
    from client import Browser, missing

    if missing():
        return None
    sink = HttpSink(port=0)
    stop = threading.Event()

    def pusher() -> None:
        period = 1.0 / fps
        while not stop.is_set():
            sink.push(frame, {"t_capture_s": time.monotonic()})
            stop.wait(period)

    th = threading.Thread(target=pusher, daemon=True)
    th.start()
    try:
        with Browser(W, H) as b:
            b.call("goto", url=sink.url)
            b.call("wait", expr="window.mpar && window.mpar.frames >= 5", timeout_ms=20000)
            sink.paint_latency = type(sink.paint_latency)()  # measure from here on
            t0 = time.monotonic()
            painted0 = b.call("eval", expr="window.mpar.painted")
            time.sleep(seconds)
            painted = b.call("eval", expr="window.mpar.painted") - painted0
            elapsed = time.monotonic() - t0
            time.sleep(0.7)  # the last paint reports
            version = b.version
    finally:
        stop.set()
        th.join(2)
        st = sink.stats()
        sink.close()
    return {
        "paint": sink.paint_latency.values_s(),
        "paint_fps": painted / elapsed,
        "send": sink.send_latency.values_s(),
        "version": version,
        "encode_fps": st["latency"]["fps"],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=3.0, help="length of each paced run")
    ap.add_argument("--fps", type=float, default=60.0, help="push rate")
    ap.add_argument("--no-window", action="store_true")
    ap.add_argument("--no-browser", action="store_true")
    args = ap.parse_args()

    frame = projector_frame()
    noise = np.random.default_rng(1).integers(0, 256, (H, W, 3), dtype=np.uint8)
    cv2.imencode(".jpg", frame)  # warm up
    ref = timeit(lambda: cv2.imencode(".jpg", frame), 30)
    ref_noise = timeit(lambda: cv2.imencode(".jpg", noise), 10)
    ref_med = float(np.median(ref))

    print(f"MPAR I/O bench: {W}x{H} frames pushed at {args.fps:g}/s, {args.seconds:g} s per run")
    load = ", ".join(f"{x:.1f}" for x in os.getloadavg())
    print(
        f"python {platform.python_version()}, opencv {cv2.__version__}, {os.cpu_count()} cores, load {load}"
    )
    print("                                                median / p95 [ms]   notes")
    print(f"reference cv2.imencode('.jpg') projector frame  {ms(ref)}   ratio 1.00")
    print(f"reference cv2.imencode('.jpg') noise frame      {ms(ref_noise)}   worst case (no sink uses it)")

    r = bench_http(frame, args.fps, args.seconds)
    enc_ratio = float(np.median(r["encode"])) / ref_med
    print(
        f"http  JPEG encode (q85, sink thread)            {ms(r['encode'])}   ratio {enc_ratio:.2f}, "
        f"{r['jpeg_kb']:.0f} KiB"
    )
    print(
        f"http  push() cost for the caller                {ms(r['pushes'])}   max {r['pushes'].max() * 1e3:.2f}"
    )
    print(
        f"http  capture -> published to clients           {ms(r['published'])}   "
        f"{r['fps_out']:.1f} fps out, {r['dropped']}/{r['pushed']} dropped"
    )
    print(f"http  capture -> written to the client socket   {ms(r['sent'])}")
    print(
        f"http  loop that only pushes                     {r['loop_fps']:9.0f} frames/s  "
        f"(output kept {r['loop_out_fps']:.1f} fps, the rest dropped)"
    )

    if not args.no_window:
        w = bench_window(frame, args.fps, args.seconds, "dummy")
        if w:
            print(
                f"window capture -> flipped (SDL dummy {w['size'][0]}x{w['size'][1]})  {ms(w['latency'])}   "
                f"{w['fps_out']:.1f} fps out, {w['dropped']}/{w['pushed']} dropped, vsync {w['vsync']}"
            )
        with xvfb_display() as display:
            if display is None:
                print("window under Xvfb: skipped (Xvfb not installed)")
            else:
                for vsync in (True, False):
                    w = bench_window(frame, args.fps, args.seconds, "x11", vsync)
                    if w:
                        print(
                            f"window capture -> flipped (Xvfb x11 {w['size'][0]}x{w['size'][1]})   "
                            f"{ms(w['latency'])}   {w['fps_out']:.1f} fps out, "
                            f"{w['dropped']}/{w['pushed']} dropped, vsync {w['vsync']}"
                        )

    if not args.no_browser:
        b = bench_browser(frame, args.fps, args.seconds)
        if b is None:
            print(
                "browser paint: skipped (run scripts/ci_system_deps.sh for node, chromium, playwright-core)"
            )
        else:
            print(
                f"browser capture -> painted (Chromium {b['version']})  {ms(b['paint'])}   "
                f"{b['paint_fps']:.1f} fps painted, headless software rendering"
            )
    print(f"reproduce: .venv/bin/python bench/bench_io.py --seconds {args.seconds:g} --fps {args.fps:g}")


if __name__ == "__main__":
    main()
