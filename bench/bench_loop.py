"""Benchmark of the projection loop (issue: the projection loop, end to end).

Accuracy: on the simulated rig (1280x720 camera, 1920x1080 projector, noise 2 grey levels, blur
0.7 px), over N random poses 1.5-2.5 m from the wall turned up to +-20 deg, the registration
error on the wall (mm, against ground truth) over the area spanned by the tags the projector
covers.  Three methods:

* plain: the paper done plainly with OpenCV defaults - aruco corners + cornerSubPix,
  cv2.findHomography on the wall tags' corners, one projected marker (its 4 corners; at the
  picture's centre, or the first of 9 spots where it is detected).
* mpar, first frame: the product's session on the first frame after a jump to a new pose.
* mpar, settled: the same session two frames later (its markers moved off the printed tags).

Speed: the session on a 300-frame hand-held sweep (camera frames rendered closed-loop first,
then replayed), per-stage medians, with a null sink and with the http sink streaming to a local
client; ratio to one cv2.warpPerspective of a 1920x1080x3 frame measured in the same run.

    python bench/bench_loop.py                 # 200 poses, 300 frames
    python bench/bench_loop.py --poses 20 --frames 100   # quick
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see mpar_addon/__init__.py

import argparse
import sys
import threading
import time
import urllib.request
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpar_addon.evaluate import covered_tag_region, grid_in_polygon, summarize, wall_errors_mm  # noqa: E402
from mpar_addon.geometry import apply_homography  # noqa: E402
from mpar_addon.overlay import load_overlay  # noqa: E402
from mpar_addon.projector_markers import Tile  # noqa: E402
from mpar_addon.registration import TagDetector, refine_corners  # noqa: E402
from mpar_addon.session import ProjectionSession, SessionConfig  # noqa: E402
from mpar_addon.sim.rig import SimRig, default_layout, random_pose, trajectory  # noqa: E402
from mpar_addon.tags import PROJECTOR_ID_RANGE, tag_cells  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SIZE = (1920, 1080)


def plain_marker_frame(cx: int, cy: int, cell: int = 20) -> tuple[np.ndarray, Tile]:
    frame = np.zeros((SIZE[1], SIZE[0], 3), np.uint8)
    s, q = 8 * cell, int(1.5 * cell)
    x0, y0 = cx - s // 2, cy - s // 2
    frame[y0 - q : y0 + s + q, x0 - q : x0 + s + q] = 255
    mid = PROJECTOR_ID_RANGE.start
    frame[y0 : y0 + s, x0 : x0 + s] = cv2.resize(tag_cells(mid), (s, s), interpolation=cv2.INTER_NEAREST)[
        ..., None
    ]
    return frame, Tile(mid, x0, y0, cell)


def plain_estimate(sim: SimRig, layout, pose, detector: TagDetector):
    """The paper's method with OpenCV defaults; None when no marker spot is detected."""
    for cx, cy in [
        (960, 540),
        (560, 540),
        (1360, 540),
        (960, 300),
        (960, 780),
        (560, 300),
        (1360, 300),
        (560, 780),
        (1360, 780),
    ]:
        frame, tile = plain_marker_frame(cx, cy)
        gray = cv2.cvtColor(sim.render(pose, frame), cv2.COLOR_BGR2GRAY)
        dets = detector.detect(gray)
        marker = [c for i, c in zip(dets.ids, dets.corners, strict=True) if i == tile.id]
        wall = [
            (layout.by_id[int(i)].corners_mm(), c)
            for i, c in zip(dets.ids, dets.corners, strict=True)
            if int(i) in layout.by_id
        ]
        if marker and wall:
            camera_from_wall, _ = cv2.findHomography(
                np.vstack([a for a, _ in wall]), np.vstack([b for _, b in wall]), 0
            )
            camera_from_projector, _ = cv2.findHomography(tile.corners_px(), marker[0], 0)
            return np.linalg.inv(camera_from_projector) @ camera_from_wall
    return None


def bench_accuracy(n_poses: int, seed: int) -> dict:
    layout = default_layout()
    sim = SimRig(layout, seed=seed)
    overlay = load_overlay(ROOT / "samples" / "pipes_overlay.json")
    rng = np.random.default_rng(seed)
    plain_det = TagDetector(refine="subpix")
    sessions = {
        "mpar": ProjectionSession(layout, SIZE, sim.rig.camera, overlay, SessionConfig(detect_every=1)),
        "mpar_no_intrinsics": ProjectionSession(
            layout, SIZE, None, overlay, SessionConfig(detect_every=1, use_intrinsics=False)
        ),
    }
    res: dict[str, list] = {
        "plain": [],
        "mpar first frame": [],
        "mpar settled": [],
        "mpar no intrinsics, settled": [],
    }
    plain_fail = 0
    fails = {k: 0 for k in res}
    t0 = time.perf_counter()
    for k in range(n_poses):
        pose = random_pose(rng, layout, sim.rig)
        truth = sim.truth(pose)
        pts = grid_in_polygon(covered_tag_region(layout, truth.projector_from_wall, SIZE), 20.0)
        est = plain_estimate(sim, layout, pose, plain_det)
        if est is None:
            plain_fail += 1
        else:
            res["plain"].append(wall_errors_mm(est, truth.projector_from_wall, pts))
        for name, session in sessions.items():
            out = session.step(np.zeros((720, 1280, 3), np.uint8), 1e6 * k)  # forget the last pose
            out = out.projector_frame.copy()
            for it in range(3):
                r = session.step(sim.render(pose, out), 1e6 * k + it / 60)
                out = r.projector_frame.copy()
                key = None
                if name == "mpar":
                    key = "mpar first frame" if it == 0 else ("mpar settled" if it == 2 else None)
                elif it == 2:
                    key = "mpar no intrinsics, settled"
                if key:
                    if r.diag.state != "fresh":
                        fails[key] += 1
                    else:
                        res[key].append(
                            wall_errors_mm(r.diag.projector_from_wall, truth.projector_from_wall, pts)
                        )
        if (k + 1) % max(1, n_poses // 10) == 0:
            print(f"  accuracy: {k + 1}/{n_poses} poses ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)
    out = {}
    for key, errs in res.items():
        s = summarize(np.concatenate(errs)) if errs else summarize(np.zeros(0))
        s["poses"] = len(errs)
        s["failed_poses"] = plain_fail if key == "plain" else fails[key]
        s["per_pose_rms_median_mm"] = (
            float(np.median([np.sqrt(np.mean(e**2)) for e in errs])) if errs else float("nan")
        )
        out[key] = s
    return out


LENS = [-0.25, 0.08, 0.0005, -0.0003, 0.0]  # a wide webcam's barrel distortion (k1 k2 p1 p2 k3)


def bench_distortion(n_poses: int, seed: int) -> dict:
    """A camera with lens distortion: the session with the calibrated lens model, and without
    it (default gates: how many poses it refuses; gates opened: the error it would make)."""
    layout = default_layout()
    sim = SimRig(layout, seed=seed, camera_distortion=LENS)
    rng = np.random.default_rng(seed + 1)
    variants = {
        "with the lens model": ({}, LENS),
        "without, default gates": ({}, None),
        "without, gates opened": ({"max_rms_px": 50.0}, None),
    }
    errs = {k: [] for k in variants}
    refused = {k: 0 for k in variants}
    for _ in range(n_poses):
        pose = random_pose(rng, layout, sim.rig)
        truth = sim.truth(pose)
        pts = grid_in_polygon(covered_tag_region(layout, truth.projector_from_wall, SIZE), 20.0)
        for name, (cfg, dist) in variants.items():
            session = ProjectionSession(
                layout,
                SIZE,
                sim.rig.camera,
                None,
                SessionConfig(detect_every=1, **cfg),
                camera_distortion=dist,
            )
            out = session.markers.template.copy()
            for it in range(3):
                r = session.step(sim.render(pose, out), it / 60)
                out = r.projector_frame.copy()
            if r.diag.state != "fresh":
                refused[name] += 1
            else:
                errs[name].append(wall_errors_mm(r.diag.projector_from_wall, truth.projector_from_wall, pts))
    out = {}
    for name in variants:
        s = summarize(np.concatenate(errs[name])) if errs[name] else summarize(np.zeros(0))
        s["refused_poses"] = refused[name]
        out[name] = s
    return out


def bench_corners(n_poses: int, seed: int) -> dict:
    """Tag corner error (px, against the simulator's truth) of the edge refinement against aruco's
    own corners and aruco + ``cornerSubPix`` (the plain method), on the same detections."""
    layout = default_layout()
    sim = SimRig(layout, seed=seed)
    rng = np.random.default_rng(seed + 2)
    raw = TagDetector(refine="none")
    subpix = TagDetector(refine="subpix")
    errs: dict[str, list] = {
        "edge refinement (MPAR)": [],
        "aruco, no refinement": [],
        "aruco + cornerSubPix": [],
    }
    for _ in range(n_poses):
        pose = random_pose(rng, layout, sim.rig)
        truth = sim.truth(pose)
        gray = cv2.cvtColor(sim.render(pose, None), cv2.COLOR_BGR2GRAY)
        for name, det in (("aruco, no refinement", raw), ("aruco + cornerSubPix", subpix)):
            d = det.detect(gray)
            keep = np.array([int(i) in layout.by_id for i in d.ids], bool)
            true_c = np.array(
                [
                    apply_homography(truth.camera_from_wall, layout.by_id[int(i)].corners_mm())
                    for i in d.ids[keep]
                ]
            )
            errs[name].append(np.linalg.norm(d.corners[keep] - true_c, axis=2).ravel())
            if name == "aruco, no refinement":
                refined = refine_corners(raw.linearize(gray), d.corners[keep])
                errs["edge refinement (MPAR)"].append(np.linalg.norm(refined - true_c, axis=2).ravel())
    return {
        k: {
            "median_px": float(np.median(np.concatenate(v))),
            "p95_px": float(np.percentile(np.concatenate(v), 95)),
            "n": int(sum(len(x) for x in v)),
        }
        for k, v in errs.items()
    }


def bench_occlusion(n_frames: int, seed: int, coverages=(0.15, 0.12, 0.08)) -> dict:
    """Half of the camera's view hidden (its left half, a person or a ladder) on a moving sweep:
    how many frames each ``min_marker_coverage`` admits, and their registration error over the
    whole tagged area the projector covers (the hidden half included)."""
    layout = default_layout()
    sim = SimRig(layout, seed=seed)
    overlay = load_overlay(ROOT / "samples" / "pipes_overlay.json")
    poses = trajectory(n_frames + 10, layout, seed=seed)
    out = {}
    for cov in coverages:
        session = ProjectionSession(
            layout, SIZE, sim.rig.camera, overlay, SessionConfig(min_marker_coverage=cov)
        )
        frame, errs, states = session.markers.template.copy(), [], {}
        for k, pose in enumerate(poses):
            img = sim.render(pose, frame)
            if k >= 10:
                img[:, : img.shape[1] // 2] = 20
            r = session.step(img, k / 30)
            frame = r.projector_frame.copy()
            if k < 10:
                continue
            states[r.diag.state] = states.get(r.diag.state, 0) + 1
            if r.diag.state == "fresh":
                truth = sim.truth(pose).projector_from_wall
                pts = grid_in_polygon(covered_tag_region(layout, truth, SIZE), 20.0)
                errs.append(wall_errors_mm(r.diag.projector_from_wall, truth, pts))
        s = summarize(np.concatenate(errs)) if errs else summarize(np.zeros(0))
        s["states"] = states
        out[cov] = s
    return out


class StreamReader(threading.Thread):
    """A local client reading the MJPEG stream (as the projector's browser would)."""

    def __init__(self, url: str):
        super().__init__(daemon=True)
        self.url, self.bytes, self.stop = url, 0, False

    def run(self):
        try:
            with urllib.request.urlopen(self.url, timeout=5) as r:
                while not self.stop:
                    chunk = r.read(1 << 16)
                    if not chunk:
                        return
                    self.bytes += len(chunk)
        except OSError:
            return


def bench_speed(n_frames: int, seed: int) -> dict:
    layout = default_layout()
    sim = SimRig(layout, seed=seed)
    overlay = load_overlay(ROOT / "samples" / "pipes_overlay.json")
    poses = trajectory(n_frames, layout, seed=seed)
    session = ProjectionSession(layout, SIZE, sim.rig.camera, overlay)
    frames, out = [], session.markers.template.copy()
    t0 = time.perf_counter()
    for p in poses:  # closed loop: each camera frame sees the previous projector frame
        img = sim.render(p, out)
        frames.append(img)
        out = session.step(img, len(frames) / 60).projector_frame.copy()
    print(f"  speed: rendered {n_frames} frames ({time.perf_counter() - t0:.0f} s)", file=sys.stderr)

    ref_src = np.random.default_rng(0).integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
    ref_h = np.array([[1.01, 0.02, 3.0], [0.01, 0.99, -2.0], [1e-5, 2e-5, 1.0]])

    def warp_ref() -> float:
        ts = []
        for _ in range(30):
            t = time.perf_counter()
            cv2.warpPerspective(ref_src, ref_h, SIZE)
            ts.append(time.perf_counter() - t)
        return float(np.median(ts)) * 1e3

    results = {}
    sweep_est: list[tuple[int, np.ndarray]] = []
    for sink_name in ("null", "http"):
        session = ProjectionSession(layout, SIZE, sim.rig.camera, overlay)
        sink, reader = None, None
        if sink_name == "http":
            from mpar_addon.io.http import HttpSink

            sink = HttpSink(port=0, jpeg_quality=80)
            reader = StreamReader(sink.stream_url)
            reader.start()
            time.sleep(0.3)
        ref_before = warp_ref()
        steps, loops, stages, tracked = [], [], {}, 0
        states: dict[str, int] = {}
        t_all = time.perf_counter()
        for k, img in enumerate(frames):
            t = time.perf_counter()
            r = session.step(img, k / 60)
            t1 = time.perf_counter()
            if sink is not None:
                sink.push(r.projector_frame, {"t_capture_s": time.monotonic(), "seq": k})
            t2 = time.perf_counter()
            steps.append((t1 - t) * 1e3)
            loops.append((t2 - t) * 1e3)
            tracked += r.diag.tracked
            states[r.diag.state] = states.get(r.diag.state, 0) + 1
            for key, v in r.diag.stage_ms.items():
                stages.setdefault(key, []).append(v)
            if sink_name == "null" and r.diag.state == "fresh":
                sweep_est.append((k, r.diag.projector_from_wall))
        wall = time.perf_counter() - t_all
        ref_after = warp_ref()
        sent = None
        if sink is not None:
            time.sleep(0.2)
            stats = sink.stats()
            sink.close()
            reader.stop = True
            sent = stats.get("sent", stats.get("frames_sent"))
        ref = float(np.median([ref_before, ref_after]))
        med = float(np.median(steps))
        results[sink_name] = {
            "step_ms_median": med,
            "step_fps_median": 1e3 / med,
            "loop_ms_median": float(np.median(loops)),
            "loop_fps_median": 1e3 / float(np.median(loops)),
            "loop_fps_throughput": len(frames) / wall,
            "stage_ms_median": {k: float(np.median(v)) for k, v in stages.items()},
            "tracked_frames": tracked,
            "frames": len(frames),
            "warp_ref_ms": ref,
            "step_over_warp_ratio": med / ref,
            "stream_frames_sent": sent,
            "stream_bytes_read": reader.bytes if reader else None,
            "states": states,
        }
    # registration error of every fresh frame of the replayed sweep (tracking between full
    # detections included), against the truth of the pose the camera frame was rendered at
    errs = []
    for k, est in sweep_est:
        truth = sim.truth(poses[k]).projector_from_wall
        pts = grid_in_polygon(covered_tag_region(layout, truth, SIZE), 20.0)
        if len(pts):
            errs.append(wall_errors_mm(est, truth, pts))
    results["sweep_accuracy"] = summarize(np.concatenate(errs)) if errs else summarize(np.zeros(0))
    results["sweep_accuracy"]["fresh_frames"] = len(sweep_est)
    return results


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--poses", type=int, default=200)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--skip-accuracy", action="store_true")
    ap.add_argument("--skip-speed", action="store_true")
    ap.add_argument(
        "--occlusion", type=int, default=0, metavar="N", help="also: N frames with half the view hidden"
    )
    args = ap.parse_args()
    cv2.setNumThreads(2)
    print(
        f"command: python bench/bench_loop.py --poses {args.poses} --frames {args.frames} --seed {args.seed}"
        + (f" --occlusion {args.occlusion}" if args.occlusion else "")
    )
    if not args.skip_accuracy:
        acc = bench_accuracy(args.poses, args.seed)
        print(f"\naccuracy over {args.poses} random poses (registration error on the wall, mm):")
        print(
            f"  {'method':32s} {'RMS':>7s} {'p95':>7s} {'max':>7s} {'per-pose RMS median':>20s} {'failed poses':>13s}"
        )
        for k, s in acc.items():
            print(
                f"  {k:32s} {s['rms_mm']:7.3f} {s['p95_mm']:7.3f} {s['max_mm']:7.3f} {s['per_pose_rms_median_mm']:20.3f} {s['failed_poses']:13d}"
            )
        p, m = acc["plain"], acc["mpar settled"]
        print(
            f"  plain / mpar settled: RMS x{p['rms_mm'] / m['rms_mm']:.1f}, max x{p['max_mm'] / m['max_mm']:.1f}"
        )
        corners = bench_corners(max(4, args.poses // 20), args.seed)
        print(f"\ntag corner error against the truth ({max(4, args.poses // 20)} poses, px):")
        for k, c in corners.items():
            print(f"  {k:32s} median {c['median_px']:.3f}  p95 {c['p95_px']:.3f}  ({c['n']} corners)")
        n_lens = max(5, args.poses // 10)
        lens = bench_distortion(n_lens, args.seed)
        print(f"\nlens distortion {LENS} (k1 k2 p1 p2 k3), {n_lens} random poses, settled (mm):")
        for k, s in lens.items():
            print(
                f"  {k:32s} RMS {s['rms_mm']:7.3f}  p95 {s['p95_mm']:7.3f}  max {s['max_mm']:7.3f}  "
                f"poses refused {s['refused_poses']}"
            )
    if args.occlusion:
        occ = bench_occlusion(args.occlusion, args.seed)
        print(f"\nhalf the view hidden on a moving sweep ({args.occlusion} frames), per min_marker_coverage:")
        for cov, o in occ.items():
            print(
                f"  {cov:.2f}: states {o['states']}; fresh frames' error RMS {o['rms_mm']:.3f}, "
                f"p95 {o['p95_mm']:.3f}, max {o['max_mm']:.3f} mm"
            )
    if not args.skip_speed:
        sp = bench_speed(args.frames, args.seed)
        print(f"\nspeed over a {args.frames}-frame hand-held sweep (medians, this machine, 2 threads):")
        acc_sweep = sp.pop("sweep_accuracy")
        for name, s in sp.items():
            stages = ", ".join(f"{k} {v:.2f}" for k, v in sorted(s["stage_ms_median"].items()))
            print(
                f"  sink {name:4s}: step {s['step_ms_median']:.2f} ms = {s['step_fps_median']:.0f} frames/s; "
                f"step+push {s['loop_ms_median']:.2f} ms = {s['loop_fps_median']:.0f} frames/s "
                f"(throughput {s['loop_fps_throughput']:.0f} frames/s); tracked {s['tracked_frames']}/{s['frames']}"
            )
            print(f"             stages (ms): {stages}")
            print(
                f"             reference warpPerspective 1920x1080x3: {s['warp_ref_ms']:.2f} ms; step / warp = {s['step_over_warp_ratio']:.2f}"
            )
            print(f"             states: {s['states']}")
            if s["stream_frames_sent"] is not None:
                print(
                    f"             stream: {s['stream_frames_sent']} frames sent, {s['stream_bytes_read'] / 1e6:.1f} MB read by the client"
                )
        a = acc_sweep
        print(
            f"  registration error over the sweep's {a['fresh_frames']} fresh frames (tracked and detected, "
            f"mm): RMS {a['rms_mm']:.3f}, p95 {a['p95_mm']:.3f}, max {a['max_mm']:.3f}"
        )


if __name__ == "__main__":
    main()
