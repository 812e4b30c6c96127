"""Benchmark of the full tag search: recall against size and angle, false tags on site walls, speed.

Recall: synthetic frames (1280x720, :mod:`mpar_addon.sim.tag_scenes`) of 3 x 3 tag36h11 tags
``size`` px on a side face-on, the plane turned ``angle`` deg about a random axis in it, under
seven looks (nominal: blur 0.7 px, noise 2; blur 1.5 px; noise 8; over- and underexposed; a
projector hot spot; a sunlight gradient).  A tag counts as found when its id is reported with
every corner within 1.5 px of the truth.  Detectors on the same frames:

* aruco: the detector MPAR used before AprilTag 3 (OpenCV's aruco, default parameters, then
  MPAR's edge refinement: :class:`mpar_addon.registration.TagDetector`).
* fast: AprilTag 3, quads at half resolution (``quad_decimate`` 2), MPAR's refinement + code check.
* cascade: :class:`mpar_addon.tag_detect.CascadeDetector` with the tags' predicted places as
  the hint (the truth moved by up to 2 px, as the last pose predicts them): fast pass, then the
  full-resolution search in crops around the expected tags it missed.
* cascade, no hint: the same with nothing known (full-resolution crops round the tags the
  fast pass found; the whole frame at full resolution when it found fewer than 4).

False tags: ``--false-frames`` frames (640x360) of tag-free site walls (brick, concrete, rebar
mesh, printed drawings, markers of other families, QR codes, chessboards) through the cascade
without a hint (its most thorough search): every tag it reports is false.

Speed: the full detection as the session runs it (the fast pass, then the layout's tags placed
by those it found, full-resolution crops round the ones it missed) on 1280x720 frames of the
loop benchmark's rig, against one cv2.warpPerspective of a 1920x1080x3 frame measured in
the same run.

Refinement cost: ``refine_corners`` per tag with and without its clipped-edge fit, on unclipped
and clipped frames (``--refine-frames``), against the same warp.

    python bench/bench_tags.py                       # the figures in docs/TAGS.md
    python bench/bench_tags.py --frames 2 --false-frames 500     # quick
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

from mpar_addon.geometry import apply_homography  # noqa: E402
from mpar_addon.registration import Detections, TagDetector  # noqa: E402
from mpar_addon.rig import RigModel  # noqa: E402
from mpar_addon.session import ProjectionSession, SessionConfig  # noqa: E402
from mpar_addon.sim.rig import SimRig, default_layout, pose_facing_wall, random_pose  # noqa: E402
from mpar_addon.sim.tag_scenes import LOOKS, SITE_KINDS, site_frame, tag_frame  # noqa: E402
from mpar_addon.tag_detect import CascadeDetector  # noqa: E402
from mpar_addon.tags import TagLayout  # noqa: E402

SIZES = (12, 16, 20, 25, 30, 40, 60, 90, 120)
ANGLES = (0, 15, 30, 45, 60, 75)
MATCH_PX = 1.5


def score(dets: Detections, ids: np.ndarray, corners: np.ndarray) -> tuple[np.ndarray, int]:
    """Per true tag whether it was found (id and corners within MATCH_PX); the count of false ones."""
    got = dets.by_id()
    found = np.zeros(len(ids), bool)
    for k, (i, c) in enumerate(zip(ids, corners, strict=True)):
        g = got.get(int(i))
        found[k] = g is not None and float(np.max(np.linalg.norm(g - c, axis=1))) <= MATCH_PX
    false = sum(1 for i in got if int(i) not in set(int(v) for v in ids))
    return found, false


def recall_sweep(n_frames: int, seed: int, looks: list[str], sizes, angles) -> dict:
    detectors = {
        "aruco": TagDetector(refine="edges"),
        "fast": CascadeDetector(backend="apriltag", lost_min_tags=0),
        "cascade": CascadeDetector(backend="apriltag"),
        "cascade, no hint": CascadeDetector(backend="apriltag"),
    }
    rng = np.random.default_rng(seed)
    res: dict = {}  # (look, size, angle, detector) -> [found, total, false]
    times: dict = {k: [] for k in detectors}
    every_side: dict = {k: [0, 0] for k in detectors}  # tags >= 20 px on every side, <= 60 deg
    t_start = time.perf_counter()
    for look in looks:
        for size in sizes:
            for angle in angles:
                for _ in range(n_frames):
                    f = tag_frame(rng, size, angle, LOOKS[look])
                    hint = Detections(f.ids, f.corners + rng.uniform(-2, 2, f.corners.shape))
                    for name, det in detectors.items():
                        t0 = time.perf_counter()
                        d = det.detect(f.gray, expected=hint) if name == "cascade" else det.detect(f.gray)
                        times[name].append(time.perf_counter() - t0)
                        found, false = score(d, f.ids, f.corners)
                        r = res.setdefault((look, size, angle, name), [0, 0, 0])
                        r[0] += int(found.sum())
                        r[1] += len(found)
                        r[2] += false
                        if angle <= 60:
                            sel = f.short_px >= 20
                            every_side[name][0] += int(found[sel].sum())
                            every_side[name][1] += int(sel.sum())
        print(f"  recall: {look} done ({time.perf_counter() - t_start:.0f} s)", file=sys.stderr)
    return {
        "res": res,
        "every_side": every_side,
        "times": {k: float(np.median(v)) * 1e3 for k, v in times.items()},
    }


def false_sweep(n_frames: int, seed: int, compare: bool) -> dict:
    det = CascadeDetector(backend="apriltag")
    aruco = TagDetector(refine="edges") if compare else None
    rng = np.random.default_rng(seed + 1000)
    per_kind = {k: [0, 0, 0] for k in SITE_KINDS}  # frames, false (cascade), false (aruco)
    t_start = time.perf_counter()
    for k in range(n_frames):
        kind = SITE_KINDS[k % len(SITE_KINDS)]
        gray = site_frame(rng, kind)
        per_kind[kind][0] += 1
        per_kind[kind][1] += len(det.detect(gray))
        if aruco is not None:
            per_kind[kind][2] += len(aruco.detect(gray))
        if (k + 1) % 1000 == 0:
            false = sum(v[1] for v in per_kind.values())
            print(
                f"  false tags: {k + 1}/{n_frames} frames, {false} false tags ({time.perf_counter() - t_start:.0f} s)",
                file=sys.stderr,
            )
    return per_kind


def speed(n: int, seed: int) -> dict:
    layout = default_layout()
    sim = SimRig(layout, seed=seed)
    rng = np.random.default_rng(seed)
    frames = [cv2.cvtColor(sim.render(random_pose(rng, layout)), cv2.COLOR_BGR2GRAY) for _ in range(8)]
    det = CascadeDetector(backend="apriltag")
    # The session's full detection: the layout's tags placed by those the fast pass found.
    session = ProjectionSession(layout, (1920, 1080), sim.rig.camera, None, SessionConfig())
    predict = session._layout_predictor(frames[0].shape)
    aruco = TagDetector(refine="edges")
    big = np.full((1080, 1920, 3), 128, np.uint8)
    h = np.array([[1.01, 0.02, 3.0], [0.01, 0.99, 2.0], [1e-6, 2e-6, 1.0]])
    t_det, t_aruco, t_warp, stats = [], [], [], []
    for k in range(n):  # interleaved, so that the machine's load hits all alike
        g = frames[k % len(frames)]
        t0 = time.perf_counter()
        d = det.detect(g, predict=predict)
        t_det.append(time.perf_counter() - t0)
        stats.append((len(d), det.stats.full_thorough or det.stats.rois > 0))
        t0 = time.perf_counter()
        aruco.detect(g)
        t_aruco.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        cv2.warpPerspective(big, h, (1920, 1080))
        t_warp.append(time.perf_counter() - t0)
    m = {k: float(np.median(v)) * 1e3 for k, v in (("detect", t_det), ("aruco", t_aruco), ("warp", t_warp))}
    m["tags"] = float(np.median([s[0] for s in stats]))
    m["thorough"] = sum(s[1] for s in stats)
    return m


def refine_cost(n: int, seed: int) -> dict:
    """``refine_corners`` per tag, with and without the clipped-edge fit, on 3 x 3 tags of 30-90 px
    under the nominal, overexposed and hot-spot looks (interleaved; medians), and the warp."""
    from mpar_addon.registration import linear_lut, refine_corners

    rng = np.random.default_rng(seed + 2000)
    lut = linear_lut(2.2)
    big = np.full((1080, 1920, 3), 128, np.uint8)
    h = np.array([[1.01, 0.02, 3.0], [0.01, 0.99, 2.0], [1e-6, 2e-6, 1.0]])
    out: dict = {}
    t_warp = []
    for look in ("nominal", "overexposed", "hot spot"):
        frames = []
        for size, angle in ((30, 15), (40, 0), (60, 30), (90, 45)):
            f = tag_frame(rng, size, angle, LOOKS[look])
            frames.append((cv2.LUT(f.gray, lut), f.corners + rng.uniform(-1, 1, f.corners.shape)))
        t = {False: [], True: []}
        for _ in range(n):
            for lin, c in frames:
                for clipped in (False, True):
                    t0 = time.perf_counter()
                    refine_corners(lin, c, clipped=clipped)
                    t[clipped].append((time.perf_counter() - t0) / len(c))
            t0 = time.perf_counter()
            cv2.warpPerspective(big, h, (1920, 1080))
            t_warp.append(time.perf_counter() - t0)
        out[look] = (float(np.median(t[False])) * 1e3, float(np.median(t[True])) * 1e3)
    out["warp"] = float(np.median(t_warp)) * 1e3
    return out


RANGE_ANGLES = (0, 30, 45, 60)
RANGE_DISTANCES_M = tuple(np.round(np.arange(1.0, 10.01, 0.25), 2))


def range_sweep(seeds: int) -> dict:
    """The farthest distance at which 150 mm tags still register the wall, per viewing angle.

    The loop bench's rig (1280x720 camera, 75 deg across) faces a 5 x 5 grid of 150 mm tags
    (600 mm apart) from ``d`` m away from its centre, ``angle`` off its normal (turned about the
    vertical, looking at the centre); the wall registers when at
    least 4 tags are found with every corner within 1.5 px of the truth.  Before: the aruco
    detector + edge refinement MPAR used; after: the cascade as the session's first frame runs
    it (the layout placed by the tags the fast pass found) and with the last pose's prediction
    (every later full detection).
    """
    layout = TagLayout.grid(cols=5, rows=5, pitch_mm=600.0, size_mm=150.0, origin_mm=(-1200.0, -1200.0))
    rig = RigModel.default()
    dets = {
        "before (aruco + edges)": TagDetector(refine="edges"),
        "cascade, first frame": CascadeDetector(backend="apriltag"),
        "cascade": CascadeDetector(backend="apriltag"),
    }
    # the session's first frame: the layout placed by the tags the fast pass found
    session = ProjectionSession(layout, (1920, 1080), rig.camera, None, SessionConfig())
    reach = {(n, a): [] for n in dets for a in RANGE_ANGLES}
    for seed in range(seeds):
        sim = SimRig(layout, rig, seed=seed)
        rng = np.random.default_rng(seed)
        for angle in RANGE_ANGLES:
            best = dict.fromkeys(dets, 0.0)
            for d_m in RANGE_DISTANCES_M:
                # d_m from the grid's centre, angle off the wall's normal, looking at the centre
                a = np.radians(angle)
                pos = [1000.0 * d_m * np.sin(a), 0.0, 1000.0 * d_m * np.cos(a)]
                pose = pose_facing_wall(pos, -float(angle), 0.0, rng.uniform(-3, 3))
                gray = cv2.cvtColor(sim.render(pose), cv2.COLOR_BGR2GRAY)
                truth = sim.truth(pose).camera_from_wall
                ids = np.array(layout.ids())
                corners = apply_homography(truth, layout.all_corners_mm()).reshape(-1, 4, 2)
                h, w = gray.shape
                vis = np.all((corners[..., 0] > 1) & (corners[..., 0] < w - 2) & (corners[..., 1] > 1) & (corners[..., 1] < h - 2), axis=1)  # fmt: skip
                hint = Detections(ids[vis], corners[vis] + rng.uniform(-1, 1, corners[vis].shape))
                for name, det in dets.items():
                    if name == "cascade":
                        d = det.detect(gray, expected=hint)
                    elif name == "cascade, first frame":
                        d = det.detect(gray, predict=session._layout_predictor(gray.shape))
                    else:
                        d = det.detect(gray)
                    found, _ = score(d, ids[vis], corners[vis])
                    if found.sum() >= 4:
                        best[name] = float(d_m)
            for name in dets:
                reach[(name, angle)].append(best[name])
    return reach


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--frames", type=int, default=4, help="frames per (look, size, angle) cell (9 tags each)")
    ap.add_argument("--false-frames", type=int, default=10_000)
    ap.add_argument("--speed-frames", type=int, default=200)
    ap.add_argument("--refine-frames", type=int, default=50, help="runs of the corner refinement's cost")
    ap.add_argument("--seed", type=int, default=7)
    ap.add_argument("--range-seeds", type=int, default=3)
    ap.add_argument("--false-compare", action="store_true", help="also count aruco's false tags")
    ap.add_argument("--looks", default=",".join(LOOKS), help="comma-separated looks of the recall sweep")
    args = ap.parse_args()
    cmd = (
        f"python bench/bench_tags.py --frames {args.frames} --false-frames {args.false_frames} "
        f"--range-seeds {args.range_seeds} --refine-frames {args.refine_frames} --seed {args.seed}"
        + (" --false-compare" if args.false_compare else "")
    )
    print(f"command: {cmd}")
    looks = [s.strip() for s in args.looks.split(",") if s.strip()]

    if args.speed_frames:
        s = speed(args.speed_frames, args.seed)
        print(
            f"\nspeed, 1280x720 frames of the loop bench's rig ({args.speed_frames} interleaved runs, medians):"
        )
        print(
            f"  full detection (as the session runs it) {s['detect']:.2f} ms ({s['tags']:.0f} tags, "
            f"{s['thorough']} full-resolution passes); before (aruco + edges) {s['aruco']:.2f} ms; "
            f"1920x1080x3 warpPerspective {s['warp']:.2f} ms"
        )
        print(
            f"  detection / warp = {s['detect'] / s['warp']:.2f}; before / warp = {s['aruco'] / s['warp']:.2f}"
        )

    if args.refine_frames:
        rc = refine_cost(args.refine_frames, args.seed)
        print(f"\nrefine_corners per tag ({args.refine_frames} x 4 frames of 9 tags per look, medians, ms):")
        for look in ("nominal", "overexposed", "hot spot"):
            a, b = rc[look]
            print(f"  {look:12s} area method only {a:.3f}, with the clipped-edge fit {b:.3f} (x{b / a:.2f})")
        print(f"  1920x1080x3 warpPerspective {rc['warp']:.2f} ms")

    if args.range_seeds:
        reach = range_sweep(args.range_seeds)
        print(
            f"\nrange: farthest distance (m, of 1-10 in 0.25 steps) at which >= 4 of the 150 mm tags are found "
            f"(1280x720, 75 deg camera), min / median / max over {args.range_seeds} seeds:"
        )
        print("  " + " " * 24 + "".join(f"{a:>14d}°" for a in RANGE_ANGLES))
        for name in ("before (aruco + edges)", "cascade, first frame", "cascade"):
            cells = []
            for a in RANGE_ANGLES:
                v = reach[(name, a)]
                cells.append(f"{min(v):.2f}/{np.median(v):.2f}/{max(v):.2f}".rjust(15))
            print(f"  {name:24s}" + "".join(cells))

    if args.frames:
        r = recall_sweep(args.frames, args.seed, looks, SIZES, ANGLES)
        res = r["res"]
        names = ["aruco", "fast", "cascade", "cascade, no hint"]
        print(
            f"\nrecall (%), {args.frames} frames x 9 tags per cell, 1280x720; rows: size px face-on, columns: angle deg"
        )
        for look in looks:
            print(f"\n  {look}:  each cell  aruco / fast / cascade / cascade, no hint")
            print("  size | " + " | ".join(f"{a:>15d}°" for a in ANGLES))
            for size in SIZES:
                cells = []
                for angle in ANGLES:
                    v = []
                    for n in names:
                        f, t, _ = res[(look, size, angle, n)]
                        v.append(f"{100.0 * f / max(t, 1):.0f}")
                    cells.append("/".join(v).rjust(16))
                print(f"  {size:4d} | " + " | ".join(cells))
        print("\n  over every look, tags >= 20 px face-on at <= 60 deg (recall %, false tags):")
        for n in names:
            f = t = fa = 0
            worst = (101.0, None)
            for (look, size, angle, name), (ff, tt, fl) in res.items():
                if name != n:
                    continue
                fa += fl
                if size >= 20 and angle <= 60:
                    f, t = f + ff, t + tt
                    rc = 100.0 * ff / max(tt, 1)
                    if rc < worst[0]:
                        worst = (rc, (look, size, angle))
            print(
                f"    {n:17s} {100.0 * f / max(t, 1):5.1f} % of {t}  (worst cell {worst[0]:.0f} % at {worst[1]}); false tags {fa}"
            )
        print("\n  over every look, tags >= 20 px on every side as seen, at <= 60 deg (recall %):")
        for n in names:
            f, t = r["every_side"][n]
            print(f"    {n:17s} {100.0 * f / max(t, 1):5.1f} % of {t}")
        print("  median time per frame (ms): " + ", ".join(f"{k} {v:.1f}" for k, v in r["times"].items()))

    if args.false_frames:
        t0 = time.perf_counter()
        per_kind = false_sweep(args.false_frames, args.seed, args.false_compare)
        total = sum(v[0] for v in per_kind.values())
        print(f"\nfalse tags on {total} tag-free 640x360 site frames ({time.perf_counter() - t0:.0f} s):")
        for k, (n, fc, fa) in per_kind.items():
            also = f", aruco {fa}" if args.false_compare else ""
            print(f"  {k:10s} {n:6d} frames: cascade {fc} false tags{also}")
        also = f", aruco {sum(v[2] for v in per_kind.values())}" if args.false_compare else ""
        print(f"  total: cascade {sum(v[1] for v in per_kind.values())}{also}")


if __name__ == "__main__":
    main()
