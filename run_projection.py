#!/usr/bin/env python3
"""MPAR headless worker: camera frames in, warped projector frames out.

    python run_projection.py                          # the built-in simulated rig, 300 frames
    python run_projection.py samples/pipes_scene.json --source 0 --sink http
    python run_projection.py --config site.toml       # a site's settings (docs/SITE.md)
    python run_projection.py scene.blend --frames 30  # a .blend read with the bpy module
    blender -b scene.blend --python run_projection.py -- --sink http

With no scene, the built-in demo (samples/demo_scene.json, the demo IFC model) runs on the simulated rig and prints
the registration error on the wall against the simulator's ground truth, the frame rate and the
per-stage milliseconds.  Any problem with the inputs ends the run with one line on stderr and
exit status 2 (also under ``blender -b``, which would otherwise exit 0).

While it runs, a one-line status (fps, capture -> output latency, registration quality, tags
seen, held/blank) is written on stderr every ``--status-interval`` seconds (in place on a
terminal).  The loop survives faults: a camera that stops giving frames (the projection holds,
then blanks, and picks up again), a frame that fails a stage (logged, skipped), a malformed frame
(refused at the boundary), an output client that comes and goes.  Ctrl-C / SIGTERM, or closing
the projector window (Esc), stop it cleanly: the last frame is output, files are closed.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see mpar_addon/__init__.py

import argparse
import dataclasses
import logging
import math
import signal
import sys
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # under `blender --python` the script's folder is not on the path
    sys.path.insert(0, str(HERE))

DEFAULT_SCENE = HERE / "samples" / "demo_scene.json"
DEFAULT_SINK = "out/projector_frames"
DEFAULT_SOURCE = "sim"
DEFAULT_STATUS_INTERVAL_S = 1.0
# Per-frame timings kept for the summary's medians: the last this many frames.  A site worker
# runs for hours; unbounded lists would grow by ~7 floats per frame (~15 MB an hour at 20 fps).
TIMING_WINDOW = 20_000
log = logging.getLogger("mpar.worker")


def script_argv(argv: list[str]) -> list[str]:
    """The worker's own arguments: after ``--`` when there is one (Blender passes its own before)."""
    if "--" in argv:
        return argv[argv.index("--") + 1 :]
    # `blender -b --python run_projection.py` with no `--`: nothing is ours
    if argv and Path(argv[0]).name.lower().startswith("blender"):
        return []
    return argv[1:]


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="run_projection.py",
        description="MPAR worker: registers the wall in each camera frame and pushes warped projector frames.",
    )
    p.add_argument(
        "scene", nargs="?", help="scene file (.json) or Blender file (.blend); default: the built-in demo"
    )
    p.add_argument(
        "--config",
        default=None,
        help="site file (.toml or .json: source, sink, camera, http, hold, status...); options given here override it",
    )
    p.add_argument(
        "--source",
        default=None,
        help=f"sim | camera index | video file | image folder | stream URL (default: {DEFAULT_SOURCE})",
    )
    p.add_argument(
        "--sink",
        default=None,
        help=f"folder path | folder:PATH | http[:PORT][:vector|:mjpeg] | http://HOST:PORT | window[:N] | null | a+b (default: {DEFAULT_SINK})",
    )
    p.add_argument(
        "--frames",
        type=int,
        default=None,
        help="stop after N frames (N > 0; the simulated rig's default is 300; a camera runs until stopped)",
    )
    p.add_argument("--seed", type=int, default=None, help="simulated rig's trajectory and noise seed")
    p.add_argument("--eye", default=None, help="observer eye 'x,y,z' in wall mm (observer-dependent content)")
    p.add_argument("--observer", default=None, help="use the scene's observer of this name")
    p.add_argument(
        "--http-mode",
        choices=("vector", "mjpeg"),
        default=None,
        help="what the http sink's page shows: vector (it draws the display list; default) or mjpeg (JPEG frames)",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        default=None,
        help="let the http sink bind a non-loopback address (a token is then required)",
    )
    p.add_argument(
        "--hold-s", type=float, default=None, help="hold the last good pose this long before blanking"
    )
    p.add_argument(
        "--status-interval",
        type=float,
        default=None,
        help=f"seconds between status lines on stderr, 0 = none (default {DEFAULT_STATUS_INTERVAL_S:g})",
    )
    p.add_argument(
        "--scan",
        default=None,
        help="RF scanner job instead of the projection loop: 'sim' (the live scan on the simulated rig: "
        "300 frames through the session, projector frames to --sink, default out/scan/projector_frames; "
        "--frames N squeezes the same sweep into N frames, i.e. a faster hand: below ~200 the tag is "
        "often lost) or a recording folder; prints the detections and writes out/scan/",
    )
    p.add_argument("--summary-json", default=None, help="also write the run summary to this JSON file")
    p.add_argument("--no-progress", action="store_true", help="no status line (same as --status-interval 0)")
    p.add_argument("--log-level", default=None, choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


# ---------------------------------------------------------------------------------------------
# Settings: command line over site file over defaults


@dataclass
class Settings:
    """Everything the worker runs with, after merging the site file and the command line."""

    scene: str | None = None
    source: str = DEFAULT_SOURCE
    sink: str = DEFAULT_SINK
    frames: int | None = None
    seed: int = 0
    eye: str | list[float] | None = None
    observer: str | None = None
    hold_s: float | None = None
    status_interval_s: float = DEFAULT_STATUS_INTERVAL_S
    log_level: str = "WARNING"
    summary_json: str | None = None
    source_options: dict[str, Any] = field(default_factory=dict)
    sink_options: dict[str, Any] = field(default_factory=dict)


def resolve_settings(args: argparse.Namespace) -> Settings:
    """Merge: a value given on the command line wins over the site file, which wins over defaults."""
    from mpar_addon.worker.site_config import SiteConfig, load_site_config

    cfg = load_site_config(args.config) if getattr(args, "config", None) else SiteConfig()

    def pick(cli: Any, conf: Any, default: Any) -> Any:
        return cli if cli is not None else (conf if conf is not None else default)

    s = Settings()
    s.scene = pick(args.scene, cfg.scene, None)
    s.source = str(pick(args.source, cfg.source, DEFAULT_SOURCE))
    s.sink = pick(args.sink, cfg.sink, DEFAULT_SINK)
    if args.frames is not None and args.frames <= 0:
        from mpar_addon.errors import ConfigError

        raise ConfigError(f"--frames must be positive, got {args.frames}")
    s.frames = pick(args.frames, cfg.frames, None)  # 0 (site file only): until stopped
    s.seed = int(pick(args.seed, cfg.seed, 0))
    s.eye = pick(args.eye, cfg.eye, None)
    s.observer = pick(args.observer, cfg.observer, None)
    s.hold_s = pick(args.hold_s, cfg.hold_s, None)
    interval = pick(getattr(args, "status_interval", None), cfg.status_interval_s, DEFAULT_STATUS_INTERVAL_S)
    s.status_interval_s = 0.0 if args.no_progress else float(interval)
    s.log_level = pick(args.log_level, cfg.log_level, "WARNING")
    s.summary_json = args.summary_json
    s.source_options = dict(cfg.camera)
    s.sink_options = cfg.sink_options()
    allow = pick(args.allow_remote, cfg.http.get("allow_remote"), False)
    s.sink_options["allow_remote"] = bool(allow)
    mode = pick(getattr(args, "http_mode", None), cfg.http.get("mode"), None)
    if mode is not None:
        s.sink_options["mode"] = mode
    return s


# ---------------------------------------------------------------------------------------------


def _parse_eye(value: str | list[float]):
    import numpy as np

    from mpar_addon.errors import ConfigError

    text = value if isinstance(value, str) else ",".join(str(v) for v in value)
    try:
        eye = np.array([float(v) for v in text.replace(",", " ").split()])  # "x,y,z" or "x y z"
    except ValueError:
        raise ConfigError(f"--eye {text!r}: expected three numbers 'x,y,z' (wall mm)") from None
    if eye.shape != (3,) or not np.all(np.isfinite(eye)):
        raise ConfigError(f"--eye {text!r}: expected three finite numbers 'x,y,z' (wall mm)")
    return eye


def load_any_scene(path: str | None):
    from mpar_addon.errors import ConfigError
    from mpar_addon.scene import load_scene, scene_from_dict

    if path is None:
        return load_scene(DEFAULT_SCENE)
    p = Path(path)
    if p.suffix.lower() == ".blend":
        if not p.is_file():
            raise ConfigError(f"Blender file not found: {p}")
        try:
            from operators.blend_scene import scene_from_blend
        except ImportError as e:
            raise ConfigError(f"reading {p} needs Blender's Python module bpy ({e})") from None
        return scene_from_dict(scene_from_blend(str(p)), p.parent, where=str(p))
    return load_scene(p)


MAX_WALL_MM = 1e6  # 1 km: any tag or size beyond this is a unit mistake or garbage


def check_scene(scene) -> None:
    """Refuse a scene the loader accepted but no wall can have: non-finite or absurd tag geometry.

    Raises :class:`~mpar_addon.errors.ConfigError` naming the tag.
    """
    import numpy as np

    from mpar_addon.errors import ConfigError

    for t in scene.layout.tags:
        c = np.asarray(t.corners_mm(), dtype=np.float64)
        size = float(getattr(t, "size_mm", 1.0))
        if not (np.all(np.isfinite(c)) and math.isfinite(size)):
            raise ConfigError(f"tag {t.id}: position or size is not finite")
        if np.abs(c).max() > MAX_WALL_MM or not (0.0 < size <= MAX_WALL_MM):
            raise ConfigError(f"tag {t.id}: position or size beyond {MAX_WALL_MM:g} mm (unit mistake?)")


def make_overlay(scene):
    """The scene's overlay, plus its BIM content when it names an IFC model."""
    if scene.ifc:
        from mpar_addon.bim.overlay import provider_from_scene

        return provider_from_scene(scene)
    return scene.overlay


# ---------------------------------------------------------------------------------------------
# The loop


def check_camera_frame(image: Any, timestamp_s: Any, expected_wh: tuple[int, int] | None) -> str | None:
    """Why a camera frame must not reach the session, or ``None`` when it may.

    Accepts BGR ``(H, W, 3)``, grey ``(H, W)`` or ``(H, W, 1)`` uint8 with a finite timestamp; when
    the camera is calibrated (``expected_wh``), the frame must have the calibration's size: a
    pose measured through intrinsics of another resolution would be a wrong projection.
    """
    import numpy as np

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


def _check_time(t: float, last_t: float | None, virtual_clock: bool) -> str | None:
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


def _print_page_url(sink) -> None:
    """Print the projector page's address (with its token when one is needed) for the operator."""
    url = getattr(sink, "url", None) or next((s.url for s in _leaves(sink) if getattr(s, "url", None)), None)
    if url:
        print(f"projector page: {url}", flush=True)


def _leaves(sink: Any) -> list[Any]:
    """A sink and, for a tee, the sinks inside it."""
    inner = getattr(sink, "sinks", None)
    return [x for s in inner for x in _leaves(s)] if isinstance(inner, list) else [sink]


def quit_requested(sink: Any) -> bool:
    """Whether an output asked the worker to stop (projector window closed, Esc)."""
    return any(bool(getattr(s, "quit_requested", False)) for s in _leaves(sink))


class _Warnings:
    """Reports each new entry of the ``warnings`` lists of the source and sinks once."""

    def __init__(self, objects: list[Any], emit: Callable[[str], None]) -> None:
        self.objects = objects
        self.emit = emit
        self._seen: dict[int, int] = {}

    def poll(self) -> None:
        for obj in self.objects:
            msgs = getattr(obj, "warnings", None)
            if not isinstance(msgs, list):
                continue
            k = self._seen.get(id(obj), 0)
            for m in msgs[k:]:
                self.emit(f"run_projection: warning: {getattr(obj, 'name', getattr(obj, 'kind', ''))}: {m}")
            self._seen[id(obj)] = len(msgs)


@dataclass
class LoopResult:
    """What :func:`run_loop` measured."""

    frames: int = 0
    states: dict[str, int] = field(default_factory=lambda: {"fresh": 0, "held": 0, "blank": 0})
    no_camera_pushes: int = 0
    step_ms: deque[float] = field(default_factory=lambda: deque(maxlen=TIMING_WINDOW))
    loop_ms: deque[float] = field(default_factory=lambda: deque(maxlen=TIMING_WINDOW))
    stage_ms: dict[str, deque[float]] = field(default_factory=dict)
    errors_mm: list[Any] = field(default_factory=list)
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
    source: Any,
    sink: Any,
    session: Any,
    *,
    frames: int | None = None,
    virtual_clock: bool = False,
    scene: Any = None,
    status_interval_s: float = DEFAULT_STATUS_INTERVAL_S,
    status_stream: Any = None,
    observer: FrameObserver | None = None,
    stop: threading.Event | None = None,
    handle_signals: bool = True,
    read_timeout_s: float = 0.25,
) -> LoopResult:
    """Run the projection loop until the source ends, ``frames`` were handled, or a stop.

    Per camera frame: check it at the boundary, ``session.step``, push the projector frame with
    ``{"t_capture_s", "seq", "state"}`` to ``sink``, tell the source what was projected.  While
    the source gives nothing (camera gone), ``session.no_frame`` on the live clock is pushed each
    ``read_timeout_s``: the content is held for ``hold_s``, then blanked, markers stay on.

    Args:
        source, sink, session: see :mod:`mpar_addon.io.sources`, :mod:`mpar_addon.io.sinks`,
            :class:`mpar_addon.session.ProjectionSession`.  The caller closes them.
        frames: stop after this many camera frames (``None``/0: until the source ends or a stop).
        virtual_clock: the source's timestamps are not on :func:`time.monotonic` (the simulator):
            the capture time for latency is then taken when the frame was read.
        scene: with the simulator, used to measure the registration error against ground truth.
        status_interval_s: seconds between status lines (0: none); ``status_stream`` default stderr.
        observer: called as ``observer(diag, meta)`` for every pushed frame (``diag`` is the
            session's :class:`~mpar_addon.session.Diagnostics`); soak tests check each frame.
        stop: an event that ends the loop when set (another thread, tests).
        handle_signals: SIGINT/SIGTERM end the loop cleanly (main thread only).
    """
    import numpy as np

    from mpar_addon.worker.status import StatusLine

    res = LoopResult()
    stop = stop or threading.Event()
    frames = frames or None
    sink_stats = (lambda: sink.stats()) if hasattr(sink, "stats") else None
    status = StatusLine(status_interval_s, status_stream, sink_stats, total=frames)
    warn = _Warnings([source, *_leaves(sink)], status.message)
    throttle = _Throttle(log)
    intr = getattr(session, "intrinsics", None)
    expected_wh = (int(intr.width), int(intr.height)) if intr is not None else None
    has_observe = hasattr(source, "observe_output")
    truth_fn = getattr(source, "truth", None) if scene is not None else None
    if truth_fn is not None:
        from mpar_addon.evaluate import covered_tag_region, grid_in_polygon, wall_errors_mm

    old_handlers: dict[int, Any] = {}
    if handle_signals and threading.current_thread() is threading.main_thread():

        def _on_signal(signum: int, _frame: Any) -> None:
            res.stopped_by_signal = True
            stop.set()

        old_handlers = {s: signal.signal(s, _on_signal) for s in (signal.SIGINT, signal.SIGTERM)}

    def push(result: Any, meta: dict[str, Any]) -> None:
        d = result.diag
        frame = result.projector_frame
        display = getattr(result, "display", None)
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
        if observer is not None:
            observer(d, meta)
        if has_observe:
            source.observe_output(frame.copy())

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
            if quit_requested(sink):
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
                bad = _check_time(float(ts), last_t, virtual_clock)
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
            t0 = time.perf_counter()
            try:
                result = session.step(image, last_t)
            except Exception as e:  # one bad frame must not stop the projection: skip it
                res.frames_skipped += 1
                throttle.warn(f"step {type(e).__name__}", f"frame {n} skipped: {type(e).__name__}: {e}")
                instead_of_frame(last_t, f"frame skipped: {e}", t_capture)
                continue
            t1 = time.perf_counter()
            push(result, {"t_capture_s": t_capture, "seq": n})
            t2 = time.perf_counter()
            d = result.diag
            res.step_ms.append((t1 - t0) * 1e3)
            res.loop_ms.append((t2 - t0) * 1e3)
            for k, v in d.stage_ms.items():
                res.stage_ms.setdefault(k, deque(maxlen=TIMING_WINDOW)).append(v)
            res.stage_ms.setdefault("push", deque(maxlen=TIMING_WINDOW)).append((t2 - t1) * 1e3)
            res.states[d.state] += 1
            status.record(d.state, d.rms_px, d.tags_used, d.markers_used)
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
    return res


def _median(values: deque[float] | list[float]) -> float:
    import numpy as np

    return float(np.median(values)) if values else float("nan")


def run(args: argparse.Namespace | Settings) -> dict:
    """Build scene, source, sink and session from the settings, run the loop, return the summary."""
    import numpy as np

    from mpar_addon.errors import ConfigError, SourceError
    from mpar_addon.evaluate import summarize
    from mpar_addon.io.sinks import open_sink
    from mpar_addon.io.sources import open_source
    from mpar_addon.rig import RigModel
    from mpar_addon.session import ProjectionSession

    st = args if isinstance(args, Settings) else resolve_settings(args)
    scene = load_any_scene(st.scene)
    check_scene(scene)
    cfg = scene.session_config()
    if st.hold_s is not None:
        if not (math.isfinite(st.hold_s) and st.hold_s >= 0):
            raise ConfigError(f"--hold-s must be >= 0, got {st.hold_s}")
        cfg.hold_s = st.hold_s
    if st.frames is not None and st.frames < 0:
        raise ConfigError(f"--frames must be positive, got {st.frames}")
    is_sim = st.source == "sim" or st.source.startswith("sim:")
    if st.frames is None:
        frames = 300 if is_sim else None
    else:
        frames = st.frames or None
    if frames is None and is_sim:
        raise ConfigError("the simulated rig needs a frame count (frames > 0)")
    src_opts = dict(st.source_options)
    if is_sim:
        rig = scene.rig or RigModel.default()
        if rig.projector.size != tuple(scene.projector_size):
            raise ConfigError(
                f"scene projector size {scene.projector_size} differs from the rig's {rig.projector.size}"
            )
        sim_options = dict(scene.sim)
        if scene.camera_distortion is not None:  # the simulated camera is the scene's camera
            sim_options.setdefault("camera_distortion", scene.camera_distortion)
        src_opts = {
            "layout": scene.layout,
            "rig": rig,
            "frames": frames,
            "seed": st.seed,
            "sim_options": sim_options,
        }
        intrinsics = scene.camera_intrinsics or rig.camera
    else:
        intrinsics = scene.camera_intrinsics
    overlay = make_overlay(scene)
    session = ProjectionSession(
        scene.layout,
        scene.projector_size,
        intrinsics,
        overlay,
        cfg,
        camera_distortion=scene.camera_distortion,
    )
    if st.observer:
        match = [o for o in scene.observers if o.name == st.observer]
        if not match:
            raise ConfigError(
                f"--observer {st.observer!r}: the scene has {[o.name for o in scene.observers] or 'no observers'}"
            )
        session.set_eye(match[0].eye_mm)
    if st.eye is not None:
        session.set_eye(_parse_eye(st.eye))

    source = open_source(st.source, **src_opts)
    try:
        sink = open_sink(st.sink, **st.sink_options)
    except BaseException:
        source.close()
        raise
    try:
        _print_page_url(sink)
        res = run_loop(
            source,
            sink,
            session,
            frames=frames,
            virtual_clock=bool(getattr(source, "virtual_clock", False)),
            scene=scene if is_sim else None,
            status_interval_s=st.status_interval_s,
        )
    finally:
        try:
            sink_stats = sink.stats() if hasattr(sink, "stats") else {}
        except Exception:  # noqa: BLE001 - the summary must not hide the loop's own outcome
            sink_stats = {}
        try:
            sink.close()
        finally:
            source.close()
    if not res.got_any and not (res.stopped_by_signal or res.quit_requested):
        raise SourceError(f"source {st.source!r} opened but gave no frames")
    med = _median(res.step_ms)
    loop_med = _median(res.loop_ms)
    summary: dict[str, Any] = {
        "frames": res.frames,
        "states": res.states,
        "session_step_ms_median": med,
        "session_fps_median": 1000.0 / med if med > 0 else float("nan"),
        "loop_with_push_ms_median": loop_med,
        "loop_with_push_fps_median": 1000.0 / loop_med if loop_med > 0 else float("nan"),
        "stage_ms_median": {k: _median(v) for k, v in res.stage_ms.items()},
        "wall_clock_s": res.wall_clock_s,
        "sink": {k: v for k, v in sink_stats.items() if isinstance(v, int | float | str)},
        "latency_ms": _latency_summary(sink_stats),
        "frames_skipped": res.frames_skipped,
        "frames_refused": res.frames_rejected,
        "no_camera_pushes": res.no_camera_pushes,
    }
    if res.errors_mm:
        summary["registration_error_mm"] = summarize(np.concatenate(res.errors_mm))
    if res.stopped_by_signal:
        summary["stopped_by_signal"] = True
    if res.quit_requested:
        summary["quit_requested"] = True
    return summary


def _latency_summary(stats: dict) -> dict[str, Any]:
    """``{sink kind: {median_ms, p95_ms, n[, paint_median_ms, paint_p95_ms]}}`` from sink stats."""
    out: dict[str, Any] = {}
    for s in _leaves_stats(stats):
        lat = s.get("latency") or {}
        entry = {k: lat.get(k) for k in ("n", "median_ms", "p95_ms")}
        paint = s.get("paint_latency") or {}
        if paint.get("median_ms") is not None:
            entry.update(paint_median_ms=paint["median_ms"], paint_p95_ms=paint["p95_ms"], paint_n=paint["n"])
        out[str(s.get("kind", "?"))] = entry
    return out


def _leaves_stats(stats: dict) -> list[dict]:
    if stats.get("kind") == "tee":
        return [x for s in stats.get("sinks", []) for x in _leaves_stats(s)]
    return [stats] if stats else []


def print_summary(s: dict) -> None:
    print(
        f"frames: {s['frames']}  (fresh {s['states']['fresh']}, held {s['states']['held']}, blank {s['states']['blank']})"
    )
    if "registration_error_mm" in s:
        e = s["registration_error_mm"]
        print(
            f"registration error on the wall vs ground truth: RMS {e['rms_mm']:.3f} mm, p95 {e['p95_mm']:.3f} mm, max {e['max_mm']:.3f} mm  ({e['n']} samples)"
        )
    print(
        f"session step: {s['session_step_ms_median']:.2f} ms median = {s['session_fps_median']:.0f} frames/s;  with push to the sink: {s['loop_with_push_fps_median']:.0f} frames/s"
    )
    print(
        "per stage (ms, median): "
        + ", ".join(f"{k} {v:.2f}" for k, v in sorted(s["stage_ms_median"].items()))
    )
    for kind, lat in s.get("latency_ms", {}).items():
        if lat.get("median_ms") is None:
            continue
        line = f"capture -> output ({kind}): median {lat['median_ms']:.1f} ms, p95 {lat['p95_ms']:.1f} ms ({lat['n']} frames)"
        if lat.get("paint_median_ms") is not None:
            line += f"; -> painted: median {lat['paint_median_ms']:.1f} ms, p95 {lat['paint_p95_ms']:.1f} ms"
        print(line)
    extra = [f"{k.replace('_', ' ')} {s[k]}" for k in ("frames_skipped", "frames_refused") if s.get(k)]
    if s.get("stopped_by_signal"):
        extra.append("stopped by a signal")
    if s.get("quit_requested"):
        extra.append("stopped by the output (window closed)")
    if extra:
        print("; ".join(extra))


def run_scan(
    spec: str,
    frames: int | None,
    seed: int | None,
    out_dir: str = "out/scan",
    settings: Settings | None = None,
) -> int:
    """The RF scanner job (paper section 4.2), fused and searched for pipes; prints the
    detections and saves the map, the logs and its picture in ``out_dir``.

    ``spec == "sim"``: the live path on the simulated rig -- the projection session registers
    every camera frame (the scanner pressed on the wall in it, the wall lit by the previous
    projector frame), the scan pipeline takes the session's registration and frame, and the
    projector frames (the as-designed model, the fused map, the detections, the scanner kept
    dark) go to the sink of ``settings`` (``--sink``; default ``<out_dir>/projector_frames``).
    Otherwise ``spec`` is a recording folder, replayed with its recorded registration.
    """
    import numpy as np

    from mpar_addon.errors import ConfigError
    from mpar_addon.rf import live as rf_live
    from mpar_addon.rf import pipeline as rf_pipeline
    from mpar_addon.rf import recording as rf_recording

    if frames is not None and frames <= 0:
        raise ConfigError(f"--frames must be positive, got {frames}")
    out = Path(out_dir)
    if spec == "sim":
        from types import SimpleNamespace

        from mpar_addon.io.sinks import open_sink

        st = settings or Settings()
        sink_spec = st.sink if st.sink != DEFAULT_SINK else str(out / "projector_frames")
        live, source = rf_live.make_simulated(frames or 300, seed or 0)
        loop = rf_live.LoopScan(live, source.sensor_frame)
        sink = open_sink(sink_spec, **st.sink_options)
        try:
            _print_page_url(sink)
            res = run_loop(
                source,
                sink,
                loop,
                frames=len(source),
                virtual_clock=True,
                scene=SimpleNamespace(layout=source.layout, projector_size=source.rig.projector.size),
                status_interval_s=st.status_interval_s,
            )
        finally:
            try:
                sink.close()
            finally:
                source.close()
        pipeline = live.pipeline
        print(
            f"frames: {res.frames}  (fresh {res.states['fresh']}, held {res.states['held']}, blank {res.states['blank']}); "
            f"projector frames to {sink_spec}"
        )
        if res.errors_mm:
            from mpar_addon.evaluate import summarize

            e = summarize(np.concatenate(res.errors_mm))
            print(
                f"registration error on the wall vs ground truth: RMS {e['rms_mm']:.3f} mm, max {e['max_mm']:.3f} mm"
            )
        how = live.tracker.counts
        print(
            f"scanner tag: in the session's detection {how['detected']}, tracked {how['tracked']}, "
            f"searched {how['searched']}, not found {how['lost']}"
        )
        fused = loop.fused_stage_ms
        if fused.get("total"):
            print(
                "scan path per fused frame (ms, median): "
                + ", ".join(f"{k} {float(np.median(v)):.2f}" for k, v in fused.items())
                + f"; session step {float(np.median(loop.session_ms)):.2f}"
            )
    else:
        pipeline = rf_pipeline.replay(rf_recording.load_recording(spec))
    pipeline.save(out / "scan.rfmap.npz")
    image = pipeline.save_map_image(out / "fused_map.png")
    pipeline.write_log(out / "detections.json", map_image=str(image))
    pipeline.write_log(out / "detections.csv", map_image=str(image))
    print("\n".join(pipeline.summary()))
    print(f"fused map, logs and picture in {out}/")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(script_argv(sys.argv if argv is None else argv))
    try:
        from mpar_addon.errors import MparError
    except ImportError as e:  # numpy/OpenCV missing
        print(
            f"run_projection: error: cannot import the MPAR core ({e}); run ./dev.sh setup", file=sys.stderr
        )
        return 2
    if args.scan:
        try:
            settings = resolve_settings(args)
            logging.basicConfig(
                level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
            )
            return run_scan(args.scan, args.frames, args.seed, settings=settings)
        except MparError as e:
            print(f"run_projection: error: {e}", file=sys.stderr)
            return 2
    try:
        settings = resolve_settings(args)
    except MparError as e:
        print(f"run_projection: error: {e}", file=sys.stderr)
        return 2
    logging.basicConfig(level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        summary = run(settings)
    except MparError as e:
        print(f"run_projection: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("run_projection: interrupted", file=sys.stderr)
        return 130
    print_summary(summary)
    if settings.summary_json:
        from mpar_addon.fileio import atomic_write_json

        atomic_write_json(settings.summary_json, summary)
    sys.stdout.flush()
    return 0


if __name__ == "__main__":
    # Under `blender -b --python`, an exception or a plain return would leave Blender's exit
    # status 0; sys.exit carries ours out.
    sys.exit(main())
