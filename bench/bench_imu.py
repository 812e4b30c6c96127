"""Benchmark of gyro-aided prediction: motion-to-photon error with the simulated IMU.

The closed loop of bench/bench_motion.py (timed simulator, 30 frames/s, the real session with
its self-measured latency, hand-held sweep: walking along the wall at ~2 m, aim wobble of a few
degrees at 0.2-0.5 Hz, ~0.05 deg tremor at 7-10 Hz), with a simulated IMU on the rig
(mpar_addon/sim/imu.py: MEMS-grade noise 0.01 deg/s/sqrt(Hz), random bias ~0.3 deg/s per axis,
4 ms latency, mounted 2.7 deg off the camera axes, clock 12 ms off) and the session's predictor
taking its rotation from :class:`mpar_addon.motion.fusion.GyroFusion`.

Timing model: the prediction for camera frame k (timestamp t_k, mid-exposure) is computed at
``t_k + latency - output`` and the frame is shown at ``t_k + latency``; ``output`` (default
33 ms: a vsync wait and the projector's own processing) is what no sensor can see ahead of, so
the gyro covers ``[t_k, t_k + latency - output - 4 ms]`` and the rest is extrapolated.

Alignment: by default the IMU-to-camera rotation, clock offset and bias are estimated (by
:func:`mpar_addon.motion.imu_align.estimate_alignment`, nothing typed in) from the 15 s of
motion before the scored run, from camera poses with 0.03 deg of noise (a stand-in for the
session's poses: a 15 s closed loop per case would take minutes each); during the run the fusion
keeps re-estimating from the session's own poses.  ``--online`` instead starts the fusion with
nothing and lets it align from the session's poses alone (longer run; the first frames are
vision-only until it converges).

Rows: "vision" (bench_motion's MPAR row: the session's prediction without a sensor) and the
gyro at each rate.  Errors are over the tagged area the picture covers, against the TRUE pose
at display time (RMS / p95 / max over frames and seeds, per-seed RMS in brackets).

    python bench/bench_imu.py                             # 3 seeds, 150 frames (~20 min here)
    python bench/bench_imu.py --seeds 1 --rates 400 --latencies 67
    python bench/bench_imu.py --online --seeds 1 --frames 450 --warmup 300
    python bench/bench_imu.py --seeds 0 --faults           # only the sensor-fault run
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see mpar_addon/__init__.py

import argparse
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_motion import ROOT, SIZE, _summ, run_case  # noqa: E402

from mpar_addon.evaluate import covered_tag_region, grid_in_polygon, wall_errors_mm  # noqa: E402
from mpar_addon.geometry import apply_homography  # noqa: E402
from mpar_addon.motion.fusion import GyroFusion  # noqa: E402
from mpar_addon.motion.imu_align import (
    estimate_alignment,
    matrix_from_rotvec,
    rotvec_from_matrix,
    visual_rates,
)  # noqa: E402
from mpar_addon.overlay import load_overlay  # noqa: E402
from mpar_addon.session import ProjectionSession, SessionConfig  # noqa: E402
from mpar_addon.sim.imu import SimImu  # noqa: E402
from mpar_addon.sim.rig import default_layout  # noqa: E402
from mpar_addon.sim.timing import TimedSimSource, projector_from_wall_at  # noqa: E402
from mpar_addon.sim.trajectories import make_trajectory  # noqa: E402

CALIB_S = 15.0
MOUNT = matrix_from_rotvec(np.radians([1.5, -2.0, 1.0]))  # imu_from_camera3d, 2.7 deg
OFFSET_S = 0.012


class Clock:
    """The simulated time at which the session computes its prediction."""

    now = -math.inf

    def __call__(self) -> float:
        return self.now


def calibrate(fusion: GyroFusion, imu: SimImu, traj, rig, seed: int, clock: Clock) -> None:
    """The alignment from the ``CALIB_S`` before t = 0: noisy camera poses vs. the gyro."""
    rng = np.random.default_rng(1000 + seed)
    t = np.arange(-CALIB_S, 0.0, 1.0 / 30.0)
    r = []
    for ti in t:
        m = traj.wall3d_from_projector3d(ti) @ rig.projector_from_camera3d
        r.append(m[:3, :3] @ matrix_from_rotvec(rng.normal(0, math.radians(0.03), 3)))
    clock.now = 0.0
    fusion.poll()
    gt = np.array([g[0] for g in fusion._gyro])
    g = np.array([g[1] for g in fusion._gyro])
    est = estimate_alignment(*visual_rates(t, np.array(r), stride=3), gt, g)
    fusion.alignment = est if est.converged else None
    fusion.last_attempt = est


def run_imu_case(
    latency_s: float,
    rate_hz: float,
    seed: int,
    frames: int,
    warmup: int,
    output_s: float,
    online: bool,
    faults: dict | None = None,
) -> dict:
    layout = default_layout()
    traj = make_trajectory("handheld", layout, seed=seed)
    src = TimedSimSource(traj, frames=frames, latency_s=latency_s, seed=seed, exposure_s=0.012)
    clock = Clock()
    imu = SimImu(
        traj, src.rig, rate_hz=rate_hz, imu_from_camera3d=MOUNT, time_offset_s=OFFSET_S,
        seed=seed, clock=clock, t_start_s=0.0 if online else -CALIB_S, **(faults or {}),
    )  # fmt: skip
    fusion = GyroFusion(imu, background=False)
    if not online:
        calibrate(fusion, imu, traj, src.rig, seed, clock)
    overlay = load_overlay(ROOT / "samples" / "pipes_overlay.json")
    session = ProjectionSession(layout, SIZE, src.rig.camera, overlay, SessionConfig())
    session.set_motion_fusion(fusion)
    drawn, motion, state_of = {}, {}, {}
    for k, f in enumerate(src):
        clock.now = f.timestamp_s + latency_s - output_s
        r = session.step(f.image, f.timestamp_s)
        src.observe_output(r.projector_frame)
        if r.diag.state == "fresh":
            drawn[k] = r.diag.display_projector_from_wall
        state_of[k] = r.diag.motion
        if k >= warmup:
            motion[r.diag.motion] = motion.get(r.diag.motion, 0) + 1
    errs, frames_out, prev = [], [], None
    for k, start in src.displayed():
        if k < warmup or k not in drawn:
            prev = None
            continue
        true_h = projector_from_wall_at(src.rig, traj.wall3d_from_projector3d(start))
        region = covered_tag_region(layout, true_h, SIZE)
        if region is None:
            prev = None
            continue
        pts = grid_in_polygon(region, 40.0)
        errs.append(wall_errors_mm(drawn[k], true_h, pts))
        # where the content lands minus where it belongs (mm, wall), on a fixed set of points
        probe = region.mean(axis=0)[None, :] + np.array([[0.0, 0.0], [300.0, 0.0], [0.0, 200.0]])
        landed = apply_homography(np.linalg.inv(true_h), apply_homography(drawn[k], probe))
        vec = landed - probe
        jump = None if prev is None else float(np.max(np.linalg.norm(vec - prev, axis=1)))
        frames_out.append(
            (src.timestamp_s(k), state_of.get(k, ""), float(np.sqrt(np.mean(errs[-1] ** 2))), jump)
        )
        prev = vec
    a = fusion.alignment
    align = None
    if a is not None:
        align = (
            math.degrees(float(np.linalg.norm(rotvec_from_matrix(a.imu_from_camera3d.T @ MOUNT)))),
            (a.time_offset_s - OFFSET_S) * 1e3,
        )
    return {
        "errs": errs,
        "motion": motion,
        "align": align,
        "counts": dict(fusion.counts),
        "frames": frames_out,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--frames", type=int, default=150)
    ap.add_argument("--warmup", type=int, default=45)
    ap.add_argument("--rates", default="400,1000")
    ap.add_argument("--latencies", default="67,100", help="ms")
    ap.add_argument(
        "--output-ms", type=float, default=33.0, help="prediction computed this long before display"
    )
    ap.add_argument("--online", action="store_true", help="align from the session's poses only")
    ap.add_argument("--skip-vision", action="store_true")
    ap.add_argument("--faults", action="store_true", help="also: a 200 ms stall and a disconnect")
    args = ap.parse_args()
    cv2.setNumThreads(2)
    print(
        f"command: python bench/bench_imu.py --seeds {args.seeds} --frames {args.frames} --warmup {args.warmup} "
        f"--rates {args.rates} --latencies {args.latencies} --output-ms {args.output_ms:g}"
        + (" --online" if args.online else "")
        + (" --skip-vision" if args.skip_vision else "")
        + (" --faults" if args.faults else "")
    )
    seeds = list(range(args.seeds))
    t_all = time.perf_counter()
    print(
        "\nmotion-to-photon error on the wall, hand-held sweep (mm; RMS / p95 / max; per-seed RMS);"
        f" prediction computed {args.output_ms:g} ms before display:"
    )
    for lat_ms in (float(x) for x in args.latencies.split(",")) if seeds else ():
        lat = lat_ms / 1e3
        if not args.skip_vision:
            res = [run_case("handheld", lat, s, args.frames, args.warmup)["rows"]["mpar"] for s in seeds]
            s_all = _summ([e for r in res for e in r])
            per = ", ".join(f"{_summ(r)['rms_mm']:.2f}" for r in res)
            print(
                f"  {lat_ms:5.0f} ms  vision only   {s_all['rms_mm']:6.2f} / {s_all['p95_mm']:5.2f} / {s_all['max_mm']:5.1f}  ({per})"
            )
            sys.stdout.flush()
        for rate in (float(x) for x in args.rates.split(",")):
            res = [
                run_imu_case(lat, rate, s, args.frames, args.warmup, args.output_ms / 1e3, args.online)
                for s in seeds
            ]
            s_all = _summ([e for r in res for e in r["errs"]])
            per = ", ".join(f"{_summ(r['errs'])['rms_mm']:.2f}" for r in res)
            aligns = "; ".join(
                "not aligned" if r["align"] is None else f"{r['align'][0]:.2f} deg, {r['align'][1]:+.1f} ms"
                for r in res
            )
            states: dict[str, int] = {}
            for r in res:
                for k, v in r["motion"].items():
                    states[k] = states.get(k, 0) + v
            print(
                f"  {lat_ms:5.0f} ms  gyro {rate:4.0f} Hz  {s_all['rms_mm']:6.2f} / {s_all['p95_mm']:5.2f} / {s_all['max_mm']:5.1f}  ({per})"
                f"  alignment error: {aligns}; scored frames: {states}"
            )
            sys.stdout.flush()
    if args.faults:
        print(
            "\nsensor faults (67 ms, 400 Hz, seed 0): a 200 ms stall from t = 2.5 s, a disconnect at"
            " t = 4.0 s; per frame: motion state, RMS error (mm), jump = change of the error from the"
            " previous frame (mm, max over 3 wall points)"
        )
        faults = {"dropouts": [(2.5, 2.7)], "disconnect_at_s": 4.0}
        r = run_imu_case(
            0.067, 400.0, 0, max(args.frames, 150), args.warmup, args.output_ms / 1e3, args.online, faults
        )
        phases = {"fused": [], "vision only": []}
        jumps = {"steady": [], "switch": []}
        prev_state = None
        for _t, state, rms, jump in r["frames"]:
            phases["fused" if state == "fused" else "vision only"].append(rms)
            if jump is not None:
                jumps["switch" if prev_state is not None and state != prev_state else "steady"].append(jump)
            prev_state = state
        for name, v in phases.items():
            if v:
                print(
                    f"  {name:12s} {len(v):3d} frames, RMS {np.sqrt(np.mean(np.square(v))):.2f} mm, max {max(v):.2f} mm"
                )
        for name, v in jumps.items():
            if v:
                print(
                    f"  jump at {name:6s} frames: max {max(v):.2f} mm, median {np.median(v):.2f} mm ({len(v)} frames)"
                )
        print(f"  states: {r['motion']}; fusion counts: {r['counts']}")
    print(f"\n(total {time.perf_counter() - t_all:.0f} s)")


if __name__ == "__main__":
    main()
