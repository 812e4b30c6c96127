"""Benchmark of RF detection over a family of scanners the detector was not built on.

Each model is a Walabot-like scanner and wall drawn at random (``mpar_addon.rf.sim_cube``): its
beam x0.5..2 of the spec's, a depth fall-off, range resolution, gain jitter, a smooth wall
background and a texture, a layer echo, speckle, noise, 8-bit rounding; the raw 21 x 21 x 21
image reduced as the Walabot adapter does (``reduce_raw_cube``: max over depth, its depth, five
depth bands).  The pipeline knows only the spec (beam 5 + 0.12 depth mm).  The scanner is placed
by a tracker with an error of 0.5 mm / 0.3 deg (``ScanPipeline.process_pose``), sweeping a
500 x 400 mm rectangle (passes 75 mm apart, 6 mm per frame).  Per model two sweeps:

* random pipes: 3..5 per wall, centre depth 20..100 mm, diameter 12..40 mm, any direction;
* the three-pipe sweep: pipes at 30, 60 and 90 mm depth (16, 25 and 32 mm diameter).

Plus the "unseen" scanner (``UNSEEN_MODEL``: beam 9 + 0.24 depth mm, layer echo at 45 mm) on the
three-pipe sweep and on random pipes.  A pipe is found when a line detection lies along it
(angle <= 10 deg) at a mean centreline distance <= 10 mm; a line or point detection that is not
within 30 mm / 15 deg of any pipe is false; per m^2 of the swept (observed) area.

Two sets of models: ``tuned`` (seeds 1000+, the ones looked at while tuning) and ``heldout``
(seeds 5000+, run only for the report).  Reproduce::

    .venv/bin/python bench/bench_rf_family.py --set tuned --models 24
    .venv/bin/python bench/bench_rf_family.py --set heldout --models 24
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpar_addon.fileio import atomic_write_image  # noqa: E402
from mpar_addon.geometry import apply_homography  # noqa: E402
from mpar_addon.rf.detections import polyline_distance, sample_segment  # noqa: E402
from mpar_addon.rf.pipeline import ScanPipeline  # noqa: E402
from mpar_addon.rf.sensor import ScannerSpec, reduce_raw_cube  # noqa: E402
from mpar_addon.rf.sim_cube import UNSEEN_MODEL, CubeModel, CubeScanner, draw_model  # noqa: E402
from mpar_addon.rf.sim_scanner import HiddenPipe, raster_sweep  # noqa: E402
from mpar_addon.rig import Intrinsics  # noqa: E402

RECT = (-250.0, -200.0, 250.0, 200.0)
MAP_RECT = (-420.0, -370.0, 420.0, 370.0)
BINS = ((20, 40), (40, 60), (60, 80), (80, 100.01))
SEED_BASE = {"tuned": 1000, "heldout": 5000}


def random_pipes(rng: np.random.Generator, n: int) -> list[HiddenPipe]:
    """``n`` straight pipes across RECT: centre depth 20..100 mm (near surface >= 3 mm), diameter
    12..40 mm, any direction, parallel ones at least 90 mm apart."""
    pipes: list[HiddenPipe] = []
    x0, y0, x1, y1 = RECT
    tries = 0
    while len(pipes) < n and tries < 500:
        tries += 1
        r = rng.uniform(6.0, 20.0)
        depth = rng.uniform(max(20.0, r + 3.0), 100.0)
        ang = rng.uniform(0, math.pi)
        c = np.array([rng.uniform(x0 + 80, x1 - 80), rng.uniform(y0 + 80, y1 - 80)])
        u = np.array([math.cos(ang), math.sin(ang)])
        ok = True
        for q in pipes:
            qa, qb = q.points_mm[0, :2], q.points_mm[1, :2]
            qu = (qb - qa) / np.linalg.norm(qb - qa)
            dang = math.degrees(math.acos(min(1.0, abs(float(u @ qu)))))
            if dang < 25 and abs(float((c - qa) @ np.array([-qu[1], qu[0]]))) < 90:
                ok = False
        if ok:
            a, b = c - 900 * u, c + 900 * u
            pipes.append(HiddenPipe(np.array([[*a, -depth], [*b, -depth]]), r, f"p{len(pipes)} d{depth:.0f}"))
    return pipes


def three_pipes() -> list[HiddenPipe]:
    """The three-pipe sweep: 30, 60 (a conduit) and 90 mm deep."""
    return [
        HiddenPipe(np.array([[-900.0, 110.0, -30.0], [900.0, 90.0, -30.0]]), 8.0, "water d30"),
        HiddenPipe(np.array([[-60.0, -900.0, -60.0], [-40.0, 900.0, -60.0]]), 12.5, "conduit d60"),
        HiddenPipe(np.array([[-400.0, -900.0, -90.0], [500.0, 900.0, -90.0]]), 16.0, "drain d90"),
    ]


def _clip(poly: np.ndarray, rect, margin: float) -> np.ndarray:
    s = sample_segment(poly, 2.0)
    x0, y0, x1, y1 = rect
    m = (
        (s[:, 0] >= x0 + margin)
        & (s[:, 0] <= x1 - margin)
        & (s[:, 1] >= y0 + margin)
        & (s[:, 1] <= y1 - margin)
    )
    return s[m]


def evaluate(dets, pipes) -> dict:
    """Per pipe: found (mean centreline distance <= 10 mm, angle <= 10 deg), its distance and
    errors of centre depth and radius; false detections (lines and points far from every pipe)."""
    lines = [d for d in dets if d.kind == "line"]
    per = []
    used = set()
    for p in pipes:
        gt = p.centreline_2d()
        gu = (gt[1] - gt[0]) / np.linalg.norm(gt[1] - gt[0])
        best = None
        for i, d in enumerate(lines):
            if i in used:
                continue
            dang = math.degrees(math.acos(min(1.0, abs(float(d.direction @ gu)))))
            if dang > 10:
                continue
            dist = float(polyline_distance(sample_segment(d.points_mm, 2.0), gt).mean())
            if best is None or dist < best[0]:
                best = (dist, i, d)
        row = {"name": p.name, "depth": p.mean_depth_mm(), "radius": p.radius_mm, "found": False}
        if best is not None and best[0] <= 10.0:
            used.add(best[1])
            d = best[2]
            row.update(
                found=True,
                dist=best[0],
                depth_err=d.center_depth_mm - p.mean_depth_mm(),
                surface_err=d.depth_mm - (p.mean_depth_mm() - p.radius_mm),
                depth_sigma=d.center_depth_sigma_mm,
                radius_err=d.radius_mm - p.radius_mm,
                length=d.length_mm,
            )
        per.append(row)
    false = []
    for d in dets:
        near = False
        for p in pipes:
            gt = p.centreline_2d()
            s = sample_segment(d.points_mm, 5.0)
            if float(np.median(polyline_distance(s, gt))) <= 30.0:
                if d.kind == "point":
                    near = True
                else:
                    gu = (gt[1] - gt[0]) / np.linalg.norm(gt[1] - gt[0])
                    near = math.degrees(math.acos(min(1.0, abs(float(d.direction @ gu))))) <= 15
            if near:
                break
        if not near:
            false.append(d)
    return {"pipes": per, "false": len(false), "false_kinds": [d.kind for d in false]}


def run_sweep(
    model: CubeModel, pipes, seed: int, spec: ScannerSpec, step_mm: float, n_bands: int = 5, keep=False
):
    """One sweep of ``model`` over ``pipes``; returns (pipeline, metrics, per-frame ms)."""
    x0, y0, x1, y1 = RECT
    n_pass = int(math.floor((y1 - y0) / 75.0)) + 1
    length = n_pass * (x1 - x0) + (y1 - y0)
    n = int(length / step_mm)
    poses, times = raster_sweep(RECT, n, 75.0, seed=seed + 1)
    rng = np.random.default_rng(seed + 2)
    scanner = CubeScanner(spec, model, pipes, seed=seed)
    p = ScanPipeline(_camera(), spec, map_rect_mm=MAP_RECT, depth_bands=n_bands)
    ms = []
    for k in range(n):
        cube = scanner.sense_cube(poses[k])
        frame = reduce_raw_cube(cube, spec, n_bands, float(times[k]))
        a = math.radians(0.3) * rng.standard_normal()
        err = np.array([[math.cos(a), -math.sin(a), 0.5 * rng.standard_normal()],
                        [math.sin(a), math.cos(a), 0.5 * rng.standard_normal()], [0, 0, 1.0]])  # fmt: skip
        t0 = time.perf_counter()
        p.process_pose(frame, wall_from_sensor=poses[k] @ err, sigma_mm=0.5, sigma_deg=0.3)
        ms.append((time.perf_counter() - t0) * 1e3)
    dets = p.detections()
    ev = evaluate(dets, pipes)
    ev["area_m2"] = (
        float((p.map.weight() > p.detect_params.min_weight).sum()) * p.map.geometry.mm_per_px**2 * 1e-6
    )
    ev["frames"] = n
    return p, ev, ms


def _camera() -> Intrinsics:
    return Intrinsics(1000.0, 1000.0, 640.0, 360.0, 1280, 720)


def picture(path: Path, p: ScanPipeline, pipes, title: str) -> None:
    """The fused max map and each depth band, with detections (green) and truth (white dashed)."""
    maps = [("max over depth", p.map)] + [
        (c.name, p.channels.bands[c.band]) for c in p.channels.channels if c.band is not None
    ]
    g = p.map.geometry
    tiles = []
    dets = p.detections()
    h0, w0 = g.shape
    for name, m in maps:
        img = cv2.resize(m.to_bgr(), (2 * w0, 2 * h0), interpolation=cv2.INTER_NEAREST)
        px = np.diag([2.0, 2.0, 1.0]) @ g.map_from_wall

        def P(pts, px=px):
            return np.round(apply_homography(px, np.asarray(pts, float))).astype(np.int32).reshape(-1, 1, 2)

        for pipe in pipes:
            s = sample_segment(pipe.centreline_2d(), 10.0)
            for a, b in zip(s[0::2], s[1::2], strict=False):
                cv2.line(img, tuple(P([a])[0, 0]), tuple(P([b])[0, 0]), (255, 255, 255), 1, cv2.LINE_AA)
        for d in dets:
            if d.kind == "line":
                cv2.polylines(img, [P(d.points_mm)], False, (80, 255, 80), 2, cv2.LINE_AA)
            else:
                cv2.circle(img, tuple(P(d.points_mm)[0, 0]), 12, (60, 60, 255), 2, cv2.LINE_AA)
        cv2.putText(img, name, (8, 24), cv2.FONT_HERSHEY_SIMPLEX, 0.6, (255, 255, 255), 1, cv2.LINE_AA)
        tiles.append(img)
    h, w = tiles[0].shape[:2]
    cols = 3
    rows = -(-len(tiles) // cols)
    sheet = np.zeros((rows * h + 40, cols * w, 3), np.uint8)
    for i, t in enumerate(tiles):
        r, c = divmod(i, cols)
        sheet[40 + r * h : 40 + (r + 1) * h, c * w : (c + 1) * w] = t
    cv2.putText(sheet, title, (8, 28), cv2.FONT_HERSHEY_SIMPLEX, 0.7, (255, 255, 255), 1, cv2.LINE_AA)
    atomic_write_image(path, sheet)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--set", choices=("tuned", "heldout"), default="tuned")
    ap.add_argument("--models", type=int, default=24)
    ap.add_argument("--first", type=int, default=0, help="first model index (to split a run)")
    ap.add_argument("--step-mm", type=float, default=6.0)
    ap.add_argument("--no-unseen", action="store_true")
    ap.add_argument("--no-three", action="store_true", help="skip the three-pipe sweep per model")
    ap.add_argument("--out", default="out/bench_rf_family")
    ap.add_argument("--long", type=int, default=0, help="only the cost over one sweep of this many frames")
    ap.add_argument("--stress", action="store_true", help="only the unseen scanner with more and more noise")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    if args.long:
        return long_sweep(args.long, args.step_mm)
    if args.stress:
        return stress(args.step_mm)
    spec = ScannerSpec(name="walabot (spec)")
    t_start = time.perf_counter()
    runs = []
    jobs = []
    if not args.no_unseen:
        jobs.append(("unseen", UNSEEN_MODEL, 77))
    base = SEED_BASE[args.set]
    for i in range(args.first, args.first + args.models):
        seed = base + i
        jobs.append(
            (f"{args.set}{i:02d}", draw_model(np.random.default_rng(seed), spec, f"{args.set}{i:02d}"), seed)
        )
    all_ms = []
    for name, model, seed in jobs:
        rng = np.random.default_rng(seed + 17)
        beam_ratio = float(model.beam_sigma_mm(60.0) / spec.beam_sigma_mm(60.0))
        row = {"model": name, "beam_ratio": beam_ratio, "attenuation_mm": model.attenuation_mm,
               "layer": model.layer_amp, "layer_depth": model.layer_depth_mm}  # fmt: skip
        p, ev, ms = run_sweep(model, random_pipes(rng, int(rng.integers(3, 6))), seed, spec, args.step_mm)
        all_ms += ms
        row["random"] = ev
        if not args.no_three:
            p3, ev3, ms3 = run_sweep(model, three_pipes(), seed + 31, spec, args.step_mm)
            all_ms += ms3
            row["three"] = ev3
            if name == "unseen":
                picture(
                    out / "unseen_three_pipes.png",
                    p3,
                    three_pipes(),
                    "unseen scanner, pipes at 30 / 60 / 90 mm",
                )
        runs.append(row)
        f3 = (
            ""
            if "three" not in row
            else " three-pipe: "
            + "".join("Y" if q["found"] else "-" for q in row["three"]["pipes"])
            + f" false {row['three']['false']}"
        )
        print(
            f"{name:10s} beam x{beam_ratio:4.2f} att {model.attenuation_mm:4.0f} layer {model.layer_amp:.2f}@{model.layer_depth_mm:3.0f}: "
            f"random found {sum(q['found'] for q in ev['pipes'])}/{len(ev['pipes'])} "
            f"(missed depths {[round(q['depth']) for q in ev['pipes'] if not q['found']]}) false {ev['false']} {ev['false_kinds']};{f3}",
            flush=True,
        )
    report(runs, args, all_ms, time.perf_counter() - t_start)
    (out / f"family_{args.set}.json").write_text(json.dumps(runs, indent=1, default=float))
    return 0


def long_sweep(n: int, step_mm: float) -> int:
    """The scan path's cost over one long sweep (the map growing throughout): per-frame median in
    early, middle and late windows, each against a reference measured in the same window: one
    ``warpPerspective`` of the 21 x 21 image into 1920 x 1080 by equation 5's homography
    (``projector_from_image = projector_from_wall @ wall_from_sensor @ sensor_from_image``, a
    projector ~2 m from the wall)."""
    spec = ScannerSpec(name="walabot (spec)")
    model = CubeModel("spec beam", layer_amp=0.3, layer_depth_mm=70.0)
    w_mm = n * step_mm / 8.0  # eight passes
    rect = (-0.5 * w_mm, -300.0, 0.5 * w_mm, 300.0)
    pipes = [
        HiddenPipe(np.array([[-w_mm, 100.0, -30.0], [w_mm, 120.0, -30.0]]), 8.0, "water d30"),
        HiddenPipe(np.array([[-w_mm, -150.0, -75.0], [w_mm, -120.0, -75.0]]), 14.0, "drain d75"),
    ] + [HiddenPipe(np.array([[x, -900.0, -50.0], [x + 30, 900.0, -50.0]]), 10.0, f"riser {i}")
         for i, x in enumerate(np.arange(rect[0] + 200, rect[2], 400.0))]  # fmt: skip
    poses, times = raster_sweep(rect, n, 600.0 / 7, seed=5)
    scanner = CubeScanner(spec, model, pipes, seed=5)
    p = ScanPipeline(
        _camera(), spec, map_rect_mm=(rect[0] - 150, -450.0, rect[2] + 150, 450.0), depth_bands=5
    )
    from mpar_addon.rf.sensor import sensor_from_image

    projector_from_wall = np.array([[0.9, 0.004, 960.0], [0.002, -0.9, 540.0], [1e-6, 2e-6, 1.0]])
    ref_img = np.random.default_rng(1).random(spec.shape).astype(np.float32)
    ms, cpu, ref = [], [], []
    for k in range(n):
        frame = reduce_raw_cube(scanner.sense_cube(poses[k]), spec, 5, float(times[k]))
        h = projector_from_wall @ poses[k] @ sensor_from_image(spec)
        t0 = time.perf_counter()
        cv2.warpPerspective(ref_img, h / h[2, 2], (1920, 1080))
        ref.append((time.perf_counter() - t0) * 1e3)
        c0, t0 = time.thread_time(), time.perf_counter()
        p.process_pose(frame, wall_from_sensor=poses[k], sigma_mm=0.5, sigma_deg=0.3)
        ms.append((time.perf_counter() - t0) * 1e3)
        cpu.append((time.thread_time() - c0) * 1e3)
    w = max(1, n // 10)
    print(
        f"scan path over one {n}-frame sweep ({w_mm:.0f} x 600 mm, map {p.map.geometry.shape[1]} x {p.map.geometry.shape[0]} px, 5 depth bands):"
    )
    for name, a in (("early", 0), ("middle", n // 2 - w // 2), ("late", n - w)):
        sl = slice(a, a + w)
        m, r = float(np.median(ms[sl])), float(np.median(ref[sl]))
        print(
            f"  {name:6s} frames {a:5d}-{a + w - 1:5d}: median {m:6.2f} ms (thread CPU {np.median(cpu[sl]):5.2f} ms, mean {np.mean(ms[sl]):6.2f}), "
            f"reference eq. 5 warp {r:6.2f} ms, ratio {m / r:.2f}"
        )
    ev = evaluate(p.detections(), pipes)
    print(
        f"  pipes found {sum(q['found'] for q in ev['pipes'])}/{len(ev['pipes'])}, mean centreline distance "
        f"{np.mean([q['dist'] for q in ev['pipes'] if q['found']]):.2f} mm, false {ev['false']}"
    )
    print(f"reproduce: .venv/bin/python bench/bench_rf_family.py --long {n}")
    return 0


def stress(step_mm: float) -> int:
    """Detection against noise: the unseen scanner on a wall of five pipes at 20..100 mm, its
    per-voxel noise raised step by step; which depths are still found, and what is false."""
    from dataclasses import replace

    spec = ScannerSpec(name="walabot (spec)")
    depths = (25.0, 45.0, 65.0, 85.0, 100.0)
    pipes = [
        HiddenPipe(np.array([[-900.0, y - 0.1 * 900, -d], [900.0, y + 0.1 * 900, -d]]), 10.0, f"d{d:.0f}")
        for y, d in zip((-160.0, -80.0, 0.0, 80.0, 160.0), depths, strict=True)
    ]
    print(
        "unseen scanner, five pipes (20 mm diameter) at centre depths "
        + ", ".join(f"{d:.0f}" for d in depths)
        + " mm:"
    )
    for k in (1, 2, 4, 8, 16):
        model = replace(UNSEEN_MODEL, noise=UNSEEN_MODEL.noise * k, name=f"noise x{k}")
        _, ev, _ = run_sweep(model, pipes, 91, spec, step_mm)
        cells = " ".join(f"{q['name']}:{'Y' if q['found'] else '-'}" for q in ev["pipes"])
        print(
            f"  noise x{k:2d} ({model.noise:.2f} per voxel, {model.noise * model.counts_per_unit:.0f} counts): {cells}   false {ev['false']} over {ev['area_m2']:.2f} m^2"
        )
    print("reproduce: .venv/bin/python bench/bench_rf_family.py --stress")
    return 0


def report(runs, args, all_ms, wall_s) -> None:
    fam = [r for r in runs if r["model"] != "unseen"]
    print()
    print(
        f"set {args.set}: {len(fam)} models (+ unseen) in {wall_s:.0f} s; scan path per frame median {np.median(all_ms):.2f} ms"
    )
    rows = [q for r in runs for key in ("random", "three") if key in r for q in r[key]["pipes"]]
    print("found within 10 mm per centre-depth bin (all sweeps, all models incl. unseen):")
    for lo, hi in BINS:
        sel = [q for q in rows if lo <= q["depth"] < hi]
        if not sel:
            continue
        found = [q for q in sel if q["found"]]
        de = [abs(q["depth_err"]) for q in found]
        se = [abs(q["surface_err"]) for q in found]
        re_ = [abs(q["radius_err"]) for q in found]
        print(
            f"  {lo:3.0f}-{min(hi, 100):3.0f} mm: {len(found)}/{len(sel)} = {len(found) / len(sel):6.1%}   "
            f"centreline dist median {np.median([q['dist'] for q in found]) if found else float('nan'):.2f} mm, "
            f"|centre depth err| median {np.median(de) if de else float('nan'):.1f} mm "
            f"(near surface {np.median(se) if se else float('nan'):.1f}, radius {np.median(re_) if re_ else float('nan'):.1f}), "
            f"p90 {np.percentile(de, 90) if de else float('nan'):.1f} mm"
        )
    le80 = [q for q in rows if q["depth"] <= 80]
    gt80 = [q for q in rows if q["depth"] > 80]
    fpa = sum(r[k]["false"] for r in runs for k in ("random", "three") if k in r)
    area = sum(r[k]["area_m2"] for r in runs for k in ("random", "three") if k in r)
    per_model = [
        sum(q["found"] for k in ("random", "three") if k in r for q in r[k]["pipes"])
        / max(1, sum(len(r[k]["pipes"]) for k in ("random", "three") if k in r))
        for r in fam
    ]
    print(
        f"  <= 80 mm: {np.mean([q['found'] for q in le80]):.1%} (target 95 %);  80-100 mm: "
        f"{np.mean([q['found'] for q in gt80]) if gt80 else float('nan'):.1%} (target 80 %);  "
        f"false {fpa} over {area:.2f} m^2 = {fpa / max(area, 1e-9):.2f} per m^2 (target <= 1)"
    )
    if per_model:
        print(
            f"  per model found share: median {np.median(per_model):.1%}, min {np.min(per_model):.1%}, max {np.max(per_model):.1%}"
        )
    inside = [r for r in fam if 0.7 <= r["beam_ratio"] <= 1.5 and "three" in r]
    full = [r for r in inside if all(q["found"] for q in r["three"]["pipes"])]
    print(
        f"  three-pipe sweep found in full on {len(full)}/{len(inside)} models with beam x0.7-1.5 of the spec's"
    )
    un = next((r for r in runs if r["model"] == "unseen"), None)
    if un and "three" in un:
        cells = ", ".join(
            f"{q['name']}: {'found {:.1f} mm, centre depth err {:+.1f} mm (sigma {:.1f})'.format(q['dist'], q['depth_err'], q['depth_sigma']) if q['found'] else 'MISSED'}"
            for q in un["three"]["pipes"]
        )
        print(f"  unseen scanner, three-pipe sweep: {cells}; false {un['three']['false']}")
    print(f"reproduce: .venv/bin/python bench/bench_rf_family.py --set {args.set} --models {args.models}")


if __name__ == "__main__":
    raise SystemExit(main())
