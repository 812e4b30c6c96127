#!/usr/bin/env python3
"""MPAR headless worker: camera frames in, warped projector frames out.

    python run_projection.py                          # the built-in simulated rig, 300 frames
    python run_projection.py samples/pipes_scene.json --source 0 --sink http
    python run_projection.py scene.blend --frames 30  # a .blend read with the bpy module
    blender -b scene.blend --python run_projection.py -- --sink http

With no scene, the built-in demo (samples/pipes_scene.json) runs on the simulated rig and prints
the registration error on the wall against the simulator's ground truth, the frame rate and the
per-stage milliseconds.  Any problem with the inputs ends the run with one line on stderr and
exit status 2 (also under ``blender -b``, which would otherwise exit 0).
"""

from __future__ import annotations

import argparse
import logging
import math
import signal
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # under `blender --python` the script's folder is not on the path
    sys.path.insert(0, str(HERE))

DEFAULT_SCENE = HERE / "samples" / "pipes_scene.json"
DEFAULT_SINK = "out/projector_frames"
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
        "--source",
        default="sim",
        help="sim | camera index | video file | image folder | stream URL (default: sim)",
    )
    p.add_argument(
        "--sink",
        default=DEFAULT_SINK,
        help=f"folder path | folder:PATH | http[:PORT] | http://HOST:PORT | window[:N] | null (default: {DEFAULT_SINK})",
    )
    p.add_argument("--frames", type=int, default=None, help="stop after N frames (sim default: 300)")
    p.add_argument("--seed", type=int, default=0, help="simulated rig's trajectory and noise seed")
    p.add_argument("--eye", default=None, help="observer eye 'x,y,z' in wall mm (observer-dependent content)")
    p.add_argument("--observer", default=None, help="use the scene's observer of this name")
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="let the http sink bind a non-loopback address (a token is then required)",
    )
    p.add_argument(
        "--hold-s", type=float, default=None, help="hold the last good pose this long before blanking"
    )
    p.add_argument("--summary-json", default=None, help="also write the run summary to this JSON file")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.add_argument("--log-level", default="WARNING", choices=["DEBUG", "INFO", "WARNING", "ERROR"])
    return p


# ---------------------------------------------------------------------------------------------


class Progress:
    """A one-line progress bar on stderr (in place on a terminal, every 10 % otherwise)."""

    def __init__(self, total: int | None, enabled: bool):
        self.total = total
        self.enabled = enabled and bool(total)
        self.tty = sys.stderr.isatty()
        self._last_decile = -1
        self._t0 = time.monotonic()

    def update(self, done: int, status: str = "") -> None:
        if not self.enabled:
            return
        frac = min(1.0, done / self.total)
        if self.tty:
            bar = "#" * int(30 * frac)
            sys.stderr.write(f"\r[{bar:<30}] {done}/{self.total} {status}   ")
            sys.stderr.flush()
        elif int(frac * 10) > self._last_decile:
            self._last_decile = int(frac * 10)
            sys.stderr.write(f"progress {done}/{self.total} ({frac:.0%}) {status}\n")

    def close(self) -> None:
        if self.enabled and self.tty:
            sys.stderr.write("\n")


def _parse_eye(text: str):
    import numpy as np

    from mpar_addon.errors import ConfigError

    try:
        eye = np.array([float(v) for v in text.split(",")])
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


def make_overlay(scene):
    """The scene's overlay, plus its BIM content when it names an IFC model."""
    if scene.ifc:
        try:
            from mpar_addon.bim_overlay import provider_from_scene
        except ImportError:
            provider_from_scene = None
        if provider_from_scene is not None:
            return provider_from_scene(scene)
    return scene.overlay


def run(args) -> dict:
    import numpy as np

    from mpar_addon.errors import ConfigError, SourceError
    from mpar_addon.evaluate import covered_tag_region, grid_in_polygon, summarize, wall_errors_mm
    from mpar_addon.rig import RigModel
    from mpar_addon.session import ProjectionSession
    from mpar_addon.sinks import open_sink
    from mpar_addon.sources import open_source

    scene = load_any_scene(args.scene)
    cfg = scene.session_config()
    if args.hold_s is not None:
        if not (math.isfinite(args.hold_s) and args.hold_s >= 0):
            raise ConfigError(f"--hold-s must be >= 0, got {args.hold_s}")
        cfg.hold_s = args.hold_s
    if args.frames is not None and args.frames <= 0:
        raise ConfigError(f"--frames must be positive, got {args.frames}")

    is_sim = args.source == "sim" or args.source.startswith("sim:")
    frames = args.frames if args.frames is not None else (300 if is_sim else None)
    src_opts = {}
    if is_sim:
        rig = scene.rig or RigModel.default()
        if rig.projector.size != tuple(scene.projector_size):
            raise ConfigError(
                f"scene projector size {scene.projector_size} differs from the rig's {rig.projector.size}"
            )
        src_opts = {
            "layout": scene.layout,
            "rig": rig,
            "frames": frames,
            "seed": args.seed,
            "sim_options": scene.sim,
        }
        intrinsics = scene.camera_intrinsics or rig.camera
    else:
        intrinsics = scene.camera_intrinsics
    source = open_source(args.source, **src_opts)
    try:
        sink = open_sink(args.sink, allow_remote=args.allow_remote)
    except BaseException:
        source.close()
        raise
    overlay = make_overlay(scene)
    session = ProjectionSession(scene.layout, scene.projector_size, intrinsics, overlay, cfg)
    if args.observer:
        match = [o for o in scene.observers if o.name == args.observer]
        if not match:
            raise ConfigError(
                f"--observer {args.observer!r}: the scene has {[o.name for o in scene.observers] or 'no observers'}"
            )
        session.set_eye(match[0].eye_mm)
    if args.eye:
        session.set_eye(_parse_eye(args.eye))

    url = getattr(sink, "url", None)
    if url:
        print(f"projector page: {url}", flush=True)

    stop = {"flag": False}

    def _stop(signum, _frame):
        stop["flag"] = True

    old = {s: signal.signal(s, _stop) for s in (signal.SIGINT, signal.SIGTERM)}
    progress = Progress(frames, not args.no_progress)
    stage_ms: dict[str, list[float]] = {}
    step_ms, loop_ms, errors, states = [], [], [], {"fresh": 0, "held": 0, "blank": 0}
    n = 0
    failures = 0
    got_any = False
    t_start = time.perf_counter()
    try:
        while not stop["flag"] and (frames is None or n < frames):
            frame = source.read(0.25)
            if frame is None:
                if source.ended:
                    break
                # the camera dropped out (it is being reopened): hold, then blank, on the live clock
                sink.push(
                    session.no_frame(time.monotonic()).projector_frame, {"seq": n, "state": "no camera"}
                )
                continue
            got_any = True
            t_capture = time.monotonic() if getattr(source, "virtual_clock", is_sim) else frame.timestamp_s
            t0 = time.perf_counter()
            try:
                result = session.step(frame.image, frame.timestamp_s)
            except Exception as e:  # one bad frame must not stop the projection: skip it
                failures += 1
                log.warning("frame %d skipped: %s: %s", n, type(e).__name__, e)
                result = session.no_frame(frame.timestamp_s, reason=f"frame skipped: {e}")
                sink.push(
                    result.projector_frame, {"t_capture_s": t_capture, "seq": n, "state": result.diag.state}
                )
                n += 1
                continue
            t1 = time.perf_counter()
            sink.push(
                result.projector_frame, {"t_capture_s": t_capture, "seq": n, "state": result.diag.state}
            )
            t2 = time.perf_counter()
            if hasattr(source, "observe_output"):
                source.observe_output(result.projector_frame.copy())
            step_ms.append((t1 - t0) * 1e3)
            loop_ms.append((t2 - t0) * 1e3)
            for k, v in result.diag.stage_ms.items():
                stage_ms.setdefault(k, []).append(v)
            stage_ms.setdefault("push", []).append((t2 - t1) * 1e3)
            states[result.diag.state] += 1
            truth = source.truth() if hasattr(source, "truth") else None
            if truth is not None and result.diag.projector_from_wall is not None:
                region = covered_tag_region(scene.layout, truth.projector_from_wall, scene.projector_size)
                if region is not None:
                    errors.append(
                        wall_errors_mm(
                            result.diag.projector_from_wall,
                            truth.projector_from_wall,
                            grid_in_polygon(region, 40.0),
                        )
                    )
            n += 1
            d = result.diag
            progress.update(n, f"{d.state} tags={d.tags_used} markers={d.markers_used}")
    finally:
        progress.close()
        for s, h in old.items():
            signal.signal(s, h)
        sink_stats = sink.stats() if hasattr(sink, "stats") else {}
        sink.close()
        source.close()
    if not got_any:
        raise SourceError(f"source {args.source!r} opened but gave no frames")
    wall = time.perf_counter() - t_start
    med = float(np.median(step_ms))
    summary = {
        "frames": n,
        "states": states,
        "session_step_ms_median": med,
        "session_fps_median": 1000.0 / med if med > 0 else float("inf"),
        "loop_with_push_ms_median": float(np.median(loop_ms)),
        "loop_with_push_fps_median": 1000.0 / float(np.median(loop_ms)),
        "stage_ms_median": {k: float(np.median(v)) for k, v in stage_ms.items()},
        "wall_clock_s": wall,
        "sink": {k: v for k, v in sink_stats.items() if isinstance(v, (int, float, str))},
        "frames_skipped": failures,
    }
    if errors:
        summary["registration_error_mm"] = summarize(np.concatenate(errors))
    if stop["flag"]:
        summary["stopped_by_signal"] = True
    return summary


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


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(script_argv(sys.argv if argv is None else argv))
    logging.basicConfig(level=args.log_level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    try:
        from mpar_addon.errors import MparError
    except ImportError as e:  # numpy/OpenCV missing
        print(
            f"run_projection: error: cannot import the MPAR core ({e}); run ./dev.sh setup", file=sys.stderr
        )
        return 2
    try:
        summary = run(args)
    except MparError as e:
        print(f"run_projection: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("run_projection: interrupted", file=sys.stderr)
        return 130
    print_summary(summary)
    if args.summary_json:
        from mpar_addon.fileio import atomic_write_json

        atomic_write_json(args.summary_json, summary)
    return 0


if __name__ == "__main__":
    # Under `blender -b --python`, an exception or a plain return would leave Blender's exit
    # status 0; sys.exit carries ours out.
    sys.exit(main())
