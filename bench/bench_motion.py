"""Benchmark of the moving rig: motion-to-photon error, latency self-measurement, step cost.

On the timed simulator (mpar_addon/sim/timing.py: 1280x720 camera at 30 frames/s, 12 ms
exposure, 1920x1080 projector showing each computed frame ``latency`` after its camera frame's
timestamp), closed loop through the real session, per trajectory x latency:

* motion-to-photon error on the wall (mm): for every projector frame, the pose it was drawn
  with against the TRUE pose when it starts to be shown, over the tagged area the picture
  covers (RMS / p95 / max over frames and seeds);
* rows: "no prediction" (the frame drawn for the pose at capture time), "MPAR" (the session's
  prediction to display time, with the latency it measured itself), and "true-pose CV floor"
  (the TRUE pose at capture time extrapolated at its TRUE velocity: what constant-velocity
  extrapolation of a perfect 30 frames/s measurement gives);
* still rig: error and content motion between consecutive frames (jitter);
* the self-measured latency against the truth at 33, 67, 100 ms with +-3 ms jitter;
* step cost: the session step with and without prediction (and the latency probes), as a ratio
  to one 1920x1080x3 warpPerspective measured in the same run.

The first ``--warmup`` frames (1.5 s: first pose, latency measured) are not scored.

    python bench/bench_motion.py                      # 1 seed, 150 frames (a few minutes)
    python bench/bench_motion.py --seeds 3 --frames 180
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see mpar_addon/__init__.py

import argparse
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpar_addon.evaluate import (  # noqa: E402
    content_motion_mm,
    covered_tag_region,
    grid_in_polygon,
    summarize,
    wall_errors_mm,
)
from mpar_addon.overlay import load_overlay  # noqa: E402
from mpar_addon.session import ProjectionSession, SessionConfig  # noqa: E402
from mpar_addon.sim.rig import default_layout  # noqa: E402
from mpar_addon.sim.timing import TimedSimSource, projector_from_wall_at  # noqa: E402
from mpar_addon.sim.trajectories import constant_velocity_pose, make_trajectory  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE = (1920, 1080)
LATENCIES_S = (0.0, 1 / 30, 2 / 30, 0.1)


def run_case(
    trajectory: str,
    latency_s: float,
    seed: int,
    frames: int,
    warmup: int,
    jitter_s: float = 0.0,
    session_options: dict | None = None,
    exposure_s: float = 0.012,
    rotation_source=None,
) -> dict:
    """One closed-loop run; per scored frame the errors (mm) of the three rows, and the session's
    latency estimate at the end.  ``rotation_source(trajectory, rig) -> fn(t0_s, t1_s)``, when
    given, plugs a rotation-rate sensor (a simulated gyro) into the session's prediction."""
    layout = default_layout()
    traj = make_trajectory(trajectory, layout, seed=seed)
    src = TimedSimSource(
        traj, frames=frames, latency_s=latency_s, jitter_s=jitter_s, seed=seed, exposure_s=exposure_s
    )
    overlay = load_overlay(ROOT / "samples" / "pipes_overlay.json")
    cfg = SessionConfig(**(session_options or {}))
    session = ProjectionSession(layout, SIZE, src.rig.camera, overlay, cfg)
    if rotation_source is not None:
        session.set_rotation_source(rotation_source(traj, src.rig))
    drawn, measured, steps = {}, {}, []
    states: dict[str, int] = {}
    for f in src:
        t = time.perf_counter()
        r = session.step(f.image, f.timestamp_s)
        steps.append((time.perf_counter() - t) * 1e3)
        src.observe_output(r.projector_frame)
        k = len(steps) - 1
        if k >= warmup:
            states[r.diag.state] = states.get(r.diag.state, 0) + 1
        if r.diag.state == "fresh":
            drawn[k] = r.diag.display_projector_from_wall
            measured[k] = r.diag.projector_from_wall
    rows = {"none": [], "mpar": [], "floor": []}
    jitter, prev = [], None
    for k, start in src.displayed():
        if k < warmup or k not in drawn:
            prev = None
            continue
        true_w3p = traj.wall3d_from_projector3d(start)
        true_h = projector_from_wall_at(src.rig, true_w3p)
        region = covered_tag_region(layout, true_h, SIZE)
        if region is None:
            continue
        pts = grid_in_polygon(region, 40.0)
        rows["mpar"].append(wall_errors_mm(drawn[k], true_h, pts))
        rows["none"].append(wall_errors_mm(measured[k], true_h, pts))
        floor = constant_velocity_pose(traj, src.timestamp_s(k), start, src.rig)
        rows["floor"].append(wall_errors_mm(projector_from_wall_at(src.rig, floor), true_h, pts))
        if prev is not None:
            jitter.append(content_motion_mm(prev, drawn[k], true_h, pts))
        prev = drawn[k]
    return {
        "rows": rows,
        "jitter": jitter,
        "latency_est_s": session.latency[0],
        "latency_source": session.latency[1],
        "steps_ms": steps,
        "states": states,
    }


def _summ(chunks: list[np.ndarray]) -> dict:
    return summarize(np.concatenate(chunks)) if chunks else summarize(np.zeros(0))


def bench_cost(frames: int) -> dict:
    """Step cost with and without prediction: three closed loops (one per setting, each on its
    own simulated rig) advanced frame by frame in turn, so the machine's load hits them alike;
    only the session step is timed."""
    layout = default_layout()
    overlay = load_overlay(ROOT / "samples" / "pipes_overlay.json")
    runs = {
        "no prediction, latency fixed": {"predict": False, "display_latency_s": 2 / 30},
        "prediction, latency fixed": {"display_latency_s": 2 / 30},
        "prediction, latency measured": {},
    }
    loops = {}
    for k, v in runs.items():
        src = TimedSimSource(
            make_trajectory("handheld", layout, seed=0), frames=frames, latency_s=2 / 30, seed=0
        )
        loops[k] = (src, ProjectionSession(layout, SIZE, src.rig.camera, overlay, SessionConfig(**v)))
    steps = {k: [] for k in runs}
    pred = {k: [] for k in runs}
    states = {k: 0 for k in runs}
    ref = [warp_ref_ms()]
    for i in range(frames):
        for k in list(runs)[i % 3 :] + list(runs)[: i % 3]:
            src, session = loops[k]
            f = src.read()
            t = time.perf_counter()
            r = session.step(f.image, f.timestamp_s)
            steps[k].append((time.perf_counter() - t) * 1e3)
            src.observe_output(r.projector_frame)
            pred[k].append(r.diag.stage_ms.get("predict", 0.0))
            states[k] += r.diag.state == "fresh"
        if i % 40 == 39:
            ref.append(warp_ref_ms())
    out = {
        k: {
            "step_ms": float(np.median(steps[k][10:])),
            "predict_ms": float(np.median(pred[k][10:])),
            "predict_p95_ms": float(np.percentile(pred[k][10:], 95)),
            "fresh": states[k],
        }
        for k in runs
    }
    out["warp_ref_ms"] = float(np.median(ref))
    return out


def warp_ref_ms() -> float:
    src = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    h = np.array([[1.01, 0.02, 3.0], [0.01, 0.99, -2.0], [1e-5, 2e-5, 1.0]])
    ts = []
    for _ in range(30):
        t = time.perf_counter()
        cv2.warpPerspective(src, h, SIZE)
        ts.append(time.perf_counter() - t)
    return float(np.median(ts)) * 1e3


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=1)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--warmup", type=int, default=45)
    ap.add_argument("--trajectories", default="handheld,robot")
    ap.add_argument("--skip-table", action="store_true", help="skip the trajectory x latency table")
    ap.add_argument("--skip-still", action="store_true")
    ap.add_argument("--skip-latency", action="store_true")
    ap.add_argument("--skip-cost", action="store_true")
    ap.add_argument(
        "--perfect-gyro",
        action="store_true",
        help="also: the hand-held sweep at 67 ms with the TRUE rotation as the session's rotation source",
    )
    args = ap.parse_args()
    cv2.setNumThreads(2)
    print(
        f"command: python bench/bench_motion.py --seeds {args.seeds} --frames {args.frames} "
        f"--warmup {args.warmup} --trajectories {args.trajectories}"
        + "".join(f" --skip-{k}" for k in ("table", "still", "latency", "cost") if getattr(args, f"skip_{k}"))
        + (" --perfect-gyro" if args.perfect_gyro else "")
    )
    seeds = list(range(args.seeds))
    t_all = time.perf_counter()

    if not args.skip_table:
        bench_table(args, seeds)
    if not args.skip_still:
        bench_still(args, seeds)
    if not args.skip_latency:
        bench_latency(args, seeds)
    if not args.skip_cost:
        bench_cost_print(args)
    if args.perfect_gyro:
        bench_perfect_gyro(args, seeds)
    print(f"\n(total {time.perf_counter() - t_all:.0f} s)")


def true_rotation_source(trajectory, rig):
    """A perfect gyro: the camera's TRUE rotation between two times (``camera0_from_camera1``)."""
    pc = rig.projector_from_camera3d

    def fn(t0_s: float, t1_s: float) -> np.ndarray:
        a = trajectory.wall3d_from_projector3d(t0_s) @ pc
        b = trajectory.wall3d_from_projector3d(t1_s) @ pc
        return a[:3, :3].T @ b[:3, :3]

    return fn


def bench_perfect_gyro(args, seeds) -> None:
    print("\nhand-held, 67 ms, the TRUE rotation through set_rotation_source (translation from vision), mm:")
    res = [
        run_case("handheld", 2 / 30, s, args.frames, args.warmup, rotation_source=true_rotation_source)
        for s in seeds
    ]
    for row, label in (
        ("none", "no prediction"),
        ("mpar", "MPAR + perfect gyro"),
        ("floor", "true-pose CV floor"),
    ):
        m = _summ([e for r in res for e in r["rows"][row]])
        print(f"  {label:22s} RMS {m['rms_mm']:.2f}, p95 {m['p95_mm']:.2f}, max {m['max_mm']:.2f}")


def bench_table(args, seeds) -> None:
    print("\nmotion-to-photon error on the wall (mm; RMS / p95 / max over frames and seeds; per-seed RMS):")
    print(
        f"  {'trajectory':10s} {'latency':>8s}  {'no prediction':>22s}  {'MPAR (vision)':>22s}  {'true-pose CV floor':>22s}  latency measured"
    )
    for name in args.trajectories.split(","):
        for lat in LATENCIES_S:
            # at zero latency there is nothing to predict: today's session (the zero-latency figure)
            opts = {"predict": False} if lat == 0 else None
            res = [run_case(name, lat, s, args.frames, args.warmup, session_options=opts) for s in seeds]
            cells = []
            for row in ("none", "mpar", "floor"):
                s = _summ([e for r in res for e in r["rows"][row]])
                per = [_summ(r["rows"][row])["rms_mm"] for r in res]
                cells.append(f"{s['rms_mm']:6.2f} / {s['p95_mm']:5.2f} / {s['max_mm']:5.1f}")
                cells[-1] += "" if len(per) < 2 else f" ({min(per):.2f}-{max(per):.2f})"
            ests = ", ".join(
                "-" if r["latency_est_s"] is None else f"{r['latency_est_s'] * 1e3:.1f}" for r in res
            )
            print(
                f"  {name:10s} {lat * 1e3:6.1f}ms  {cells[0]:>22s}  {cells[1]:>22s}  {cells[2]:>22s}  {ests} ms"
            )
            sys.stdout.flush()


def bench_still(args, seeds) -> None:
    print("\nstill rig (67 ms latency): error and content motion between consecutive frames (mm):")
    for pred in (False, True):
        res = [
            run_case("still", 2 / 30, s, args.frames, args.warmup, session_options={"predict": pred})
            for s in seeds
        ]
        e = _summ([c for r in res for c in r["rows"]["mpar"]])
        j = _summ([c for r in res for c in r["jitter"]])
        print(
            f"  prediction {'on ' if pred else 'off'}: error RMS {e['rms_mm']:.3f}, max {e['max_mm']:.3f}; "
            f"frame-to-frame content motion RMS {j['rms_mm']:.4f}, p95 {j['p95_mm']:.4f}, max {j['max_mm']:.4f}"
        )


def bench_latency(args, seeds) -> None:
    print("\nself-measured latency, +-3 ms jitter (hand-held sweep; truth -> measured, error):")
    for lat in (1 / 30, 2 / 30, 0.1, 0.05, 0.045):
        out = []
        for s in seeds:
            r = run_case("handheld", lat, s, args.frames, args.frames, jitter_s=0.003)
            est = r["latency_est_s"]
            out.append("not measured" if est is None else f"{est * 1e3:.1f} ms ({(est - lat) * 1e3:+.1f})")
        print(f"  {lat * 1e3:5.1f} ms -> {', '.join(out)}")
        sys.stdout.flush()


def bench_cost_print(args) -> None:
    cost = bench_cost(args.frames)
    print(
        "\nstep cost (hand-held, 67 ms; three closed loops advanced in turn; medians; "
        "ratio to one 1920x1080x3 warpPerspective in the same run):"
    )
    base = cost["no prediction, latency fixed"]["step_ms"]
    ref = cost.pop("warp_ref_ms")
    for label, c in cost.items():
        print(
            f"  {label:30s} step {c['step_ms']:6.2f} ms = {c['step_ms'] / ref:.3f} warps "
            f"({c['step_ms'] - base:+.2f} ms); prediction + probes {c['predict_ms']:.3f} ms = "
            f"{c['predict_ms'] / ref:.3f} warps (p95 {c['predict_p95_ms']:.3f} ms); fresh {c['fresh']}/{args.frames}"
        )
    print(f"  reference warpPerspective: {ref:.2f} ms")


if __name__ == "__main__":
    main()
