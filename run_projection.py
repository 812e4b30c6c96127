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
exit status 2 (also under ``blender -b``, which would otherwise exit 0); frames an output could
not write end it with one line naming them and exit status 3.  Under plain Python the arguments
on both sides of a ``--`` are the worker's; under Blender only those after it.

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
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent
if str(HERE) not in sys.path:  # under `blender --python` the script's folder is not on the path
    sys.path.insert(0, str(HERE))

# Light modules (no numpy): the choices and defaults the command line offers.
from mpar_addon.io.options import HTTP_MODES, HTTP_SPEC  # noqa: E402
from mpar_addon.worker.site_config import (  # noqa: E402
    DEFAULT_SINK,
    DEFAULT_SOURCE,
    DEFAULT_STATUS_INTERVAL_S,
    LOG_LEVELS,
)


def script_argv(argv: list[str]) -> list[str]:
    """The worker's own arguments.

    Under Blender (``argv[0]`` is Blender), only what follows ``--`` (Blender reads what is
    before); with no ``--`` nothing is ours.  Under plain Python everything after the script is
    ours, on both sides of a ``--`` (a Blender command line run with Python keeps its meaning:
    ``python run_projection.py scene.json -- --frames 2`` is ``scene.json --frames 2``).
    """
    if argv and Path(argv[0]).name.lower().startswith("blender"):
        return argv[argv.index("--") + 1 :] if "--" in argv else []
    rest = list(argv[1:])
    if "--" in rest:
        i = rest.index("--")
        rest = rest[:i] + rest[i + 1 :]
    return rest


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
        help=f"folder path | folder:PATH | {HTTP_SPEC} | http://HOST:PORT | window[:N] | null | a+b (default: {DEFAULT_SINK})",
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
        choices=HTTP_MODES,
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
    p.add_argument(
        "--latency-ms",
        type=float,
        default=None,
        help="the loop's display latency, camera timestamp to light, in (0, 1000] ms (default: measured)",
    )
    p.add_argument(
        "--measure-latency",
        action="store_true",
        help="site set-up: run until the loop's latency is measured, print it, stop",
    )
    p.add_argument(
        "--motion",
        default=None,
        help="motion sensor on the rig: udp://HOST:PORT | serial:DEVICE[:BAUD] | FILE.csv | sim (with a timed sim source)",
    )
    p.add_argument("--summary-json", default=None, help="also write the run summary to this JSON file")
    p.add_argument(
        "--calibration-views",
        default=None,
        help="write the views the projector self-calibration collected to this file, for "
        "`python -m mpar_addon.calibrate projector --views FILE --scene SCENE --save`",
    )
    p.add_argument("--no-progress", action="store_true", help="no status line (same as --status-interval 0)")
    p.add_argument("--log-level", default=None, choices=LOG_LEVELS)
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(script_argv(sys.argv if argv is None else argv))
    try:
        from mpar_addon.worker.runner import run_cli
    except ImportError as e:  # numpy/OpenCV missing
        print(
            f"run_projection: error: cannot import the MPAR core ({e}); run ./dev.sh setup", file=sys.stderr
        )
        return 2
    return run_cli(args)


if __name__ == "__main__":
    # Under `blender -b --python`, an exception or a plain return would leave Blender's exit
    # status 0; sys.exit carries ours out.
    sys.exit(main())
