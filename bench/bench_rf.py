"""Benchmark of the RF-scanner path (issue 5): accuracy, drift, cost, and a picture.

A simulated sweep on the simulated rig: the projector moves throughout (the lead's
``mpar_addon.sim.rig.trajectory``, ground-truth homographies from ``SimRig.truth``); the session's
estimates are simulated from noisy measurements (wall-tag corners -> the pose-constrained
``registration.estimate_camera_from_wall``; projected-marker corners -> ``camera_from_projector``
by DLT); the scanner's back tag is rendered into a 1280 x 720 camera frame at its true pose and
found with aruco; the RF frames come from ``mpar_addon.rf.sim_scanner.SimulatedScanner`` over three hidden pipes
at different depths (and one point target).

Printed:

* per fusion method / rule / pose method: each pipe's mean centreline distance (detected
  centreline sampled every 2 mm -> ground truth), coverage, depth error, missed / false counts;
* registration drift: where the content sensed at the first frame is shown on the wall at the last
  frame versus where it was sensed (mm), for the global map and the paper's two-frame fusion
  (inter-frame homography by DLT between frames), plus an image-based shift of the whole fused
  map against the truth (phase correlation);
* per-frame cost of the scan path by stage (median ms, wall clock and thread CPU), against a
  reference measured in the same run: one ``cv2.warpPerspective`` of the 21 x 21 image into a
  1920 x 1080 frame by equation 5's ``projector_from_image`` of the frame (the paper's per-frame
  warp);
* the picture ``<out>/rf_fused_map.png``: fused maps (global map | two-frame) with detections
  (solid, coloured by agreement with the as-designed model) and ground truth (white, dashed).

Reproduce: ``.venv/bin/python bench/bench_rf.py`` (``--frames 300 --seed 0 --out out/bench_rf``).
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpar_addon.fileio import atomic_write_image  # noqa: E402
from mpar_addon.geometry import apply_homography, normalize_homography  # noqa: E402
from mpar_addon.overlay import draw_overlay  # noqa: E402
from mpar_addon.rf.design import DesignedElement, compare_with_design  # noqa: E402
from mpar_addon.rf.detections import polyline_distance, sample_segment  # noqa: E402
from mpar_addon.rf.fusion import MapGeometry, TwoFrameFusion, WallMap  # noqa: E402
from mpar_addon.rf.live import make_simulated  # noqa: E402
from mpar_addon.rf.pipeline import ScanPipeline  # noqa: E402
from mpar_addon.rf.sensor import ScannerTagDetector, sensor_from_image  # noqa: E402
from mpar_addon.rf.sim_scanner import SimulatedScanner  # noqa: E402
from mpar_addon.rf.sim_sweep import DEFAULT_SWEEP_RECT, SweepSimulator, default_design  # noqa: E402

SWEEP_RECT = DEFAULT_SWEEP_RECT
MAP_RECT = (1250.0, 550.0, 2350.0, 1450.0)


def designed_model() -> list[DesignedElement]:
    """The as-designed model of the wall (:func:`mpar_addon.rf.sim_sweep.default_design`): the heating pipe was
    built 45 mm right of its design, the conduit not at all."""
    return default_design()


def pipe_cells(pipes, per: dict) -> list[str]:
    """One printed cell per pipe: distance | coverage | depth error | confidence, or MISSED."""
    cells = []
    for j, pipe in enumerate(pipes):
        name = pipe.name.split()[0]
        if j in per:
            r = per[j]
            cells.append(
                f"{name} {r['dist']:5.2f} | {r['cover']:.0%} | {r['depth_err']:+5.1f} | {r['conf']:.2f}"
            )
        else:
            cells.append(f"{name}   MISSED")
    return cells


def match_pipes(dets, pipes, max_dist_mm=30.0, max_angle_deg=10.0):
    """One-to-one match of line detections to the true pipes (``compare_with_design`` against the
    truth); per matched pipe: mean centreline distance, angle, depth error, coverage, confidence."""
    truth = [DesignedElement(p.name, p.points_mm) for p in pipes]
    out, missed, false = {}, [], []
    lines = [d for d in dets if d.kind == "line"]
    for c in compare_with_design(
        lines,
        truth,
        None,
        tol_mm=max_dist_mm,
        tol_deg=max_angle_deg,
        match_mm=max_dist_mm,
        match_deg=max_angle_deg,
    ):
        if c.detection is None:
            missed.append(c.element.name)
        elif c.element is None:
            false.append(c.detection.id)
        else:
            d, j = c.detection, truth.index(c.element)
            gt_in = _clip_to_rect(pipes[j].centreline_2d(), SWEEP_RECT)
            cover = float((polyline_distance(sample_segment(gt_in, 2.0), d.points_mm) < 15.0).mean())
            dist = float(polyline_distance(sample_segment(d.points_mm, 2.0), pipes[j].centreline_2d()).mean())
            out[j] = dict(
                dist=dist,
                angle=c.angle_deg,
                depth_err=d.center_depth_mm - pipes[j].mean_depth_mm(),
                cover=cover,
                conf=d.confidence,
                id=d.id,
            )
    return out, missed, false


def _clip_to_rect(poly: np.ndarray, rect) -> np.ndarray:
    s = sample_segment(poly, 1.0)
    x0, y0, x1, y1 = rect
    m = (s[:, 0] >= x0) & (s[:, 0] <= x1) & (s[:, 1] >= y0) & (s[:, 1] <= y1)
    return s[m] if m.sum() >= 2 else s


def _centroid(value: np.ndarray, weight: np.ndarray) -> np.ndarray:
    """Sub-pixel centre ``(x, y)`` of a spot: value-weighted centroid above half its peak."""
    v = np.where(weight > 1e-6, value, 0.0)
    m = v >= 0.5 * v.max()
    ys, xs = np.nonzero(m)
    w = v[ys, xs]
    return np.array([(xs * w).sum() / w.sum(), (ys * w).sum() / w.sum()])


def truth_map(sim: SimulatedScanner, geometry: MapGeometry) -> np.ndarray:
    h, w = geometry.shape
    jj, ii = np.mgrid[0:h, 0:w]
    pts = apply_homography(geometry.wall_from_map, np.stack([ii.ravel(), jj.ravel()], axis=1).astype(float))
    resp, _ = sim.response(pts)
    return resp.reshape(h, w).astype(np.float32)


def image_shift_mm(fused: np.ndarray, weight: np.ndarray, truth: np.ndarray, mm_per_px: float) -> float:
    """Global shift (mm) between a fused map and the true response, by phase correlation."""
    seen = weight > 0.3
    ys, xs = np.nonzero(seen)
    if ys.size == 0:
        return float("nan")
    y0, y1, x0, x1 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    a = np.where(seen, fused, 0)[y0:y1, x0:x1].astype(np.float64)
    b = np.where(seen, truth, 0)[y0:y1, x0:x1].astype(np.float64)
    a -= cv2.GaussianBlur(a, (0, 0), 20)
    b -= cv2.GaussianBlur(b, (0, 0), 20)
    win = cv2.createHanningWindow((a.shape[1], a.shape[0]), cv2.CV_64F)
    (dx, dy), _ = cv2.phaseCorrelate(b, a, win)
    return float(math.hypot(dx, dy) * mm_per_px)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", default="out/bench_rf")
    ap.add_argument("--skip-live", action="store_true", help="leave out the live path on the session")
    ap.add_argument("--live-only", action="store_true", help="only the live path on the session")
    args = ap.parse_args(argv)
    if args.live_only:
        out_dir = Path(args.out)
        out_dir.mkdir(parents=True, exist_ok=True)
        live = bench_live(args.frames, args.seed, out_dir)
        print(
            f"reproduce: .venv/bin/python bench/bench_rf.py --live-only --frames {args.frames} --seed {args.seed} --out {args.out}"
        )
        print("targets: " + "; ".join(f"{k}: {'met' if v else 'NOT MET'}" for k, v in live.items()))
        return 0
    n = args.frames
    out_dir = Path(args.out)
    out_dir.mkdir(parents=True, exist_ok=True)

    load0 = os.getloadavg()
    sim = SweepSimulator(n_frames=n, seed=args.seed, sweep_rect=SWEEP_RECT)
    layout, rig, spec, pipes, targets = sim.layout, sim.rig, sim.spec, sim.pipes, sim.targets
    designed = designed_model()

    def make(**kw):
        return ScanPipeline(rig.camera, spec, layout, map_rect_mm=MAP_RECT, designed=designed, **kw)

    default = make()  # fusion="map", rule="mean", pose_method="on_wall", detect every frame
    variants = {
        "map / mean / on_wall (default)": default,
        "two_frame / mean (paper)": make(fusion="two_frame", detect_every=10**9),
        "map / max": make(rule="max", detect_every=10**9),
        "map / latest": make(rule="latest", detect_every=10**9),
        "map / mean / free pose (paper)": make(pose_method="free", detect_every=10**9),
    }
    tag_det = ScannerTagDetector(spec.tag_id)
    tag_det_full = ScannerTagDetector(spec.tag_id)
    s_from_i = sensor_from_image(spec)
    h_img, w_img = spec.shape
    probes_img = np.array(
        [[0, 0], [w_img - 1, 0], [w_img - 1, h_img - 1], [0, h_img - 1], [(w_img - 1) / 2, (h_img - 1) / 2]],
        float,
    )
    ref_img = np.random.default_rng(1).random((h_img, w_img)).astype(np.float32)

    content_map: dict[int, np.ndarray] = {}  # frame -> est wall_from_image (map)
    content_tf: dict[int, np.ndarray] = {}  # frame -> projector_now_from_image (two-frame), updated
    true_wall_from_image: dict[int, np.ndarray] = {}
    timing = {
        k: []
        for k in (
            "tag_detect_roi",
            "tag_detect_full",
            "tag",
            "chain",
            "fusion",
            "detect",
            "total",
            "total_cpu",
            "reference",
        )
    }
    corner_err = []
    last = None
    # probes: a spot fused at the first frame only, carried along exactly as the real content
    yy, xx = np.mgrid[0:h_img, 0:w_img]
    probe_img = np.exp(-0.5 * ((xx - (w_img - 1) / 2) ** 2 + (yy - (h_img - 1) / 2) ** 2) / 1.5**2).astype(
        np.float32
    )
    probe_map = WallMap(default.map.geometry, "mean")
    probe_tf = TwoFrameFusion(default.projector_size, "mean")
    probe_j0 = None
    n_adv = 0
    inputs = []  # what the default pipeline got, for the timing pass
    for f in sim.frames(render=True):
        k = f.index
        t0 = time.perf_counter()
        corners = tag_det.detect(f.camera_gray)
        timing["tag_detect_roi"].append((time.perf_counter() - t0) * 1e3)
        if k % 10 == 0:
            tag_det_full.reset()
            t0 = time.perf_counter()
            tag_det_full.detect(f.camera_gray)
            timing["tag_detect_full"].append((time.perf_counter() - t0) * 1e3)
        if corners is not None:
            corner_err.append(np.linalg.norm(corners - f.scanner_corners_true, axis=1).mean())
        # the paper's per-frame warp: equation 5's projector_from_image of this frame's estimates
        # (projector_from_camera @ camera_from_sensor @ sensor_from_image), into 1920 x 1080
        eq5 = f.projector_from_camera @ f.camera_from_wall @ f.wall_from_sensor @ s_from_i
        t0 = time.perf_counter()
        cv2.warpPerspective(ref_img, eq5 / eq5[2, 2], (1920, 1080))
        timing["reference"].append((time.perf_counter() - t0) * 1e3)
        inputs.append(
            (corners, f.sensor, f.timestamp_s, f.camera_from_wall, f.projector_from_camera, f.wall_points_px)
        )
        for name, p in variants.items():
            c0, t0 = time.process_time(), time.perf_counter()
            res = p.process(
                corners,
                f.sensor,
                f.timestamp_s,
                f.camera_from_wall,
                f.projector_from_camera,
                f.wall_points_px,
            )
            if p is default:
                if res.fused:  # the cost of a fused frame (skips are cheaper)
                    timing["total"].append((time.perf_counter() - t0) * 1e3)
                    timing["total_cpu"].append((time.process_time() - c0) * 1e3)
                    for st in ("tag", "chain", "fusion", "detect"):
                        timing[st].append(res.stage_ms.get(st, 0.0))
                if res.fused:
                    content_map[k] = res.geometry.wall_from_image
                    true_wall_from_image[k] = f.wall_from_sensor @ s_from_i
                    if not probe_map.n_frames:
                        probe_map.add(probe_img, res.geometry.wall_from_image, np.ones_like(probe_img))
                        probe_j0 = k
            if name.startswith("two_frame"):
                if p.two_frame.n_advances > n_adv:
                    n_adv = p.two_frame.n_advances
                    adv = p.two_frame.last_advance
                    for j in content_tf:
                        content_tf[j] = adv @ content_tf[j]
                    if probe_tf.n_frames:
                        probe_tf.advance(adv)
                if res.fused:
                    content_tf[k] = res.geometry.projector_from_image
                    if not probe_tf.n_frames:
                        probe_tf.add(probe_img, res.geometry.projector_from_image, np.ones_like(probe_img))
        last = f

    # ---- drift: the content sensed at the first fused frame, shown at the last frame ----
    wall_from_projector_true = np.linalg.inv(last.truth.projector_from_wall)
    est_projector_from_wall = normalize_homography(last.projector_from_camera @ last.camera_from_wall)

    def shown_error(j: int, method: str) -> float:
        truth_pts = apply_homography(true_wall_from_image[j], probes_img)
        if method == "map":
            shown = apply_homography(
                wall_from_projector_true @ est_projector_from_wall @ content_map[j], probes_img
            )
        else:
            shown = apply_homography(wall_from_projector_true @ content_tf[j], probes_img)
        return float(np.linalg.norm(shown - truth_pts, axis=1).mean())

    fused_frames = sorted(set(content_map) & set(content_tf))
    j0, jl = fused_frames[0], fused_frames[-1]
    drift = {}
    for method in ("map", "two_frame"):
        all_err = [shown_error(j, method) for j in fused_frames]
        drift[method] = dict(
            first=shown_error(j0, method),
            last=shown_error(jl, method),
            mean=float(np.mean(all_err)),
            max=float(np.max(all_err)),
        )
    placement = [
        float(
            np.linalg.norm(
                apply_homography(content_map[j], probes_img)
                - apply_homography(true_wall_from_image[j], probes_img),
                axis=1,
            ).mean()
        )
        for j in fused_frames
    ]
    # probe drift: where the first frame's spot is shown on the wall now, against where it was sensed
    spot_true = apply_homography(true_wall_from_image[probe_j0], probes_img[4:5])[0]
    spot_map = _centroid(probe_map.value(), probe_map.weight())
    spot_map_wall = apply_homography(
        wall_from_projector_true @ est_projector_from_wall @ probe_map.geometry.wall_from_map, spot_map[None]
    )[0]
    spot_tf = _centroid(probe_tf.value(), probe_tf._grid.weight())
    spot_tf_wall = apply_homography(wall_from_projector_true @ probe_tf.projector_from_canvas, spot_tf[None])[
        0
    ]
    probe_drift = {
        "map": float(np.linalg.norm(spot_map_wall - spot_true)),
        "two_frame": float(np.linalg.norm(spot_tf_wall - spot_true)),
    }
    tmap = truth_map(sim.scanner, default.map.geometry)
    shifts = {}
    for name in ("map / mean / on_wall (default)", "two_frame / mean (paper)"):
        p = variants[name]
        if p.two_frame is not None:
            m = p.two_frame.to_wall_map(default.map.geometry, wall_from_projector_true)  # what the wall shows
        else:
            m = p.fused_map()
        shifts[name] = image_shift_mm(m.value(), m.weight(), tmap, m.geometry.mm_per_px)

    # ---- report ----
    print(
        f"RF scan benchmark: {n} frames, seed {args.seed}; projector moving (sim.trajectory), "
        f"sweep {SWEEP_RECT[2] - SWEEP_RECT[0]:.0f} x {SWEEP_RECT[3] - SWEEP_RECT[1]:.0f} mm, "
        f"3 pipes at depths {', '.join(f'{p.mean_depth_mm():.0f}' for p in pipes)} mm"
    )
    print(
        f"frames fused (default): {default.n_fused}/{n}; skipped: {dict(default.skipped)}; "
        f"scanner tag corners (aruco subpix) off by {np.mean(corner_err):.3f} px on average"
    )
    print()
    print("detection (mean centreline distance mm | coverage | depth error mm | confidence), missed, false:")
    results = {}
    for name, p in variants.items():
        dets = p.detections()
        per, missed, false = match_pipes(dets, pipes)
        results[name] = (per, missed, false)
        cells = pipe_cells(pipes, per)
        pts = [d for d in dets if d.kind == "point"]
        print(
            f"  {name:32s} "
            + "; ".join(cells)
            + f"; missed {len(missed)}, false {len(false)}; points {len(pts)}"
        )
    d0 = [d for d in default.detections() if d.kind == "point"]
    if d0:
        tgt = targets[0]
        best = min(d0, key=lambda d: np.linalg.norm(d.points_mm[0] - tgt.center_mm[:2]))
        print(
            f"  point target ({tgt.name}, depth {-tgt.center_mm[2]:.0f} mm): found {best.id} at "
            f"{np.linalg.norm(best.points_mm[0] - tgt.center_mm[:2]):.1f} mm, depth {best.depth_mm:.1f} mm; "
            f"{len(d0) - 1} other point(s)"
        )
    print("comparison with the as-designed model (default):")
    for c in default.comparisons():
        det = c.detection.id if c.detection else "-"
        el = c.element.name if c.element else "-"
        off = f" offset {c.offset_mm:.1f} mm" if math.isfinite(c.offset_mm) else ""
        print(f"  {c.status:11s} detection {det:4s} design {el}{off}")
    print()
    print(
        f"registration drift after {n} frames: the content sensed at frame {j0}, shown on the wall at frame {n - 1} (mm):"
    )
    print(
        "                                 probe (pixels carried)   chain only   [chain: last frame's content, mean, max over all frames]"
    )
    for key, label in (("map", "global wall map (default)"), ("two_frame", "two-frame fusion (paper, DLT)")):
        dd = drift[key]
        print(
            f"  {label:31s} {probe_drift[key]:10.2f} {dd['first']:19.2f}      [{dd['last']:.2f}, {dd['mean']:.2f}, {dd['max']:.2f}]"
        )
    print(
        f"  map placement error alone (est. wall_from_image vs truth): mean {np.mean(placement):.2f}, max {np.max(placement):.2f}"
    )
    print("  shift of the whole fused image shown on the wall vs the true response (phase correlation, mm):")
    for name, sft in shifts.items():
        print(f"    {name:32s} {sft:5.2f}")
    print()
    ref = float(np.median(timing["reference"]))
    load = os.getloadavg()
    print(
        f"per-frame cost, default scan path (median ms over the {len(timing['total'])} fused frames; reference = one warpPerspective 21x21 -> 1920x1080 = {ref:.2f} ms; "
        f"load average {load0[0]:.1f} at start, {load[0]:.1f} at end, {os.cpu_count()} cores):"
    )
    labels = {
        "tag": "tag",
        "chain": "chain (pose, eq. 5)",
        "fusion": "fusion",
        "detect": "detection",
        "total": "total, wall clock",
        "total_cpu": "total, process CPU",
    }
    for key, label in labels.items():
        v = float(np.median(timing[key]))
        print(
            f"  {label:20s} {v:7.3f} ms   ({v / ref:.3f} x reference)   mean {np.mean(timing[key]):.3f}   p90 {np.percentile(timing[key], 90):.3f}"
        )
    # the same inputs through a fresh default pipeline alone (no other pipelines, no rendering in
    # between to evict its data from the caches), twice: the figure for the target
    alone = {"total": [], "cpu": [], "detect": []}
    for _ in range(2):
        q = make()
        for args_ in inputs:
            c0, t0 = time.process_time(), time.perf_counter()
            res = q.process(*args_)
            if res.fused:
                alone["total"].append((time.perf_counter() - t0) * 1e3)
                alone["cpu"].append((time.process_time() - c0) * 1e3)
                alone["detect"].append(res.stage_ms["detect"])
    print(
        f"  default pipeline alone on the same inputs (2 passes, load {os.getloadavg()[0]:.1f}): total {np.median(alone['total']):.3f} ms median "
        f"(mean {np.mean(alone['total']):.3f}, process CPU {np.median(alone['cpu']):.3f}), detection {np.median(alone['detect']):.3f} ms, "
        f"{np.median(alone['total']) / ref:.3f} x reference"
    )
    print(
        f"  (tag corners given by the caller; finding them in the frame: ROI-tracked {np.median(timing['tag_detect_roi']):.2f} ms, "
        f"full 1280x720 frame {np.median(timing['tag_detect_full']):.2f} ms)"
    )

    # ---- picture ----
    png = out_dir / "rf_fused_map.png"
    draw_picture(
        png, default, variants["two_frame / mean (paper)"], wall_from_projector_true, pipes, targets, designed
    )
    # what the projector shows at the last frame: the scan overlay drawn through projector_from_wall
    canvas = np.zeros((1080, 1920, 3), np.uint8)
    draw_overlay(default.overlay(), est_projector_from_wall, canvas)
    atomic_write_image(out_dir / "rf_projector_frame.png", canvas)
    default.save(out_dir / "rf_scan.rfmap.npz")
    default.write_log(out_dir / "rf_scan.json", "rf_fused_map.png")
    live_checks = {} if args.skip_live else bench_live(n, args.seed, out_dir)
    print()
    print(f"picture: {png} (and the projector's last frame: {out_dir / 'rf_projector_frame.png'})")
    print(f"reproduce: .venv/bin/python bench/bench_rf.py --frames {n} --seed {args.seed} --out {args.out}")
    per, missed, false = results["map / mean / on_wall (default)"]
    checks = {
        "each pipe within 10 mm": all(r["dist"] <= 10.0 for r in per.values()),
        "no missed pipe": not missed,
        "no false pipe": not false,
        "drift <= 2 mm after 300 frames": n >= 300 and max(drift["map"]["first"], probe_drift["map"]) <= 2.0,
        "scan path <= 5 ms median": float(np.median(alone["total"])) <= 5.0,
        **live_checks,
    }
    print("targets: " + "; ".join(f"{k}: {'met' if v else 'NOT MET'}" for k, v in checks.items()))
    return 0


def bench_live(n: int, seed: int, out_dir: Path) -> dict[str, bool]:
    """The live path: the real ProjectionSession on the simulated rig registers every camera frame
    (the scanner rendered in it at its pose, the wall and the scanner lit by the previous
    projector frame), the pipeline takes the session's registration and frame, the overlay and
    the scanner's dark region go back into the session.  Prints accuracy and the scan path's
    cost on top of the session step against a reference measured in the same loop."""
    designed = designed_model()
    live, src = make_simulated(n, seed, designed=designed, map_rect_mm=MAP_RECT)
    p = live.pipeline
    ref_img = np.random.default_rng(1).random(p.spec.shape).astype(np.float32)
    rows = []
    reference, session_ms, draw_ms = [], [], []
    best = {"d": np.inf, "frame": None, "k": -1}
    centre = np.array([(SWEEP_RECT[0] + SWEEP_RECT[2]) / 2, (SWEEP_RECT[1] + SWEEP_RECT[3]) / 2])
    t_run = time.perf_counter()
    load0 = os.getloadavg()
    s_from_i = sensor_from_image(p.spec)
    eq5 = None
    for image, t in src:
        k = src.index
        if eq5 is not None:  # equation 5 of the last frame (this frame's is known after its step)
            t0 = time.perf_counter()
            cv2.warpPerspective(ref_img, eq5, (1920, 1080))
            reference.append((time.perf_counter() - t0) * 1e3)
        t0 = time.perf_counter()
        st = live.step(image, t, src.sensor_frame(t))
        step_ms = (time.perf_counter() - t0) * 1e3
        src.observe_output(st.projector_frame.copy())
        session_ms.append(step_ms - st.stage_ms["total"])
        draw_ms.append(st.diag.stage_ms.get("draw", float("nan")))
        if st.scan.geometry is not None and st.scan.geometry.projector_from_image is not None:
            eq5 = st.scan.geometry.projector_from_image
        elif (wfs := src.wall_from_sensor_true()) is not None:
            truth = src.truth()
            h = truth.projector_from_wall @ wfs @ s_from_i
            eq5 = h / h[2, 2]
        if st.scan.fused:
            rows.append(st.stage_ms)
            if k > n // 2:  # the picture: a frame whose picture is centred near the scanned area
                truth = src.truth()
                w, h = src.rig.projector.size
                mid = apply_homography(np.linalg.inv(truth.projector_from_wall), np.array([[w / 2, h / 2]]))[
                    0
                ]
                d = float(np.linalg.norm(mid - centre))
                if d < best["d"]:
                    best = {"d": d, "frame": st.projector_frame.copy(), "k": k}
    wall_s = time.perf_counter() - t_run
    load1 = os.getloadavg()
    per, missed, false = match_pipes(p.detections(), src.pipes)
    print()
    print(
        f"live path on the session ({n} frames, seed {seed}; real ProjectionSession on the simulated rig, "
        f"closed loop; {wall_s:.0f} s with rendering):"
    )
    print(
        f"  frames fused {p.n_fused}/{n}; skipped {dict(p.skipped)}; scanner tag: "
        + ", ".join(f"{k} {v}" for k, v in sorted(live.tracker.counts.items()))
    )
    cells = pipe_cells(src.pipes, per)
    print("  detection (mean centreline distance mm | coverage | depth error mm | confidence): " + "; ".join(cells)
          + f"; missed {len(missed)}, false {len(false)}")  # fmt: skip
    for c in p.comparisons():
        det = c.detection.id if c.detection else "-"
        el = c.element.name if c.element else "-"
        off = f" offset {c.offset_mm:.1f} mm" if math.isfinite(c.offset_mm) else ""
        print(f"    {c.status:11s} detection {det:4s} design {el}{off}")
    ref = float(np.median(reference))
    print(
        f"  scan path per fused frame on top of the session step (median ms over {len(rows)} frames; reference "
        f"warpPerspective 21x21 -> 1920x1080 = {ref:.2f} ms in the same loop; load average {load0[0]:.1f} at start, "
        f"{load1[0]:.1f} at end):"
    )
    for key in ("tag", "chain", "fusion", "detect", "overlay"):
        v = np.array([r[key] for r in rows])
        print(
            f"    {key:28s} {np.median(v):7.3f}   ({np.median(v) / ref:.3f} x ref)   mean {v.mean():.3f}   p90 {np.percentile(v, 90):.3f}"
        )
    four = np.array([r["tag"] + r["chain"] + r["fusion"] + r["detect"] for r in rows])
    total = np.array([r["total"] for r in rows])
    for label, v in (("tag + chain + fusion + detect", four), ("total (with the overlay)", total)):
        print(
            f"    {label:28s} {np.median(v):7.3f}   ({np.median(v) / ref:.3f} x ref)   mean {v.mean():.3f}   p90 {np.percentile(v, 90):.3f}"
        )
    print(
        f"    (session step itself: {np.median(session_ms):.2f} ms median, of which drawing {np.nanmedian(draw_ms):.2f} ms "
        f"= {np.median(session_ms) / ref:.2f} x ref; detection runs every {p.detect_every} fused frames)"
    )
    if best["frame"] is not None:
        atomic_write_image(out_dir / "rf_live_projector_frame.png", best["frame"])
        print(f"  projector frame {best['k']} of the live run: {out_dir / 'rf_live_projector_frame.png'}")
    draw_picture(out_dir / "rf_live_fused_map.png", None, None, None, src.pipes, src.targets, designed,
                 panels=[("live path on the session", p, p.fused_map())])  # fmt: skip
    print(f"  live fused map: {out_dir / 'rf_live_fused_map.png'}")
    return {
        "live: each pipe within 10 mm": bool(per) and all(r["dist"] <= 10.0 for r in per.values()),
        "live: no missed pipe": not missed,
        "live: no false pipe": not false,
        "live scan path (tag+chain+fusion+detect) <= 5 ms median": float(np.median(four)) <= 5.0,
        "live scan path with overlay <= 5 ms median": float(np.median(total)) <= 5.0,
    }


def draw_picture(
    path,
    default: ScanPipeline | None,
    two_frame: ScanPipeline | None,
    wall_from_projector_true,
    pipes,
    targets,
    designed,
    panels: list | None = None,
) -> None:
    """Side by side: global map | two-frame fusion (or the given ``panels`` of ``(title,
    pipeline, map)``), each with detections and ground truth."""
    if panels is None:
        panels = [
            ("global wall map (default)", default, default.fused_map()),
            (
                "two-frame fusion (paper)",
                two_frame,
                two_frame.two_frame.to_wall_map(default.map.geometry, wall_from_projector_true),
            ),
        ]
    images = []
    for title, p, m in panels:
        scale = 2  # px per map px
        img = cv2.resize(m.to_bgr(), None, fx=scale, fy=scale, interpolation=cv2.INTER_NEAREST)
        px_from_wall = np.diag([scale, scale, 1.0]) @ m.geometry.map_from_wall
        px_from_wall = (
            np.array([[1, 0, scale / 2 - 0.5], [0, 1, scale / 2 - 0.5], [0, 0, 1.0]]) @ px_from_wall
        )

        def P(pts, m=px_from_wall):
            return (
                np.round(apply_homography(m, np.asarray(pts, float)) * 16).astype(np.int32).reshape(-1, 1, 2)
            )

        comps = {c.detection.id: c for c in p.comparisons() if c.detection is not None}
        colors = {"agrees": (80, 255, 80), "offset": (0, 160, 255), "unexpected": (60, 60, 255)}
        for el in designed:
            for a, b in zip(*[sample_segment(el.points_2d, 12.0)[i::2] for i in (0, 1)], strict=False):
                cv2.line(img, tuple(P([a])[0, 0]), tuple(P([b])[0, 0]), (255, 210, 40), 1, cv2.LINE_AA, 4)
        taken: list[tuple[int, int, int, int]] = []  # label boxes, so that labels do not overprint
        for d in p.detections():
            col = colors.get(comps[d.id].status, (255, 255, 255)) if d.id in comps else (255, 255, 255)
            if d.kind == "line":
                cv2.polylines(img, [P(d.points_mm)], False, col, 5, cv2.LINE_AA, 4)
            else:
                cv2.circle(img, tuple(P(d.points_mm)[0, 0]), 16 * 16, col, 3, cv2.LINE_AA, 4)
            c = apply_homography(px_from_wall, d.center_mm[None])[0]
            depth = f"{d.depth_mm:.0f}mm" if math.isfinite(d.depth_mm) else "?"
            text = f"{d.id} {depth} {d.confidence:.0%}"
            (tw, th), _ = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 2)
            x, y = int(c[0]) + 12, int(c[1]) - 12
            box = (x, y - th, x + tw, y + 4)
            if not any(box[0] < o[2] and o[0] < box[2] and box[1] < o[3] and o[1] < box[3] for o in taken):
                taken.append(box)
                cv2.putText(img, text, (x, y), cv2.FONT_HERSHEY_SIMPLEX, 0.6, col, 2, cv2.LINE_AA)
        for pipe in pipes:
            pts = sample_segment(pipe.centreline_2d(), 8.0)
            for a, b in zip(pts[0::2], pts[1::2], strict=False):
                cv2.line(img, tuple(P([a])[0, 0]), tuple(P([b])[0, 0]), (255, 255, 255), 1, cv2.LINE_AA, 4)
        for tgt in targets:
            cv2.circle(
                img, tuple(P(tgt.center_mm[None, :2])[0, 0]), 10 * 16, (255, 255, 255), 1, cv2.LINE_AA, 4
            )
        cv2.putText(img, title, (14, 34), cv2.FONT_HERSHEY_SIMPLEX, 0.9, (255, 255, 255), 2, cv2.LINE_AA)
        images.append(img)
    panels = images
    width = sum(pp.shape[1] for pp in panels) + 10 * (len(panels) - 1)
    items = [((255, 255, 255), "truth (dashed)"), ((255, 210, 40), "as designed (dashed)"), ((80, 255, 80), "detected, agrees"),
             ((0, 160, 255), "detected, offset from design"), ((60, 60, 255), "detected, not in design")]  # fmt: skip
    rows, x, y = [], 14, 0
    for col, txt in items:  # lay out by measured text width, wrapping
        tw = cv2.getTextSize(txt, cv2.FONT_HERSHEY_SIMPLEX, 0.6, 1)[0][0] + 38 + 24
        if x + tw > width:
            x, y = 14, y + 1
        rows.append((col, txt, x, y))
        x += tw
    legend = np.zeros((40 * (y + 1) + 20, width, 3), np.uint8)
    for col, txt, x, r in rows:
        cy = 30 + 40 * r
        cv2.line(legend, (x, cy - 6), (x + 30, cy - 6), col, 3, cv2.LINE_AA)
        cv2.putText(legend, txt, (x + 38, cy), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (230, 230, 230), 1, cv2.LINE_AA)
    sep = np.full((panels[0].shape[0], 10, 3), 60, np.uint8)
    top = panels[0]
    for pp in panels[1:]:
        top = np.hstack([top, sep, pp])
    atomic_write_image(path, np.vstack([top, legend]))


if __name__ == "__main__":
    raise SystemExit(main())
