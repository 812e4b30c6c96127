"""The worker's runner: a session assembled from a scene and the settings, the loop run, a summary.

``run_projection.py`` parses the command line and calls :func:`run_cli`; benches and tests call
:func:`run` (or :func:`~mpar_addon.worker.loop.run_loop` with their own parts).  With no scene,
the built-in demo (``samples/demo_scene.json``) runs on the simulated rig and the summary gives
the registration error on the wall against the simulator's ground truth, the frame rate and the
per-stage milliseconds.  Every problem with the inputs is an :class:`~mpar_addon.errors.MparError`
with a one-line message; :func:`run_cli` prints it and returns exit status 2.

Summary times are milliseconds (medians over the last
:data:`~mpar_addon.worker.loop.TIMING_WINDOW` frames), wall-clock seconds where named ``_s``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import logging
import math
import sys
from collections import deque
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import ConfigError, MparError, SourceError
from ..io.sink_base import Sink
from ..io.sinks import open_sink
from ..io.sources import SimulatedSource, open_source
from ..projector_calibration import ProjectorCalibration
from ..rig import RigModel
from ..scene import load_scene, scene_from_dict
from ..session import ProjectionSession
from ..tags import MAX_WALL_MM
from .loop import LoopResult, print_page_url, run_loop
from .site_config import Settings, resolve_settings
from .status import leaves_stats, lost_frames_message, outputs_of

__all__ = [
    "DEFAULT_SCENE",
    "PROG",
    "load_any_scene",
    "check_scene",
    "make_overlay",
    "build_session",
    "run",
    "summarize_loop",
    "print_summary",
    "run_cli",
]

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_SCENE = ROOT / "samples" / "demo_scene.json"
MAX_SIM_FRAMES = 1_000_000  # a simulated run's poses are computed before it starts
PROG = "run_projection"  # the name the worker's own lines on stderr start with


def load_any_scene(path: str | None):
    """The scene of a scene file (.json) or a Blender file (.blend, read with the bpy module);
    ``None``: the built-in demo."""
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


def check_scene(scene) -> None:
    """Refuse a scene the loader accepted but no wall can have: non-finite or absurd tag geometry.

    Raises :class:`~mpar_addon.errors.ConfigError` naming the tag.
    """
    for t in scene.layout.tags:
        c = np.asarray(t.corners_mm(), dtype=np.float64)
        size = float(t.size_mm)
        if not (np.all(np.isfinite(c)) and math.isfinite(size)):
            raise ConfigError(f"tag {t.id}: position or size is not finite")
        if np.abs(c).max() > MAX_WALL_MM or not (0.0 < size <= MAX_WALL_MM):
            raise ConfigError(f"tag {t.id}: position or size beyond {MAX_WALL_MM:g} mm (unit mistake?)")


def make_overlay(scene):
    """The scene's overlay, plus its BIM content when it names an IFC model."""
    if scene.ifc:
        from ..bim.overlay import provider_from_scene

        return provider_from_scene(scene)
    return scene.overlay


def build_session(scene, st: Settings) -> tuple[ProjectionSession, dict[str, Any], int | None, bool]:
    """The session for ``scene`` with the settings' hold, observer and eye, and how to open the
    source: ``(session, source options, frames (None: until stopped), simulated)``."""
    cfg = scene.session_config()
    if st.hold_s is not None:
        cfg.hold_s = st.hold_s
    if st.latency_ms is not None:
        cfg.display_latency_s = st.latency_ms / 1000.0
    if st.measure_latency and cfg.display_latency_s is not None:
        raise ConfigError(
            "--measure-latency measures the loop's latency: do not also fix it "
            "(--latency-ms, the site file's latency_ms or the scene's session.display_latency_s)"
        )
    is_sim = st.source == "sim" or st.source.startswith("sim:")
    frames = (300 if is_sim else None) if st.frames is None else (st.frames or None)
    if frames is None and is_sim:
        raise ConfigError("the simulated rig needs a frame count (frames > 0)")
    if is_sim and frames > MAX_SIM_FRAMES:  # its trajectory is made up front
        raise ConfigError(f"the simulated rig runs at most {MAX_SIM_FRAMES} frames, got {frames}")
    if st.calibration_views and (scene.surfaces or not cfg.self_calibrate):
        raise ConfigError(
            "--calibration-views needs a single-wall scene whose session.self_calibrate is true "
            "(the session then collects the views)"
        )
    if scene.surfaces:  # before the simulator is given them
        resolve_surfaces(scene)
    src_opts = dict(st.source_options)
    intrinsics = scene.camera_intrinsics
    if is_sim:
        rig = scene.rig or RigModel.default()
        if rig.projector.size != tuple(scene.projector_size):
            raise ConfigError(
                f"scene projector size {scene.projector_size} differs from the rig's {rig.projector.size}"
            )
        sim_options = dict(scene.sim)
        if scene.camera_distortion is not None:  # the simulated camera is the scene's camera
            sim_options.setdefault("camera_distortion", scene.camera_distortion)
        src_opts = {"layout": scene.layout, "rig": rig, "frames": frames, "seed": st.seed}
        src_opts["sim_options"] = sim_options
        if scene.surfaces:  # the simulated rig in front of all of them (a corner)
            src_opts["surfaces"] = scene.surfaces
        intrinsics = scene.camera_intrinsics or rig.camera
    if scene.surfaces:
        return _surface_session(scene, st, cfg, intrinsics, is_sim), src_opts, frames, is_sim
    session = ProjectionSession(
        scene.layout,
        scene.projector_size,
        intrinsics,
        make_overlay(scene),
        cfg,
        camera_distortion=scene.camera_distortion,
        projector_calibration=scene.projector_calibration,
    )
    if st.observer:
        match = [o for o in scene.observers if o.name == st.observer]
        if not match:
            raise ConfigError(
                f"--observer {st.observer!r}: the scene has {[o.name for o in scene.observers] or 'no observers'}"
            )
        session.set_eye(match[0].eye_mm)
    if st.eye is not None:
        session.set_eye(np.asarray(st.eye, dtype=np.float64))  # checked by Settings
    return session, src_opts, frames, is_sim


def _surface_session(scene, st: Settings, cfg, intrinsics, is_sim: bool):
    """The session for a scene with ``surfaces`` (docs/SURFACES.md): the calibrated projector
    draws each surface's content, no projected markers.  The projector model is the scene's
    projector calibration (``rig.projector_calibration``), else its ``rig`` block; a surface
    named by an IFC element without usable geometry is one warning line and nothing drawn there.
    What only the single-wall session does is refused in one line."""
    from ..surface_session import SurfaceSession

    refused = [
        (bool(st.observer) or st.eye is not None, "--observer/--eye (observer-dependent content)"),
        (st.motion is not None, "--motion (motion sensor fusion)"),
        (st.measure_latency, "--measure-latency"),
        (
            timed_sim_spec(st.source),
            f"--source {st.source} (the timed single-wall simulator; use --source sim)",
        ),
    ]
    for bad, what in refused:
        if bad:
            raise ConfigError(f"{what} is not available with a scene of several surfaces")
    calibration = scene.projector_calibration or scene.rig or (RigModel.default() if is_sim else None)
    if calibration is not None:  # the picture is drawn at the calibrated projector's size
        if isinstance(calibration, ProjectorCalibration):
            calibration.check_applies(
                intrinsics or scene.camera_intrinsics or calibration.camera, scene.projector_size
            )
        elif calibration.projector.size != tuple(scene.projector_size):
            w, h = calibration.projector.size
            raise ConfigError(
                f"the rig's projector is {w}x{h}, the scene's projector_size {scene.projector_size[0]}x{scene.projector_size[1]}"
            )
    return SurfaceSession.from_scene(scene, calibration, intrinsics, cfg)


def resolve_surfaces(scene) -> None:
    """Give the scene's IFC-named surfaces their faces (in place); one warning line for each
    that has no usable geometry (nothing is drawn there, and the simulator does not show it),
    and refuse a scene left without any surface."""
    from ..bim.surfaces import resolve_scene_surfaces
    from .loop import WARNING_PREFIX

    for note in resolve_scene_surfaces(scene):
        print(WARNING_PREFIX + note, file=sys.stderr)
    if not scene.surfaces:
        raise ConfigError("none of the scene's surfaces has usable geometry: nothing to project on")


def timed_sim_spec(spec: str) -> bool:
    """Whether ``spec`` names the timed simulator (``sim:NAME[:LATENCY_MS]``)."""
    parts = spec.split(":")
    return len(parts) >= 2 and parts[0] == "sim" and parts[1] in TIMED_TRAJECTORIES


#: ``--source sim:NAME[:LATENCY_MS]``: the timed simulator on that trajectory, showing each
#: projector frame LATENCY_MS (default 67) after its camera frame (docs/MOTION.md)
TIMED_TRAJECTORIES = ("still", "handheld", "aiming", "robot")


def timed_sim_source(spec: str, src_opts: dict[str, Any]):
    """The timed simulator for ``sim:NAME[:LATENCY_MS]``, or ``None`` for another spec."""
    parts = spec.split(":")
    if len(parts) < 2 or parts[0] != "sim" or parts[1] not in TIMED_TRAJECTORIES or len(parts) > 3:
        return None
    from ..sim.timing import TimedSimSource
    from ..sim.trajectories import make_trajectory

    latency_ms = 67.0
    if len(parts) == 3:
        try:
            latency_ms = float(parts[2])
        except ValueError:
            latency_ms = math.nan
        if not (math.isfinite(latency_ms) and 0 <= latency_ms <= 1000):
            raise ConfigError(
                f"--source {spec!r}: the simulated latency must be 0..1000 ms, got {parts[2]!r}"
            )
    layout, rig, seed = src_opts["layout"], src_opts["rig"], int(src_opts["seed"])
    trajectory = make_trajectory(parts[1], layout, rig, seed=seed)
    return TimedSimSource(
        trajectory,
        frames=src_opts["frames"],
        latency_s=latency_ms / 1000.0,
        layout=layout,
        rig=rig,
        seed=seed,
    )


class _SimClock:
    """The simulated time at which the session runs: halfway through the loop's latency after
    the camera frame (the camera's delay before, the projector's after)."""

    def __init__(self, latency_s: float) -> None:
        self.half_latency_s, self.now = latency_s / 2.0, -math.inf

    def __call__(self) -> float:
        return self.now

    def frame(self, t_s: float) -> None:
        self.now = t_s + self.half_latency_s


def attach_motion(session: ProjectionSession, spec: str, source: Any):
    """Fuse the motion sensor ``spec`` with vision in ``session``; returns ``(fusion, before_step)``.

    ``sim`` is the timed simulator's IMU (400 Hz, mounted a few degrees off the camera, its
    clock off by 12 ms: alignment and offset are estimated online from the motion)."""
    from ..motion.fusion import GyroFusion
    from ..motion.sources import open_motion_source

    before_step = None
    if spec.strip() == "sim":
        from ..sim.timing import TimedSimSource

        if not isinstance(source, TimedSimSource):
            raise ConfigError(
                "--motion sim needs a timed simulated rig: --source sim:handheld, sim:robot or sim:still"
            )
        from ..sim.imu import SimImu

        clock = _SimClock(source.latency_s)
        motion = SimImu(source.trajectory, source.rig, rate_hz=400.0, time_offset_s=0.012, clock=clock)
        before_step = clock.frame
    else:
        motion = open_motion_source(spec)
    fusion = GyroFusion(motion)
    try:
        session.set_motion_fusion(fusion)
    except BaseException:
        fusion.close()
        raise
    return fusion, before_step


@contextlib.contextmanager
def _opened(st: Settings, session: ProjectionSession, src_opts: dict[str, Any], is_sim: bool):
    """The source (the timed simulator for ``sim:NAME``), the motion sensor fused into
    ``session`` and the sink, opened in that order and closed again whatever happens:
    yields ``(source, sink, before_step, closed)``; ``closed["sink_stats"]`` holds the sink's
    last ``stats()``, taken after it closed (its counts are final then), and ``closed["motion"]``
    what the motion sensor's fusion did (:func:`_motion_summary`) when one was attached."""
    source = (timed_sim_source(st.source, src_opts) if is_sim else None) or open_source(st.source, **src_opts)
    fusion = before_step = None
    try:
        if st.motion is not None:
            fusion, before_step = attach_motion(session, st.motion, source)
        sink = open_sink(st.sink, **st.sink_options)
    except BaseException:
        source.close()
        if fusion is not None:
            fusion.close()
        raise
    closed: dict[str, Any] = {}
    try:
        yield source, sink, before_step, closed
    finally:
        try:
            sink.close()  # first: the pending frame is output, so the counts are final
        finally:
            closed["sink_stats"] = _sink_stats(sink)
            source.close()
            if fusion is not None:
                closed["motion"] = _motion_summary(st.motion, fusion)
                fusion.close()


def measure_latency(st: Settings) -> dict[str, Any]:
    """Site set-up: run the loop until the session has measured its latency, return it."""
    from ..motion.latency import measure_loop_latency

    scene = load_any_scene(st.scene)
    check_scene(scene)
    session, src_opts, frames, is_sim = build_session(scene, st)
    with _opened(st, session, src_opts, is_sim) as (source, sink, _, _closed):
        latency_s, probes, n = measure_loop_latency(session, source, sink, max_frames=frames or 900)
    if latency_s is None:
        raise SourceError(
            f"the loop's latency could not be measured in {n} frames ({probes} probes): "
            "the camera must see the wall's tags and the projected markers"
        )
    return {"latency_ms": latency_s * 1e3, "probes": probes, "frames": n}


def _motion_summary(spec: str, fusion: Any) -> dict[str, Any]:
    """The fusion's last state, how often each rotation came from the sensor (``fused``) or fell
    back to vision (the reason), and the estimated alignment: what the operator needs to know
    whether the sensor helped at all."""
    try:
        d = fusion.diagnostics()
    except Exception:  # noqa: BLE001 - the summary must not hide the loop's own outcome
        return {"spec": spec, "state": "unknown"}
    counts = {str(k): int(v) for k, v in d.get("counts", {}).items()}
    out: dict[str, Any] = {"spec": spec, "state": str(d.get("state")), "counts": counts}
    a = d.get("alignment")
    if a is not None:
        out["time_offset_ms"] = float(a["time_offset_ms"])
        out["residual_deg_s"] = float(a["residual_deg_s"])
    elif d.get("missing"):
        out["missing"] = str(d["missing"])
    return out


def _sink_stats(sink: Sink) -> dict[str, Any]:
    try:
        return sink.stats()
    except Exception:  # noqa: BLE001 - the summary must not hide the loop's own outcome
        return {}


def run(st: Settings) -> dict[str, Any]:
    """Build scene, source, sink and session from the settings, run the loop, return the summary."""
    scene = load_any_scene(st.scene)
    check_scene(scene)
    session, src_opts, frames, is_sim = build_session(scene, st)
    with _opened(st, session, src_opts, is_sim) as (source, sink, before_step, closed):
        print_page_url(sink)
        res = run_loop(
            source,
            sink,
            session,
            frames=frames,
            virtual_clock=isinstance(source, SimulatedSource) and source.virtual_clock,
            scene=_truth_scene(scene) if is_sim else None,
            status_interval_s=st.status_interval_s,
            before_step=before_step,
        )
    sink_stats = closed["sink_stats"]
    if not res.got_any and not (res.stopped_by_signal or res.quit_requested):
        raise SourceError(f"source {st.source!r} opened but gave no frames")
    summary = summarize_loop(res, sink_stats)
    cal = getattr(session, "calibrated", None)  # the projector's calibration state (docs/CALIBRATION.md)
    if cal is not None and cal.status:
        summary["projector_calibration"] = {"status": cal.status}
        if cal.calibration is not None:  # --summary-json keeps it: rig.projector_calibration of a scene
            summary["projector_calibration"]["calibration"] = cal.calibration.to_dict()
    if "motion" in closed:
        summary["motion_sensor"] = closed["motion"]
    if st.calibration_views:
        summary["calibration_views"] = _write_calibration_views(session, st.calibration_views)
    return summary


def _write_calibration_views(session, path: str) -> dict[str, Any]:
    """Write the views the session's self-calibration collected (``mpar_addon.selfcal.save_views``,
    atomically) for ``python -m mpar_addon.calibrate projector --views``; ``{"file", "views"}``."""
    from ..selfcal import save_views

    cal = getattr(session, "calibrated", None)
    selfcal = getattr(cal, "selfcal", None)
    if selfcal is None:
        raise ConfigError(
            "--calibration-views: the session collected no calibration views "
            "(set the scene's session.self_calibrate to true)"
        )
    try:
        save_views(selfcal.views, path, selfcal.camera, selfcal.projector_size)
    except OSError as e:
        raise ConfigError(f"--calibration-views: cannot write {path}: {e.strerror or e}") from None
    return {"file": str(path), "views": len(selfcal.views)}


def _truth_scene(scene):
    """The scene the loop's ground-truth check reads: the main wall's tags only (the simulator's
    truth is the main wall's ``projector_from_wall``)."""
    if not scene.surfaces:
        return scene
    return dataclasses.replace(scene, layout=scene.layout.on_surface(""))


def _median(values: deque[float] | list[float]) -> float:
    return float(np.median(values)) if values else float("nan")


def summarize_loop(res: LoopResult, sink_stats: dict[str, Any]) -> dict[str, Any]:
    """The run's summary (JSON-ready) from the loop's result and the sink's last ``stats()``."""
    from ..evaluate import summarize

    med = _median(res.step_ms)
    loop_med = _median(res.loop_ms)
    summary: dict[str, Any] = {
        "frames": res.frames,
        "states": res.states,
        "session_step_ms_median": med,
        "session_fps_median": 1000.0 / med if med > 0 else float("nan"),
        "loop_with_push_ms_median": loop_med,
        "loop_with_push_fps_median": 1000.0 / loop_med if loop_med > 0 else float("nan"),
        "capture_wait_ms_median": _median(res.wait_ms),
        "camera_frames_dropped": res.camera_dropped,
        "stage_ms_median": {k: _median(v) for k, v in res.stage_ms.items()},
        "wall_clock_s": res.wall_clock_s,
        "sink": {k: v for k, v in sink_stats.items() if isinstance(v, int | float | str)},
        "latency_ms": _latency_summary(sink_stats),
        "frames_skipped": res.frames_skipped,
        "frames_refused": res.frames_rejected,
        "no_camera_pushes": res.no_camera_pushes,
        "outputs": outputs_of(sink_stats),
    }
    if res.errors_mm:
        summary["registration_error_mm"] = summarize(np.concatenate(res.errors_mm))
    if res.display_errors_mm:
        summary["motion_to_photon_error_mm"] = summarize(np.concatenate(res.display_errors_mm))
    summary["display_latency"] = {
        "ms": None if res.latency_s is None else res.latency_s * 1e3,
        "source": res.latency_source,
    }
    if res.stopped_by_signal:
        summary["stopped_by_signal"] = True
    if res.quit_requested:
        summary["quit_requested"] = True
    return summary


def _latency_summary(stats: dict) -> dict[str, Any]:
    """``{sink kind: {median_ms, p95_ms, n[, paint_median_ms, paint_p95_ms]}}`` from sink stats."""
    out: dict[str, Any] = {}
    for s in leaves_stats(stats):
        lat = s.get("latency") or {}
        entry = {k: lat.get(k) for k in ("n", "median_ms", "p95_ms")}
        paint = s.get("paint_latency") or {}
        if paint.get("median_ms") is not None:
            entry.update(paint_median_ms=paint["median_ms"], paint_p95_ms=paint["p95_ms"], paint_n=paint["n"])
        out[str(s.get("kind", "?"))] = entry
    return out


def print_summary(s: dict) -> None:
    """The summary for the operator, on stdout."""
    print(
        f"frames: {s['frames']}  (fresh {s['states']['fresh']}, held {s['states']['held']}, blank {s['states']['blank']})"
    )
    if "registration_error_mm" in s:
        e = s["registration_error_mm"]
        print(
            f"registration error on the wall vs ground truth: RMS {e['rms_mm']:.3f} mm, p95 {e['p95_mm']:.3f} mm, max {e['max_mm']:.3f} mm  ({e['n']} samples)"
        )
    if "motion_to_photon_error_mm" in s:
        e = s["motion_to_photon_error_mm"]
        print(
            f"motion-to-photon error (the content when shown vs where it belongs then): RMS {e['rms_mm']:.3f} mm, p95 {e['p95_mm']:.3f} mm, max {e['max_mm']:.3f} mm"
        )
    if s.get("projector_calibration"):
        print(f"projector calibration: {s['projector_calibration']['status']}")
    lat = s.get("display_latency") or {}
    if lat.get("ms") is not None:
        print(f"display latency (camera timestamp -> light): {lat['ms']:.1f} ms ({lat['source']})")
    cv = s.get("calibration_views")
    if cv is not None:
        print(
            f"projector calibration views: {cv['views']} written to {cv['file']} "
            f"(python -m mpar_addon.calibrate projector --views {cv['file']} --scene SCENE --save)"
        )
    m = s.get("motion_sensor")
    if m is not None:
        counts = m.get("counts", {})
        fused = counts.get("fused", 0)
        fallbacks = sum(v for k, v in counts.items() if k not in ("fused", "alignments", "alignment_failed"))
        line = f"motion sensor ({m['spec']}): {m['state']}; rotation from the sensor in {fused} predictions, from vision in {fallbacks}"
        if "time_offset_ms" in m:
            line += f"; aligned (clock offset {m['time_offset_ms']:.1f} ms, residual {m['residual_deg_s']:.2f} deg/s)"
        elif m.get("missing"):
            line += f"; not aligned: {m['missing']}"
        print(line)
    print(
        f"session step: {s['session_step_ms_median']:.2f} ms median = {s['session_fps_median']:.0f} frames/s;  with push to the sink: {s['loop_with_push_fps_median']:.0f} frames/s"
    )
    if math.isfinite(s.get("capture_wait_ms_median", math.nan)):
        print(
            f"capture -> push: the session step + {s['capture_wait_ms_median']:.2f} ms median "
            f"(waiting, checks, push); stale camera frames dropped: {s.get('camera_frames_dropped', 0)}"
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
    for o in s.get("outputs", []):
        if o.get("folder") is not None:
            line = f"frames written to {o['folder']}/: {o.get('output', 0)} of {o.get('pushed', 0)}"
            if o.get("dropped"):
                line += f"; {o['dropped']} superseded by a newer frame before they were written (the sink keeps the newest)"
            if o.get("write_failed"):
                line += f"; {o['write_failed']} could not be written ({o.get('write_error')})"
            print(line)
        elif o.get("dropped"):
            print(
                f"{o.get('kind')} sink: {o['dropped']} frames superseded by a newer one before they were output"
            )
    extra = [f"{k.replace('_', ' ')} {s[k]}" for k in ("frames_skipped", "frames_refused") if s.get(k)]
    if s.get("stopped_by_signal"):
        extra.append("stopped by a signal")
    if s.get("quit_requested"):
        extra.append("stopped by the output (window closed)")
    if extra:
        print("; ".join(extra))


def run_cli(args: Any) -> int:
    """The worker as a command: ``args`` are the command line's values (see
    :func:`~mpar_addon.worker.site_config.resolve_settings`, plus ``scan``).  Runs the projection
    (or, with ``scan``, the RF scanner job), prints the summary; returns the exit status: 0, 2 on
    an :class:`~mpar_addon.errors.MparError` (one line on stderr), 3 when an output could not
    write frames (one line naming them, after the summary), 130 when interrupted."""
    values = dict(args) if isinstance(args, Mapping) else vars(args)
    try:
        settings = resolve_settings(values)
        logging.basicConfig(
            level=settings.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s"
        )
        scan = values.get("scan")
        if scan:
            from .scan import run_scan

            return run_scan(scan, settings)
        if settings.measure_latency:
            m = measure_latency(settings)
            print(
                f"camera-to-light latency: {m['latency_ms']:.1f} ms "
                f"(from {m['probes']} blinking markers over {m['frames']} frames)"
            )
            return 0
        summary = run(settings)
    except MparError as e:
        print(f"{PROG}: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"{PROG}: interrupted", file=sys.stderr)
        return 130
    print_summary(summary)
    if settings.summary_json:
        from ..fileio import atomic_write_json

        atomic_write_json(settings.summary_json, summary)
    sys.stdout.flush()
    lost = lost_frames_message(summary["outputs"])
    if lost:
        print(f"{PROG}: error: {lost}", file=sys.stderr)
        return 3
    return 0
