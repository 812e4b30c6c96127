"""Benchmark: content on two walls of a corner, from a calibrated projector (no projected markers).

On the corner simulator (:mod:`mpar_addon.sim.corner`: two walls at 90 degrees, 20 tags on each,
1280x720 camera 20 mm beside and 90 mm above the projector lens and tilted 6 degrees against
it, 1920x1080 projector with its picture shifted up by 35 % of its height), over random poses
looking into the corner (1.5-2.5 m, +-20 degrees around the bisector), the multi-surface
session (:class:`mpar_addon.surface_session.SurfaceSession`) draws content that crosses the
corner.  Each pose: one frame with the projector dark (a jump to a new pose), then one frame
with the content it drew lit on the walls; the error is measured on the second.

Error, as a person at the wall sees it: for a 25 mm grid on each wall, where the true projector
puts the light the estimate meant for that point (the true ray through the pixel the estimate
draws the point at, to the first true surface it meets), minus the point: mm, per wall, over the
part of each wall the picture lights (8 px inside its edges).

Variants, on the same camera frames:

* ``both walls``: tags of both walls in the PnP, the rig's true projector model;
* ``main wall tags only``: the same with only the main wall's tags (coplanar PnP);
* sensitivity to the projector model (both walls' tags; random directions per seed): principal
  point off by 1 px, focal lengths by 0.1 %, the extrinsic turned by 0.05 degrees or shifted by
  1 mm, and all four at once at a self-calibration's tolerances (3 px, 0.3 %, 0.2 degrees, 1 mm);
* ``--self-calibrate``: per seed, the corner rig self-calibrated as in ordinary use on a flat
  tagged wall (``bench_selfcal.calibrate_from_views``: projected markers, random views, until the
  calibration converges), then that model used in the corner;
* ``--calibration FILE``: a projector model from a file (a scene with a ``rig`` block, or a rig
  block alone; what ``python -m mpar_addon.calibrate`` saves), e.g. a self-calibration's result
  for the simulated rig.

    python bench/bench_corner.py                      # 5 seeds x 20 poses, writes docs/img/corner.png
    python bench/bench_corner.py --seeds 2 --poses 4  # quick
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: see mpar_addon/__init__.py

import argparse
import json
import math
import sys
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from mpar_addon.errors import MparError  # noqa: E402
from mpar_addon.overlay import Overlay, Polygon, Polyline, Text  # noqa: E402
from mpar_addon.rig import Intrinsics, RigModel, invert_rigid, look_at, rigid  # noqa: E402
from mpar_addon.sim.corner import CORNER_X_MM, SurfaceSimRig, corner_pose, corner_scene  # noqa: E402
from mpar_addon.surface_session import SurfaceSession  # noqa: E402
from mpar_addon.surfaces import grid_on_surface, landing_errors_mm, surface_id_map  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
TRUE = ("both walls", "main wall tags only")
#: the projector model's errors of each sensitivity variant: (principal point px, focal %, extrinsic deg, mm)
SENSITIVITY = {
    "principal point 1 px": (1.0, 0.0, 0.0, 0.0),
    "focal lengths 0.1 %": (0.0, 0.1, 0.0, 0.0),
    "extrinsic 0.05 deg": (0.0, 0.0, 0.05, 0.0),
    "extrinsic 1 mm": (0.0, 0.0, 0.0, 1.0),
    "all at tolerance": (3.0, 0.3, 0.2, 1.0),
}


def corner_content() -> dict[str, Overlay]:
    """Content crossing the corner: a pipe, a dashed conduit and a duct continue from the main
    wall (``x`` up to the corner) onto the side wall (``x`` from the corner into the room), over
    a faint light on each whole wall."""
    orange, green, blue, white = (0, 140, 255), (80, 220, 80), (200, 120, 40), (255, 255, 255)
    c = CORNER_X_MM
    grey = (60, 60, 60)  # a faint light over each whole wall shows where each surface is cut
    wall = Overlay(
        [
            Polygon([[0, 0], [c, 0], [c, 2400], [0, 2400]], grey),
            Polygon(
                [[c - 700, 1700], [c, 1700], [c, 1900], [c - 700, 1900]],
                blue,
                outline=white,
                outline_width_mm=8,
            ),
            Polyline([[600, 1200], [c, 1200]], orange, 40.0),
            Polyline([[800, 800], [c, 800]], green, 15.0, dashed=True),
            Polyline([[c - 300, 400], [c - 300, 2200]], green, 15.0),
            Text("DN50 water", [1560, 1235], 40.0, white),
        ]
    )
    side = Overlay(
        [
            Polygon([[0, 0], [2400, 0], [2400, 2400], [0, 2400]], grey),
            Polygon(
                [[0, 1700], [700, 1700], [700, 1900], [0, 1900]], blue, outline=white, outline_width_mm=8
            ),
            Polyline([[0, 1200], [1800, 1200]], orange, 40.0),
            Polyline([[0, 800], [1800, 800]], green, 15.0, dashed=True),
            Polyline([[500, 400], [500, 2200]], green, 15.0),
            Text("duct", [60, 1950], 50.0, white),
        ]
    )
    return {"wall": wall, "side": side}


def perturbed_rig(
    rig: RigModel, rng: np.random.Generator, pp_px: float, focal_pct: float, turn_deg: float, shift_mm: float
) -> RigModel:
    """``rig`` with its projector model off by these amounts, in random directions."""
    p = rig.projector
    sf = rng.choice([-1.0, 1.0], 2)
    a = rng.uniform(0, 2 * math.pi)
    proj = Intrinsics(p.fx * (1 + focal_pct / 100 * sf[0]), p.fy * (1 + focal_pct / 100 * sf[1]),
                      p.cx + pp_px * math.cos(a), p.cy + pp_px * math.sin(a), p.width, p.height)  # fmt: skip
    axis = rng.normal(size=3)
    turn = cv2.Rodrigues(axis / np.linalg.norm(axis) * math.radians(turn_deg))[0]
    shift = rng.normal(size=3)
    return RigModel(
        rig.camera, proj, rigid(turn, shift / np.linalg.norm(shift) * shift_mm) @ rig.projector_from_camera3d
    )


def load_projector_model(path: Path) -> RigModel:
    """A rig block (``RigModel.to_dict``) from ``path``: a scene file's ``rig`` or the block alone."""
    data = json.loads(Path(path).read_text(encoding="utf-8"))
    return RigModel.from_dict(data.get("rig", data) if isinstance(data, dict) else data)


def lit_points(
    sim, surfaces, surface_index: int, truth_p3d_from_room3d, grid: np.ndarray, margin_px: float = 8.0
):
    """The grid points (surface mm) the true projector lights on that surface, away from the
    picture's edges."""
    proj = sim.rig.projector
    s = surfaces[surface_index]
    dev = s.to_room_mm(grid) @ truth_p3d_from_room3d[:3, :3].T + truth_p3d_from_room3d[:3, 3]
    with np.errstate(divide="ignore", invalid="ignore"):
        px = dev[:, :2] / dev[:, 2:] * [proj.fx, proj.fy] + [proj.cx, proj.cy]
    w, h = proj.size
    ok = (dev[:, 2] > 0) & np.all(np.isfinite(px), axis=1)
    ok &= (px[:, 0] >= margin_px) & (px[:, 0] <= w - 1 - margin_px)
    ok &= (px[:, 1] >= margin_px) & (px[:, 1] <= h - 1 - margin_px)
    ids = surface_id_map(proj, truth_p3d_from_room3d, surfaces)
    ij = np.rint(np.nan_to_num(px[ok])).astype(int)
    ok[np.flatnonzero(ok)] = ids[ij[:, 1], ij[:, 0]] == surface_index
    return grid[ok]


SELF = "self-calibrated"


def self_calibrated(rig: RigModel, seed: int) -> RigModel | None:
    """``rig``'s projector as a self-calibration on a flat tagged wall finds it, or None."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    from bench_selfcal import calibrate_from_views

    res = calibrate_from_views(rig, seed)
    c = res.get("calibration")
    if c is None:
        return None
    return RigModel(
        camera=rig.camera, projector=c.projector, projector_from_camera3d=c.projector_from_camera3d
    )


def run(
    seeds: int, n_poses: int, png: Path | None, calibration: RigModel | None = None, self_cal: bool = False
) -> dict:
    layout, surfaces = corner_scene()
    content = corner_content()
    grids = [grid_on_surface(s, 25.0) for s in surfaces]
    variants = list(TRUE) + list(SENSITIVITY) + (["--calibration file"] if calibration is not None else [])
    variants += [SELF] if self_cal else []
    self_cal_failed = 0
    per_seed = {v: {s.name: [] for s in surfaces} for v in variants}  # per-seed (rms, max)
    all_err = {v: {s.name: [] for s in surfaces} for v in variants}
    fails = {v: 0 for v in variants}
    step_ms: list[float] = []
    seen_both = 0
    t_start = time.perf_counter()
    for seed in range(seeds):
        rng = np.random.default_rng(1000 + seed)
        sim = SurfaceSimRig(layout, surfaces, seed=seed)
        cal = {v: sim.rig for v in TRUE}
        cal.update({v: perturbed_rig(sim.rig, rng, *d) for v, d in SENSITIVITY.items()})
        if calibration is not None:
            cal["--calibration file"] = calibration
        skip: set[str] = set()
        if self_cal:
            cal[SELF] = self_calibrated(sim.rig, seed)
            if cal[SELF] is None:  # not converged: nothing to measure for this seed
                self_cal_failed += 1
                cal[SELF], skip = sim.rig, {SELF}
                fails[SELF] += n_poses
        sessions = {
            v: SurfaceSession(
                layout if v != "main wall tags only" else layout.on_surface(""),
                surfaces,
                content,
                cal[v],
                sim.rig.camera,
            )
            for v in variants
        }
        seed_err = {v: {s.name: [] for s in surfaces} for v in variants}
        for k in range(n_poses):
            pose = corner_pose(rng)
            truth = invert_rigid(pose)
            dark = sim.render(pose, None)
            first = {v: sessions[v].step(dark, 10.0 * k) for v in variants}
            lit = sim.render(pose, first["both walls"].projector_frame)
            for v in variants:
                if v in skip:
                    continue
                t0 = time.perf_counter()
                r = sessions[v].step(lit, 10.0 * k + 1 / 60)
                if v == "both walls":
                    step_ms.append((time.perf_counter() - t0) * 1e3)
                    seen_both += len(r.diag.surfaces_seen) == 2
                if r.diag.state != "fresh":
                    fails[v] += 1
                    continue
                for i, s in enumerate(surfaces):
                    pts = lit_points(sim, surfaces, i, truth, grids[i])
                    if not len(pts):
                        continue
                    e = landing_errors_mm(
                        cal[v].projector,
                        r.diag.projector3d_from_room3d,
                        sim.rig.projector,
                        truth,
                        surfaces,
                        s,
                        pts,
                    )
                    seed_err[v][s.name].append(e[np.isfinite(e)])
        for v in variants:
            for name, chunks in seed_err[v].items():
                e = np.concatenate(chunks) if chunks else np.zeros(0)
                all_err[v][name].append(e)
                if e.size:
                    per_seed[v][name].append((float(np.sqrt(np.mean(e**2))), float(e.max())))
    elapsed = time.perf_counter() - t_start
    if png is not None:  # the figure: a fixed pose on the corner's bisector, 2 m away
        sim = SurfaceSimRig(layout, surfaces, seed=0)
        session = SurfaceSession(layout, surfaces, content, sim.rig, sim.rig.camera)
        target = np.array([CORNER_X_MM - 100.0, 1050.0, 100.0])
        pose = look_at(target + 2000.0 * np.array([-math.sqrt(0.5), -0.12, math.sqrt(0.5)]), target)
        r = session.step(sim.render(pose, None), 0.0)
        r = session.step(sim.render(pose, r.projector_frame), 1 / 60)
        write_picture(png, sim.render(pose, r.projector_frame), r.projector_frame)
    ref = np.zeros((1080, 1920, 3), np.uint8)
    warp_ms = []
    for _ in range(10):
        t0 = time.perf_counter()
        cv2.warpPerspective(ref, np.eye(3), (1920, 1080))
        warp_ms.append((time.perf_counter() - t0) * 1e3)
    return {
        "per_seed": per_seed,
        "all": {
            v: {n: np.concatenate(c) if c else np.zeros(0) for n, c in d.items()} for v, d in all_err.items()
        },
        "fails": fails,
        "self_cal_failed": self_cal_failed,
        "step_ms": float(np.median(step_ms)) if step_ms else float("nan"),
        "warp_ms": float(np.median(warp_ms)),
        "both_seen": seen_both,
        "frames": seeds * n_poses,
        "elapsed_s": elapsed,
        "variants": variants,
    }


def write_picture(path: Path, camera_view: np.ndarray, projector_frame: np.ndarray) -> None:
    """The simulated camera's view (left) and the projector frame (right), side by side."""
    h = camera_view.shape[0]
    proj = cv2.resize(
        projector_frame,
        (round(projector_frame.shape[1] * h / projector_frame.shape[0]), h),
        interpolation=cv2.INTER_AREA,
    )
    gap = np.full((h, 12, 3), 255, np.uint8)
    cv2.rectangle(proj, (0, 0), (proj.shape[1] - 1, h - 1), (128, 128, 128), 2)
    both = np.hstack([camera_view, gap, proj])
    both = cv2.resize(both, (1600, round(both.shape[0] * 1600 / both.shape[1])), interpolation=cv2.INTER_AREA)
    path.parent.mkdir(parents=True, exist_ok=True)
    cv2.imwrite(str(path), both)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", type=int, default=5)
    ap.add_argument("--poses", type=int, default=20, help="random poses per seed")
    ap.add_argument("--calibration", default="", help="a projector model (rig block) to measure too")
    ap.add_argument(
        "--self-calibrate",
        action="store_true",
        help="also self-calibrate the rig on a flat wall, then use it here",
    )
    ap.add_argument(
        "--png", default=str(ROOT / "docs" / "img" / "corner.png"), help="picture to write ('' for none)"
    )
    args = ap.parse_args(argv)
    cmd = f"python bench/bench_corner.py --seeds {args.seeds} --poses {args.poses}"
    try:
        calibration = load_projector_model(Path(args.calibration)) if args.calibration else None
    except (OSError, ValueError, MparError) as e:
        print(f"bench_corner: cannot read the projector model {args.calibration}: {e}", file=sys.stderr)
        return 2
    if calibration is not None:
        cmd += f" --calibration {args.calibration}"
    if args.self_calibrate:
        cmd += " --self-calibrate"
    print(cmd)
    res = run(args.seeds, args.poses, Path(args.png) if args.png else None, calibration, args.self_calibrate)
    if args.self_calibrate:
        print(
            f"self-calibration on a flat wall: converged for {args.seeds - res['self_cal_failed']} of {args.seeds} seeds"
        )
    print(
        f"{res['frames']} poses ({args.seeds} seeds x {args.poses}); tags of both walls used in {res['both_seen']}; "
        f"{res['elapsed_s']:.0f} s"
    )
    print("error where the content lands, mm (25 mm grid over the lit part of each wall)")
    print(
        f"{'variant':26s} {'wall':5s} {'RMS':>7s} {'p95':>7s} {'max':>7s}   per-seed RMS min / median / max   failed"
    )
    for v in res["variants"]:
        for name, e in res["all"][v].items():
            seeds = res["per_seed"][v][name]
            if not e.size:
                print(f"{v:26s} {name:5s}   (no measurement)")
                continue
            rms = [r for r, _ in seeds]
            print(
                f"{v:26s} {name:5s} {np.sqrt(np.mean(e**2)):7.3f} {np.percentile(e, 95):7.3f} {e.max():7.3f}"
                f"   {min(rms):.3f} / {np.median(rms):.3f} / {max(rms):.3f}"
                f"   {res['fails'][v]}/{res['frames']}"
            )
    print(
        f"session step (detect, PnP, draw both walls): {res['step_ms']:.1f} ms median = "
        f"{res['step_ms'] / res['warp_ms']:.1f} x one 1920x1080 warpPerspective ({res['warp_ms']:.2f} ms) in this run"
    )
    if args.png:
        print(f"picture: {args.png}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
