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
    latency_s: float, rate_hz: float, seed: int, frames: int, warmup: int, output_s: float, online: bool
) -> dict:
    layout = default_layout()
    traj = make_trajectory("handheld", layout, seed=seed)
    src = TimedSimSource(traj, frames=frames, latency_s=latency_s, seed=seed, exposure_s=0.012)
    clock = Clock()
    imu = SimImu(
        traj, src.rig, rate_hz=rate_hz, imu_from_camera3d=MOUNT, time_offset_s=OFFSET_S,
        seed=seed, clock=clock, t_start_s=0.0 if online else -CALIB_S,
    )  # fmt: skip
    fusion = GyroFusion(imu, background=False)
    if not online:
        calibrate(fusion, imu, traj, src.rig, seed, clock)
    overlay = load_overlay(ROOT / "samples" / "pipes_overlay.json")
    session = ProjectionSession(layout, SIZE, src.rig.camera, overlay, SessionConfig())
    session.set_motion_fusion(fusion)
    drawn, motion = {}, {}
    for k, f in enumerate(src):
        clock.now = f.timestamp_s + latency_s - output_s
        r = session.step(f.image, f.timestamp_s)
        src.observe_output(r.projector_frame)
        if r.diag.state == "fresh":
            drawn[k] = r.diag.display_projector_from_wall
        if k >= warmup:
            motion[r.diag.motion] = motion.get(r.diag.motion, 0) + 1
    errs = []
    for k, start in src.displayed():
        if k < warmup or k not in drawn:
            continue
        true_h = projector_from_wall_at(src.rig, traj.wall3d_from_projector3d(start))
        region = covered_tag_region(layout, true_h, SIZE)
        if region is not None:
            errs.append(wall_errors_mm(drawn[k], true_h, grid_in_polygon(region, 40.0)))
    a = fusion.alignment
    align = None
    if a is not None:
        align = (
            math.degrees(float(np.linalg.norm(rotvec_from_matrix(a.imu_from_camera3d.T @ MOUNT)))),
            (a.time_offset_s - OFFSET_S) * 1e3,
        )
    return {"errs": errs, "motion": motion, "align": align, "counts": dict(fusion.counts)}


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
    args = ap.parse_args()
    cv2.setNumThreads(2)
    print(
        f"command: python bench/bench_imu.py --seeds {args.seeds} --frames {args.frames} --warmup {args.warmup} "
        f"--rates {args.rates} --latencies {args.latencies} --output-ms {args.output_ms:g}"
        + (" --online" if args.online else "")
        + (" --skip-vision" if args.skip_vision else "")
    )
    seeds = list(range(args.seeds))
    t_all = time.perf_counter()
    print(
        "\nmotion-to-photon error on the wall, hand-held sweep (mm; RMS / p95 / max; per-seed RMS);"
        f" prediction computed {args.output_ms:g} ms before display:"
    )
    for lat_ms in (float(x) for x in args.latencies.split(",")):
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
    print(f"\n(total {time.perf_counter() - t_all:.0f} s)")


if __name__ == "__main__":
    main()
