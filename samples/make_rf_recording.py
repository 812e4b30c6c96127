"""Write a simulated RF-scanner recording (the format of ``mpar_addon.rf.sources``) and replay it.

The recording is a directory: ``recording.json`` (scanner, camera, per camera frame the scanner
tag's corners as found in the rendered frame, the session-like registration and the wall tags'
corners), ``sensor.npz`` (timestamped 21 x 21 RF frames with their depth channel, and the true
scanner placements as ``truth_wall_from_sensor``) and, with ``--images``, ``camera/*.png``.
Nothing is kept in the repository: generate it where you need it.

    .venv/bin/python samples/make_rf_recording.py out/rf_recording --frames 300
    .venv/bin/python samples/make_rf_recording.py out/rf_recording --replay

A 300-frame recording is ~1 MB without images (~45 MB with them).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpar_addon.errors import MparError  # noqa: E402
from mpar_addon.rf.pipeline import replay  # noqa: E402
from mpar_addon.rf.recording import load_recording  # noqa: E402
from mpar_addon.rf.sim_sweep import simulate_recording  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("out", nargs="?", default="out/rf_recording", help="recording directory")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--images", action="store_true", help="also store the camera frames as PNG")
    ap.add_argument(
        "--replay", action="store_true", help="replay an existing recording and print the detections"
    )
    args = ap.parse_args(argv)
    try:
        if not args.replay:
            path = simulate_recording(args.out, args.frames, args.seed, save_images=args.images)
            size = sum(p.stat().st_size for p in Path(path).rglob("*") if p.is_file())
            print(f"wrote {path} ({args.frames} frames, {size / 1e6:.1f} MB)")
        rec = load_recording(args.out)
        pipeline = replay(rec, map_rect_mm=(1250.0, 550.0, 2350.0, 1450.0))
        print("\n".join(pipeline.summary()))
        return 0
    except MparError as e:
        print(f"make_rf_recording: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
