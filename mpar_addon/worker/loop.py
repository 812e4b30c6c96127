"""The worker's projection loop: camera frames from a source, projector frames to a sink.

Per camera frame: check it at the boundary (:func:`check_camera_frame`, :func:`check_time`),
step the session, push the projector frame, tell a source that watches the output what was
projected.  The loop survives faults: a camera that stops giving frames (the session holds, then
blanks, and picks up again), a frame that fails a stage (logged, skipped), a malformed frame
(refused), an output client that comes and goes.  It stops when the source ends, after
``frames`` frames, on SIGINT/SIGTERM, or when an output asks to (:class:`~mpar_addon.io.sink_base.QuitSink`:
the projector window closed, Esc).

Times: ``t_capture_s`` (in each pushed frame's ``meta``) is on the :func:`time.monotonic` clock
the sources stamp frames with; a simulated source's timestamps run on its own clock, so its
capture time is taken when the frame was read.  Per-frame timings are milliseconds.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import signal
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..io.sink_base import PageSink, QuitSink, Sink
from ..io.sinks import leaves
from ..io.sources import CountingSource, OutputObserver, SimulatedSource, Source, TimedSource
from .status import StatusLine

__all__ = [
    "LoopResult",
    "LoopSession",
    "run_loop",
    "check_camera_frame",
    "check_time",
    "FrameObserver",
    "print_page_url",
    "TIMING_WINDOW",
    "WARNING_PREFIX",
]

log = logging.getLogger("mpar.worker")

# Per-frame timings kept for the summary's medians: the last this many frames.  A site worker
# runs for hours; unbounded lists would grow by ~7 floats per frame (~15 MB an hour at 20 fps).
TIMING_WINDOW = 20_000
WARNING_PREFIX = "run_projection: warning: "  # the worker's own lines on stderr


class LoopSession(Protocol):
    """What the loop needs from a session (:class:`mpar_addon.session.ProjectionSession`, or the
    RF scan's :class:`mpar_addon.rf.live.LoopScan`): results are
    :class:`~mpar_addon.session.StepResult`."""

    @property
    def intrinsics(self) -> Any:
        """The camera's :class:`~mpar_addon.rig.Intrinsics` (frames must have its size), or ``None``."""
        ...

    def step(self, frame: np.ndarray, timestamp_s: float) -> Any: ...

    def no_frame(self, timestamp_s: float, reason: str = ...) -> Any: ...

    def blank_frame(self) -> np.ndarray: ...


@runtime_checkable
class _Warns(Protocol):
    """A source or sink that collects warnings for the operator (each is reported once)."""

    warnings: list[str]


def check_camera_frame(image: Any, timestamp_s: Any, expected_wh: tuple[int, int] | None) -> str | None:
    """Why a camera frame must not reach the session, or ``None`` when it may.

    Accepts BGR ``(H, W, 3)``, grey ``(H, W)`` or ``(H, W, 1)`` uint8 with a finite timestamp; when
    the camera is calibrated (``expected_wh``), the frame must have the calibration's size: a
    pose measured through intrinsics of another resolution would be a wrong projection.
    """
    if not isinstance(image, np.ndarray):
        return f"camera frame is a {type(image).__name__}, not an image array"
    if image.dtype != np.uint8:
        return f"camera frame has dtype {image.dtype}, expected uint8"
    ok_shape = image.ndim == 2 or (image.ndim == 3 and image.shape[2] in (1, 3))
    if not ok_shape:
        return f"camera frame has shape {image.shape}, expected (H, W, 3) or (H, W)"
    if image.shape[0] < 8 or image.shape[1] < 8:
        return f"camera frame is empty or tiny: {image.shape}"
    if expected_wh is not None and (image.shape[1], image.shape[0]) != tuple(expected_wh):
        return (
            f"camera frame is {image.shape[1]}x{image.shape[0]}, the calibration is for "
            f"{expected_wh[0]}x{expected_wh[1]}"
        )
    try:
        t = float(timestamp_s)
    except (TypeError, ValueError):
        return f"camera timestamp {timestamp_s!r} is not a number"
    if not math.isfinite(t):
        return f"camera timestamp {t} is not finite"
    return None


def check_time(t: float, last_t: float | None, virtual_clock: bool) -> str | None:
    """A timestamp that went backwards, or (on the live clock) lies in the future, is refused:
    the hold timer runs on these times, and a pose stamped in the future would be held forever."""
    if last_t is not None and t < last_t - 1e-6:
        return f"camera timestamp {t:.6f} s is before the previous frame's ({last_t:.6f} s)"
    if not virtual_clock and t > time.monotonic() + 1.0:
        return f"camera timestamp {t:.3f} s is in the future (monotonic clock now {time.monotonic():.3f} s)"
    return None


class _Throttle:
    """Logs a recurring problem at once, then at most every ``period_s`` with a count."""

    def __init__(self, logger: logging.Logger, period_s: float = 10.0) -> None:
        self.log, self.period_s = logger, period_s
        self._last: dict[str, tuple[float, int]] = {}

    def warn(self, key: str, message: str) -> None:
        now = time.monotonic()
        t, n = self._last.get(key, (-math.inf, 0))
        if now - t >= self.period_s:
            self.log.warning("%s%s", message, f" (and {n} more like it)" if n else "")
            self._last[key] = (now, 0)
        else:
            self._last[key] = (t, n + 1)


class _Warnings:
    """Reports each new entry of the ``warnings`` lists of the source and sinks once."""

    def __init__(self, objects: list[Any], emit: Callable[[str], None]) -> None:
        self.objects = [o for o in objects if isinstance(o, _Warns)]
        self.emit = emit
        self._seen: dict[int, int] = {}

    def poll(self) -> None:
        for obj in self.objects:
            msgs = obj.warnings
            k = self._seen.get(id(obj), 0)
            for m in msgs[k:]:
                self.emit(f"{WARNING_PREFIX}{getattr(obj, 'name', getattr(obj, 'kind', ''))}: {m}")
            self._seen[id(obj)] = len(msgs)


def print_page_url(sink: Sink) -> None:
    """Print the projector page's address (with its token when one is needed) for the operator."""
    url = next((s.url for s in leaves(sink) if isinstance(s, PageSink) and s.url), None)
    if url:
        print(f"projector page: {url}", flush=True)


@dataclass
class LoopResult:
    """What :func:`run_loop` measured (timings in ms, the last :data:`TIMING_WINDOW` frames)."""

    frames: int = 0
    states: dict[str, int] = field(default_factory=lambda: {"fresh": 0, "held": 0, "blank": 0})
    no_camera_pushes: int = 0
    step_ms: deque[float] = field(default_factory=lambda: deque(maxlen=TIMING_WINDOW))
    loop_ms: deque[float] = field(default_factory=lambda: deque(maxlen=TIMING_WINDOW))
    # capture -> handed to the sink, minus the session step: what the loop adds (waiting, checks, push)
    wait_ms: deque[float] = field(default_factory=lambda: deque(maxlen=TIMING_WINDOW))
    camera_dropped: int = 0  # stale camera frames the source replaced by newer ones, never read
    stage_ms: dict[str, deque[float]] = field(default_factory=dict)
    errors_mm: list[Any] = field(default_factory=list)
    # a timed simulator's motion-to-photon error: the drawn content against the truth when shown
    display_errors_mm: list[Any] = field(default_factory=list)
    latency_s: float | None = None  # the session's display latency at the end, and its source
    latency_source: str = ""
    frames_skipped: int = 0
    frames_rejected: int = 0
    got_any: bool = False
    stopped_by_signal: bool = False
    quit_requested: bool = False
    wall_clock_s: float = 0.0
    sink_stats: dict[str, Any] = field(default_factory=dict)
    last_status: str = ""


FrameObserver = Callable[[Any, dict[str, Any]], None]


def run_loop(
    source: Source,
    sink: Sink,
    session: LoopSession,
    *,
    frames: int | None = None,
    virtual_clock: bool = False,
    scene: Any = None,
    status_interval_s: float = 1.0,
    status_stream: Any = None,
    observer: FrameObserver | None = None,
    stop: threading.Event | None = None,
    handle_signals: bool = True,
    read_timeout_s: float = 0.25,
    before_step: Callable[[float], None] | None = None,
) -> LoopResult:
    """Run the projection loop until the source ends, ``frames`` were handled, or a stop.

    Per camera frame: check it at the boundary, ``session.step``, push the projector frame with
    ``{"t_capture_s", "seq", "state"}`` to ``sink``, tell the source what was projected.  While
    the source gives nothing (camera gone), ``session.no_frame`` on the live clock is pushed each
    ``read_timeout_s``: the content is held for ``hold_s``, then blanked, markers stay on.

    Args:
        source, sink, session: see :mod:`mpar_addon.io.sources`, :mod:`mpar_addon.io.sink_base`,
            :class:`mpar_addon.session.ProjectionSession`.  The caller closes them.
        frames: stop after this many camera frames (``None``/0: until the source ends or a stop).
        virtual_clock: the source's timestamps are not on :func:`time.monotonic` (the simulator):
            the capture time for latency is then taken when the frame was read.
        scene: with a :class:`~mpar_addon.io.sources.SimulatedSource`, used to measure the
            registration error against ground truth (its ``layout`` and ``projector_size``).
        status_interval_s: seconds between status lines (0: none); ``status_stream`` default stderr.
        observer: called as ``observer(diag, meta)`` for every pushed frame (``diag`` is the
            session's :class:`~mpar_addon.session.Diagnostics`); soak tests check each frame.
        stop: an event that ends the loop when set (another thread, tests).
        handle_signals: SIGINT/SIGTERM end the loop cleanly (main thread only).
        before_step: called with each camera frame's timestamp just before its session step
            (a simulated motion sensor's clock follows it).

    With a source that also shows time (:class:`TimedSource`, the timed simulator), the
    motion-to-photon error is measured too: each fresh frame's drawn pose against the true pose
    when the projector starts showing it.
    """
    res = LoopResult()
    stop = stop or threading.Event()
    frames = frames or None
    outputs = leaves(sink)
    quitters = [s for s in outputs if isinstance(s, QuitSink)]
    counted = source if isinstance(source, CountingSource) else None
    status = StatusLine(
        status_interval_s,
        status_stream,
        sink.stats,
        total=frames,
        source_dropped=None if counted is None else lambda: counted.stats().get("dropped", 0),
    )
    warn = _Warnings([source, *outputs], status.message)
    throttle = _Throttle(log)
    intr = session.intrinsics
    expected_wh = (int(intr.width), int(intr.height)) if intr is not None else None
    watcher = source if isinstance(source, OutputObserver) else None
    truth_fn = source.truth if scene is not None and isinstance(source, SimulatedSource) else None
    timed = source if scene is not None and isinstance(source, TimedSource) else None
    if truth_fn is not None or timed is not None:
        from ..evaluate import covered_tag_region, grid_in_polygon, wall_errors_mm

    old_handlers: dict[int, Any] = {}
    if handle_signals and threading.current_thread() is threading.main_thread():

        def _on_signal(signum: int, _frame: Any) -> None:
            res.stopped_by_signal = True
            stop.set()

        old_handlers = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def push(result: Any, meta: dict[str, Any]) -> float:
        """Push the session's result; return when the sink took it (:func:`time.monotonic`)."""
        d = result.diag
        frame = result.projector_frame
        display = result.display
        pose = d.projector_from_wall
        if d.state != "blank" and (pose is None or not np.all(np.isfinite(pose))):
            # never project content through a pose that is not a finite homography
            log.error("session returned state %r without a finite pose; blanking", d.state)
            frame = session.blank_frame()
            display = None if display is None else dataclasses.replace(display, ops=[], dark_px=[])
            d.state = "blank"
        meta["state"] = d.state
        if display is not None:
            meta["display"] = display  # the same frame as drawing operations (the vector page)
        sink.push(frame, meta)
        t_pushed = time.monotonic()
        if observer is not None:
            observer(d, meta)
        if watcher is not None:
            watcher.observe_output(frame.copy())
        return t_pushed

    last_t: float | None = None
    n = 0

    def instead_of_frame(t_now: float, reason: str, t_capture: float) -> None:
        """A frame that cannot be used: project what the session holds (then blank) instead."""
        nonlocal n
        result = session.no_frame(t_now, reason=reason)
        push(result, {"t_capture_s": t_capture, "seq": n})
        res.states[result.diag.state] += 1
        status.record(result.diag.state)
        n += 1
        if status.tick():
            warn.poll()

    t_start = time.perf_counter()
    warn.poll()
    try:
        while not stop.is_set() and (frames is None or n < frames):
            if any(s.quit_requested for s in quitters):
                res.quit_requested = True
                log.info("the output asked to stop (window closed or Esc)")
                break
            frame = source.read(read_timeout_s)
            if frame is None:
                if source.ended:
                    break
                # the camera dropped out (it is being reopened): hold, then blank, on the live clock
                t_now = time.monotonic() if not virtual_clock or last_t is None else last_t
                result = session.no_frame(t_now)
                push(result, {"seq": n, "state": "no camera"})
                res.no_camera_pushes += 1
                status.record("no camera" if result.diag.state == "blank" else "held")
                if status.tick():
                    warn.poll()
                continue
            res.got_any = True
            image, ts = frame[0], frame[1]
            bad = check_camera_frame(image, ts, expected_wh)
            if bad is None:
                bad = check_time(float(ts), last_t, virtual_clock)
            t_capture = (
                time.monotonic() if virtual_clock else (float(ts) if bad is None else time.monotonic())
            )
            if bad is not None:
                res.frames_rejected += 1
                throttle.warn("bad frame", f"frame {n} refused: {bad}")
                t_now = last_t if virtual_clock and last_t is not None else time.monotonic()
                instead_of_frame(t_now, f"frame refused: {bad}", t_capture)
                continue
            last_t = float(ts)
            if before_step is not None:
                before_step(last_t)
            t0 = time.perf_counter()
            try:
                result = session.step(image, last_t)
            except Exception as e:  # one bad frame must not stop the projection: skip it
                res.frames_skipped += 1
                throttle.warn(f"step {type(e).__name__}", f"frame {n} skipped: {type(e).__name__}: {e}")
                instead_of_frame(last_t, f"frame skipped: {e}", t_capture)
                continue
            t1 = time.perf_counter()
            t_pushed = push(result, {"t_capture_s": t_capture, "seq": n})
            t2 = time.perf_counter()
            d = result.diag
            res.step_ms.append((t1 - t0) * 1e3)
            res.loop_ms.append((t2 - t0) * 1e3)
            res.wait_ms.append(((t_pushed - t_capture) - (t1 - t0)) * 1e3)
            for k, v in d.stage_ms.items():
                res.stage_ms.setdefault(k, deque(maxlen=TIMING_WINDOW)).append(v)
            res.stage_ms.setdefault("push", deque(maxlen=TIMING_WINDOW)).append((t2 - t1) * 1e3)
            res.states[d.state] += 1
            status.record(d.state, d.rms_px, d.tags_used, d.markers_used, d.latency_s, d.motion)
            if truth_fn is not None and d.projector_from_wall is not None:
                truth = truth_fn()
                if truth is not None:
                    region = covered_tag_region(scene.layout, truth.projector_from_wall, scene.projector_size)
                    if region is not None:
                        res.errors_mm.append(
                            wall_errors_mm(
                                d.projector_from_wall,
                                truth.projector_from_wall,
                                grid_in_polygon(region, 40.0),
                            )
                        )
            if timed is not None and d.state == "fresh" and d.display_projector_from_wall is not None:
                shown = timed.displayed()
                if shown:
                    truth = timed.truth_at(shown[-1][1])
                    region = covered_tag_region(scene.layout, truth.projector_from_wall, scene.projector_size)
                    if region is not None:
                        res.display_errors_mm.append(
                            wall_errors_mm(
                                d.display_projector_from_wall,
                                truth.projector_from_wall,
                                grid_in_polygon(region, 40.0),
                            )
                        )
            res.latency_s, res.latency_source = d.latency_s, d.latency_source
            n += 1
            if status.tick():
                warn.poll()
    finally:
        for s, h in old_handlers.items():
            signal.signal(s, h)
        res.last_status = status.tick(force=True) or ""
        status.close()
        warn.poll()
        res.frames = n
        res.wall_clock_s = time.perf_counter() - t_start
        if counted is not None:
            try:
                res.camera_dropped = int(counted.stats().get("dropped", 0))
            except Exception:  # noqa: BLE001 - a counter must not hide the loop's own outcome
                pass
    return res
