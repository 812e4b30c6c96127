"""Benchmark of projector self-calibration and the calibrated (markerless) mode.

On the simulated rig (1280x720 camera, 1920x1080 projector, noise 2 grey levels, blur 0.7 px),
per rig variant (lens shift, the camera offset from and tilted against the projector) and seed,
everything through the real session (rendered frames, detection, the session's own fits):

* **calibration from varied views**: random poses 1.5-2.5 m from the wall, turned up to
  +-20 deg, 3 closed-loop frames each (markers on), ``self_calibrate: true``: how many poses
  until it converges (at most 20), and the calibration against the simulator's truth: focal
  lengths (%), principal point (px), extrinsics (deg, mm), the fit's projector reprojection
  error (px RMS: the camera's corner noise carried into the projector) and the model's error
  against the truth (px RMS: the calibrated model against the true projector over the picture,
  at each view's true pose);
* **without projected markers**: >= 200 random poses (1.5-2.5 m, +-20 deg), the projector
  showing nothing but content (no marker), the session in calibrated mode with ``markers: off``:
  the registration error on the wall (mm, against ground truth, over the tagged area the picture
  covers, as bench_loop measures it), with the whole view and with its left half hidden;
* **hand-held**: the timed simulator (30 frames/s, 67 ms latency) on a hand-held path that
  aims around the wall (wobble 8 deg, distance sway 300 mm) and on the ordinary hand-held path
  (3 deg, 80 mm): seconds of motion until it converges (at most 12 s), or what it says is missing;
* **a bump**: the calibration loaded, ``markers: auto`` (a sparse check every 10 frames), the
  camera's mount turned by 1 deg at t = 3 s: when the check notices it, that the markers come
  back (marker mode), when self-calibration has converged again and how far the recovered
  calibration is from the bumped truth; motion-to-photon error on the wall per phase.

    python bench/bench_selfcal.py                          # 3 seeds x 3 rigs, 200 poses
    python bench/bench_selfcal.py --seeds 1 --poses 40     # quick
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

from mpar_addon.evaluate import covered_tag_region, grid_in_polygon, summarize, wall_errors_mm  # noqa: E402
from mpar_addon.geometry import apply_homography  # noqa: E402
from mpar_addon.projector_calibration import ProjectorCalibration  # noqa: E402
from mpar_addon.rig import Intrinsics, RigModel, invert_rigid, plane_homography, rigid, rotation_xyz  # noqa: E402
from mpar_addon.session import ProjectionSession, SessionConfig  # noqa: E402
from mpar_addon.sim.rig import SimRig, default_layout, random_pose  # noqa: E402
from mpar_addon.sim.timing import TimedSimSource, projector_from_wall_at  # noqa: E402
from mpar_addon.sim.trajectories import HandHeldTrajectory  # noqa: E402

SIZE = (1920, 1080)


def rig_variants() -> dict[str, RigModel]:
    cam = Intrinsics.from_hfov(1280, 720, 75.0)
    return {
        # the built-in rig: picture shifted up (principal point 378 px below the centre), camera
        # 90 mm above the lens, pitched 6 deg
        "default": RigModel.default(),
        # lens shift both ways, camera 60 mm aside, turned on all three axes
        "offset": RigModel(
            cam,
            Intrinsics(2304.0, 2304.0, 959.5 - 0.08 * 1920, 539.5 + 0.35 * 1080, 1920, 1080),
            rigid(rotation_xyz(6.0, -4.0, 1.0), [60.0, -90.0, 15.0]),
        ),
        # a short-throw projector, picture wholly above its axis, camera 150 mm to the side
        "short throw": RigModel(
            cam,
            Intrinsics.from_throw_ratio(1920, 1080, 0.9, shift_y=0.5),
            rigid(rotation_xyz(3.0, 8.0, -2.0), [150.0, -60.0, -20.0]),
        ),
    }


def calibration_errors(cal: ProjectorCalibration, rig: RigModel) -> dict:
    k, kt = cal.projector, rig.projector
    e, et = cal.projector_from_camera3d, rig.projector_from_camera3d
    rot = math.degrees(float(np.linalg.norm(cv2.Rodrigues(e[:3, :3] @ et[:3, :3].T)[0])))
    return {
        "fx_pct": 100 * (k.fx / kt.fx - 1),
        "fy_pct": 100 * (k.fy / kt.fy - 1),
        "cx_px": k.cx - kt.cx,
        "cy_px": k.cy - kt.cy,
        "rot_deg": rot,
        "t_mm": float(np.linalg.norm(e[:3, 3] - et[:3, 3])),
    }


def model_error_px(cal: ProjectorCalibration, rig: RigModel, poses: list[np.ndarray]) -> float:
    """RMS px: the calibrated model against the true projector, over a grid of the picture, at
    the true camera poses (what the calibration gets wrong, free of measurement noise)."""
    g = np.stack(np.meshgrid(np.linspace(0, SIZE[0] - 1, 9), np.linspace(0, SIZE[1] - 1, 6)), -1).reshape(
        -1, 2
    )
    errs = []
    for pose in poses:
        true_pw = plane_homography(rig.projector, invert_rigid(pose))
        wall = apply_homography(np.linalg.inv(true_pw), g)
        camera_from_wall3d = invert_rigid(pose @ rig.projector_from_camera3d)
        errs.append(
            np.linalg.norm(apply_homography(cal.projector_from_wall(camera_from_wall3d), wall) - g, axis=1)
        )
    e = np.concatenate(errs)
    return float(np.sqrt(np.mean(e**2)))


def calibrate_from_views(rig: RigModel, seed: int, max_poses: int = 20) -> dict:
    layout = default_layout()
    sim = SimRig(layout, rig, seed=seed)
    cfg = SessionConfig(
        detect_every=1,
        self_calibrate=True,
        self_calibrate_every_s=0.0,
        display_latency_s=0.067,
        predict=False,
    )
    session = ProjectionSession(layout, SIZE, rig.camera, None, cfg)
    rng = np.random.default_rng(1000 + seed)
    poses = []
    for k in range(max_poses):
        pose = random_pose(rng, layout, rig)
        poses.append(pose)
        out = session.markers.template.copy()
        for it in range(3):
            r = session.step(sim.render(pose, out), 10.0 * k + it / 30)
            out = r.projector_frame.copy()
        if session.calibrated.calibration is not None:
            break
    res = session.calibrated.last_result
    cal = session.calibrated.calibration
    out = {"poses": len(poses), "converged": cal is not None, "missing": [] if res is None else res.missing}
    if res is not None and res.calibration is not None:
        cal = res.calibration
        out.update(calibration_errors(cal, rig))
        out["fit_rms_px"] = res.rms_px
        out["model_px"] = model_error_px(cal, rig, poses)
        out["std"] = res.std
        out["calibration"] = cal
        # the cost of one solve on these views, against one 1920x1080x3 warpPerspective
        src = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
        t = time.perf_counter()
        for _ in range(5):
            cv2.warpPerspective(src, np.eye(3), SIZE)
        warp_ms = (time.perf_counter() - t) / 5 * 1e3
        t = time.perf_counter()
        session.calibrated.selfcal.solve()
        out["solve_ms"] = (time.perf_counter() - t) * 1e3
        out["solve_over_warp"] = out["solve_ms"] / warp_ms
    return out


def markerless(rig: RigModel, cals: list[ProjectorCalibration], n_poses: int, seed: int) -> dict:
    """Registration error without projected markers, per calibration, whole view and half hidden."""
    layout = default_layout()
    sim = SimRig(layout, rig, seed=seed)
    rng = np.random.default_rng(5000 + seed)
    cfg = SessionConfig(detect_every=1, markers="off", display_latency_s=0.067, predict=False)
    sessions = [ProjectionSession(layout, SIZE, rig.camera, None, cfg, projector_calibration=c) for c in cals]
    errs = {(i, occ): [] for i in range(len(cals)) for occ in (False, True)}
    per_pose_max = {key: [] for key in errs}
    refused = dict.fromkeys(errs, 0)
    blank = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    t0 = time.perf_counter()
    for k in range(n_poses):
        pose = random_pose(rng, layout, rig)
        truth = sim.truth(pose).projector_from_wall
        pts = grid_in_polygon(covered_tag_region(layout, truth, SIZE), 20.0)
        img = sim.render(pose, blank)
        hidden = img.copy()
        hidden[:, : img.shape[1] // 2] = 20
        for i, s in enumerate(sessions):
            for occ, frame in ((False, img), (True, hidden)):
                r = s.step(frame, 100.0 * k + (0.5 if occ else 0.0))
                if r.diag.state != "fresh" or r.diag.mode != "calibrated":
                    refused[(i, occ)] += 1
                    continue
                e = wall_errors_mm(r.diag.projector_from_wall, truth, pts)
                errs[(i, occ)].append(e)
                per_pose_max[(i, occ)].append(float(e.max()))
        if (k + 1) % max(1, n_poses // 5) == 0:
            print(
                f"  markerless: {k + 1}/{n_poses} poses ({time.perf_counter() - t0:.0f} s)", file=sys.stderr
            )
    out = {}
    for key, e in errs.items():
        s = summarize(np.concatenate(e)) if e else summarize(np.zeros(0))
        s["refused"] = refused[key]
        s["poses"] = len(e)
        out[key] = s
    return out


def _handheld(rig: RigModel, seed: int, wobble_deg: float, sway_mm: float) -> HandHeldTrajectory:
    return HandHeldTrajectory(
        default_layout(), rig, seed=seed, wobble_deg=wobble_deg, distance_sway_mm=sway_mm
    )


def handheld_convergence(
    rig: RigModel, seed: int, wobble_deg: float, sway_mm: float, max_s: float = 12.0
) -> dict:
    layout = default_layout()
    traj = _handheld(rig, seed, wobble_deg, sway_mm)
    src = TimedSimSource(traj, frames=int(max_s * 30), latency_s=0.067, layout=layout, rig=rig, seed=seed)
    cfg = SessionConfig(self_calibrate=True, display_latency_s=0.067)
    session = ProjectionSession(layout, SIZE, rig.camera, None, cfg)
    t_conv = None
    for f in src:
        r = session.step(f.image, f.timestamp_s)
        src.observe_output(r.projector_frame)
        if session.calibrated.calibration is not None:
            t_conv = f.timestamp_s
            break
    res = session.calibrated.last_result
    out = {
        "t_s": t_conv,
        "views": len(session.calibrated.selfcal.views),
        "missing": res.missing if res else [],
    }
    if res is not None and res.calibration is not None:
        out.update(calibration_errors(res.calibration, rig))
        out["fit_rms_px"] = res.rms_px
    return out


def prediction(
    rig: RigModel, cal: ProjectorCalibration, seed: int, frames: int = 150, warmup: int = 45
) -> dict:
    """Motion-to-photon error on the ordinary hand-held path at 67 ms, markers every frame
    against calibrated without markers: the prediction to display time applies to both."""
    layout = default_layout()
    out = {}
    for name, kw in (("markers", {}), ("calibrated, no markers", {"projector_calibration": cal})):
        traj = _handheld(rig, seed, 3.0, 80.0)
        src = TimedSimSource(traj, frames=frames, latency_s=0.067, layout=layout, rig=rig, seed=seed)
        cfg = SessionConfig(display_latency_s=0.067, markers="off" if kw else "on")
        session = ProjectionSession(layout, SIZE, rig.camera, None, cfg, **kw)
        drawn = {}
        for k, f in enumerate(src):
            r = session.step(f.image, f.timestamp_s)
            src.observe_output(r.projector_frame)
            if r.diag.state == "fresh":
                drawn[k] = r.diag.display_projector_from_wall
        errs = []
        for k, start in src.displayed():
            if k < warmup or k not in drawn:
                continue
            true_h = projector_from_wall_at(rig, traj.wall3d_from_projector3d(start))
            region = covered_tag_region(layout, true_h, SIZE)
            if region is not None:
                errs.append(wall_errors_mm(drawn[k], true_h, grid_in_polygon(region, 40.0)))
        out[name] = summarize(np.concatenate(errs)) if errs else summarize(np.zeros(0))
    return out


def bumped(rig: RigModel, angle_deg: float = 1.0) -> RigModel:
    e = rig.projector_from_camera3d.copy()
    e[:3, :3] = rotation_xyz(0.0, angle_deg, 0.0) @ e[:3, :3]
    return RigModel(rig.camera, rig.projector, e)


def bump_run(
    rig: RigModel, cal: ProjectorCalibration, seed: int, t_bump: float = 3.0, max_s: float = 16.0
) -> dict:
    layout = default_layout()
    traj = _handheld(rig, seed, 8.0, 300.0)
    rig_b = bumped(rig)
    src = TimedSimSource(
        traj,
        frames=int(max_s * 30),
        latency_s=0.067,
        layout=layout,
        rig=rig,
        seed=seed,
        rig_changes=[(t_bump, rig_b)],
    )
    cfg = SessionConfig(self_calibrate=True, display_latency_s=0.067)
    session = ProjectionSession(layout, SIZE, rig.camera, None, cfg, projector_calibration=cal)
    t_detect = t_markers = t_recovered = None
    drawn, modes = {}, {}
    for k, f in enumerate(src):
        r = session.step(f.image, f.timestamp_s)
        src.observe_output(r.projector_frame)
        t = f.timestamp_s
        if r.diag.state == "fresh":
            drawn[k] = r.diag.display_projector_from_wall
            modes[k] = r.diag.mode
        if t >= t_bump and t_detect is None and session.calibrated.calibration is None:
            t_detect = t
        if (
            t_detect is not None
            and t_markers is None
            and r.diag.state == "fresh"
            and r.diag.mode == "markers"
        ):
            t_markers = t
        if t_detect is not None and t_recovered is None and session.calibrated.calibration is not None:
            t_recovered = t
        if t_recovered is not None and t > t_recovered + 1.0:
            break
    phases = {
        "calibrated, before the bump": [],
        "after the bump, until detected": [],
        "markers": [],
        "calibrated, recovered": [],
    }
    for k, start in src.displayed():
        if k not in drawn or k < 30:
            continue
        true_h = projector_from_wall_at(src.rig_at(start), traj.wall3d_from_projector3d(start))
        region = covered_tag_region(layout, true_h, SIZE)
        if region is None:
            continue
        t = src.timestamp_s(k)
        if t < t_bump:
            ph = "calibrated, before the bump"
        elif modes[k] == "markers":
            ph = "markers"
        elif t_recovered is not None and t >= t_recovered:
            ph = "calibrated, recovered"
        else:
            ph = "after the bump, until detected"
        phases[ph].append(wall_errors_mm(drawn[k], true_h, grid_in_polygon(region, 40.0)))
    out = {
        "detected_after_s": None if t_detect is None else t_detect - t_bump,
        "markers_after_s": None if t_markers is None else t_markers - t_bump,
        "recovered_after_s": None if t_recovered is None else t_recovered - t_bump,
        "phases": {
            p: summarize(np.concatenate(v)) if v else summarize(np.zeros(0)) for p, v in phases.items()
        },
    }
    if session.calibrated.calibration is not None and t_recovered is not None:
        out.update(calibration_errors(session.calibrated.calibration, rig_b))
    return out


def _spread(values: list[float]) -> str:
    v = np.asarray([x for x in values if x is not None and np.isfinite(x)], float)
    if not len(v):
        return "n/a"
    return f"median {np.median(v):.3f} [{v.min():.3f}, {v.max():.3f}]"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--poses", type=int, default=200, help="random poses of the markerless test")
    ap.add_argument("--rigs", default="default,offset,short throw")
    ap.add_argument("--skip-handheld", action="store_true")
    ap.add_argument("--skip-bump", action="store_true")
    args = ap.parse_args()
    cv2.setNumThreads(2)
    print(
        f'command: python bench/bench_selfcal.py --seeds {args.seeds} --poses {args.poses} --rigs "{args.rigs}"'
    )
    rigs = {k: v for k, v in rig_variants().items() if k in args.rigs.split(",")}
    cals: dict[str, list] = {}
    print("\ncalibration from varied views (random poses 1.5-2.5 m, +-20 deg; converged after N poses):")
    print(f"  {'rig':12s} {'seed':>4s} {'poses':>5s} {'fx %':>7s} {'fy %':>7s} {'cx px':>6s} {'cy px':>6s} "
          f"{'rot deg':>7s} {'t mm':>6s} {'fit px':>6s} {'model px':>8s}")  # fmt: skip
    rows = []
    for name, rig in rigs.items():
        cals[name] = []
        for seed in range(args.seeds):
            c = calibrate_from_views(rig, seed)
            rows.append(c)
            if "calibration" not in c:
                print(f"  {name:12s} {seed:4d} {c['poses']:5d} not converged: {'; '.join(c['missing'])}")
                continue
            cals[name].append(c["calibration"] if c["converged"] else None)
            print(
                f"  {name:12s} {seed:4d} {c['poses']:5d} {c['fx_pct']:+7.3f} {c['fy_pct']:+7.3f} {c['cx_px']:+6.2f} "
                f"{c['cy_px']:+6.2f} {c['rot_deg']:7.4f} {c['t_mm']:6.3f} {c['fit_rms_px']:6.3f} {c['model_px']:8.3f}"
                + ("" if c["converged"] else "  (not converged: " + "; ".join(c["missing"]) + ")")
            )
    ok = [r for r in rows if r.get("converged")]
    print(f"  converged: {len(ok)}/{len(rows)}; poses needed {_spread([r['poses'] for r in ok])}")
    print(
        f"  one solve: {_spread([r['solve_ms'] for r in ok])} ms = {_spread([r['solve_over_warp'] for r in ok])} "
        "x one 1920x1080x3 warpPerspective"
    )
    for key, label in (("fx_pct", "|fx| %"), ("fy_pct", "|fy| %"), ("cx_px", "|cx| px"), ("cy_px", "|cy| px"),
                       ("rot_deg", "rotation deg"), ("t_mm", "translation mm"), ("fit_rms_px", "fit reprojection px"),
                       ("model_px", "model vs truth px")):  # fmt: skip
        print(f"    {label:22s} {_spread([abs(r[key]) for r in ok])}")

    print(
        f"\nwithout projected markers ({args.poses} random poses 1.5-2.5 m, +-20 deg; error on the wall, mm):"
    )
    for name, rig in rigs.items():
        good = [c for c in cals[name] if c is not None]
        if not good:
            continue
        m = markerless(rig, good, args.poses, 0)
        for occ in (False, True):
            rms = [m[(i, occ)]["rms_mm"] for i in range(len(good))]
            mx = [m[(i, occ)]["max_mm"] for i in range(len(good))]
            p95 = [m[(i, occ)]["p95_mm"] for i in range(len(good))]
            ref = sum(m[(i, occ)]["refused"] for i in range(len(good)))
            print(
                f"  {name:12s} {'left half hidden' if occ else 'whole view':16s} RMS {_spread(rms)}; p95 {_spread(p95)}; "
                f"max {_spread(mx)}  ({len(good)} calibrations; frames refused {ref})"
            )

    if not args.skip_handheld:
        print(
            "\nhand-held, timed simulator (30 frames/s, 67 ms latency): seconds until converged (at most 12 s):"
        )
        rig = rigs.get("default", next(iter(rigs.values())))
        for label, wob, sway in (
            ("aiming around (8 deg, 300 mm)", 8.0, 300.0),
            ("ordinary (3 deg, 80 mm)", 3.0, 80.0),
        ):
            for seed in range(min(2, args.seeds)):
                h = handheld_convergence(rig, seed, wob, sway)
                if h["t_s"] is None:
                    print(
                        f"  {label:30s} seed {seed}: not converged in 12 s ({h['views']} views): {'; '.join(h['missing'])}"
                    )
                else:
                    print(
                        f"  {label:30s} seed {seed}: {h['t_s']:.1f} s ({h['views']} views); fx {h['fx_pct']:+.3f} % "
                        f"cy {h['cy_px']:+.2f} px rot {h['rot_deg']:.4f} deg t {h['t_mm']:.3f} mm fit {h['fit_rms_px']:.3f} px"
                    )

    if not args.skip_handheld:
        print(
            "\nprediction to display time, ordinary hand-held path, 67 ms (motion-to-photon on the wall, mm):"
        )
        name = "default" if "default" in rigs else next(iter(rigs))
        cal = next((c for c in cals[name] if c is not None), None)
        for seed in range(min(2, args.seeds)) if cal is not None else ():
            for row, s in prediction(rigs[name], cal, seed).items():
                print(
                    f"  seed {seed} {row:24s} RMS {s['rms_mm']:.2f}  p95 {s['p95_mm']:.2f}  max {s['max_mm']:.2f}"
                )

    if not args.skip_bump:
        print("\na bump (the camera's mount turned 1 deg at t = 3 s), markers: auto (check every 10 frames):")
        name = "default" if "default" in rigs else next(iter(rigs))
        for seed in range(min(2, args.seeds)):
            cal = next((c for c in cals[name] if c is not None), None)
            if cal is None:
                break
            b = bump_run(rigs[name], cal, seed)
            f = lambda v: "never" if v is None else f"{v:.2f} s"  # noqa: E731
            line = (
                f"  seed {seed}: detected after {f(b['detected_after_s'])}, markers back after {f(b['markers_after_s'])}, "
                f"recalibrated after {f(b['recovered_after_s'])}"
            )
            if "rot_deg" in b:
                line += f" (against the bumped rig: rot {b['rot_deg']:.4f} deg, t {b['t_mm']:.3f} mm, fx {b['fx_pct']:+.3f} %)"
            print(line)
            for ph, s in b["phases"].items():
                if s["n"]:
                    print(
                        f"      motion-to-photon, {ph:32s} RMS {s['rms_mm']:.2f}  p95 {s['p95_mm']:.2f}  max {s['max_mm']:.2f} mm"
                    )


if __name__ == "__main__":
    main()
