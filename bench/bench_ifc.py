"""Benchmark: BIM models on the wall (issue 3).

1. Every model in ../shared/ifc (and the demo sample) loads: per file and selection, element
   counts by class against ifcopenshell's own ``by_type``, skipped elements with reasons,
   load and silhouette times (medians).
2. Duplex_A: load + silhouettes (2 processes: this one and a worker; and in 1 process) against
   a plain single-process ``ifcopenshell.geom.iterator`` pass (default kernel and settings,
   world coordinates) over the same elements, measured side by side, interleaved, in this run;
   every run starts from the file on disk.  Target: ratio < 0.5.  Also: where the time goes,
   and the meshes and outlines of the default (fast) passes against the ordinary iterator pass
   over every element (``cull_openings=False``).
3. The live path: the observer-dependent outline of ~100k-triangle models recomputed for a
   moving eye and drawn straight into 1920x1080 projector pixels.  Target: >= 60 updates/s.

Prints medians and the command to reproduce.  The machine is shared: the load average is
printed with the figures; medians, not minima.

    .venv/bin/python bench/bench_ifc.py [--repeat 5] [--frames 120] [--skip-models]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from mpar_addon.bim.model import ElementInfo, ElementMesh, load_model, open_ifc  # noqa: E402
from mpar_addon.bim.outline_renderer import OutlineRenderer  # noqa: E402
from mpar_addon.bim.projection import static_projector_from_wall  # noqa: E402
from mpar_addon.bim.silhouettes import outline_distance_mm, silhouettes  # noqa: E402
from mpar_addon.bim.wall_face import auto_wall_frame, wall_face  # noqa: E402
from mpar_addon.bim.wall_scene import WallScene  # noqa: E402
from mpar_addon.rig import Intrinsics, invert_rigid, look_at  # noqa: E402
from mpar_addon.wall import WallFrame  # noqa: E402

SHARED_IFC = ROOT.parent / "shared" / "ifc"
DEMO = ROOT / "samples" / "demo_wall.ifc"


def med(xs) -> float:
    return float(statistics.median(xs))


def load_avg() -> str:
    try:
        a, b, c = os.getloadavg()
        return f"load average {a:.2f} {b:.2f} {c:.2f}"
    except OSError:
        return "load average n/a"


def scene_for(model, prefer_wall: bool = True) -> WallScene:
    walls = model.file.by_type("IfcWall") if model.file is not None else []
    if prefer_wall and len(walls) == 1:
        return WallScene.build(model, wall_face(model, walls[0].GlobalId))
    frame, window = auto_wall_frame(model)
    return WallScene.build(model, frame, window)


def eye_for(scene: WallScene) -> np.ndarray:
    x0, y0, x1, y1 = scene.window_mm
    return np.array([x0 + 0.3 * (x1 - x0), 0.5 * (y0 + y1), 1500.0])


# --- 1. every model ----------------------------------------------------------------------


def bench_models(repeat: int) -> bool:
    print("\n[1] every model loads; counts against ifcopenshell's by_type (selected classes)")
    files = sorted(SHARED_IFC.glob("*.ifc")) if SHARED_IFC.is_dir() else []
    if not files:
        print(f"  (no models in {SHARED_IFC})")
    ok_all = True
    for path in [*files, DEMO]:
        f = open_ifc(path)
        for classes in (None, ["IfcElement"]):
            loads, sil_o, sil_e = [], [], []
            for _ in range(repeat):
                t = time.perf_counter()
                m = load_model(path, classes=classes, processes=2)
                loads.append(time.perf_counter() - t)
                if not m.elements:
                    continue
                sc = scene_for(m)
                t = time.perf_counter()
                so = silhouettes(sc)
                sil_o.append(time.perf_counter() - t)
                t = time.perf_counter()
                se = silhouettes(sc, eye_for(sc))
                sil_e.append(time.perf_counter() - t)
            sel = "default" if classes is None else "IfcElement"
            print(
                f"  {path.name} [{sel}] {m.schema} {m.length_unit}: {len(m.elements)} loaded, "
                f"{m.triangle_count} triangles, {len(m.skipped)} skipped; load {med(loads) * 1e3:.0f} ms"
                + (
                    f", silhouettes ortho {med(sil_o) * 1e3:.0f} ms ({len(so.outlines)} outlines), "
                    f"observer {med(sil_e) * 1e3:.0f} ms ({len(se.outlines)})"
                    if sil_o
                    else ""
                )
            )
            for cls, c in m.counts.items():
                theirs = len(f.by_type(cls))
                good = (
                    c["by_type"] == theirs
                    and c["loaded"] + c["skipped"] + c["filtered"] + c["never"] == theirs
                )
                ok_all &= good
                extra = f", never loaded (openings) {c['never']}" if c["never"] else ""
                print(
                    f"      {cls:24s} by_type {theirs:4d}  ours: loaded {c['loaded']:4d} + skipped {c['skipped']:3d}"
                    f"{extra}  {'OK' if good else 'MISMATCH'}"
                )
            reasons: dict[str, int] = {}
            for s in m.skipped:
                reasons[s.reason] = reasons.get(s.reason, 0) + 1
            for r, n in reasons.items():
                print(f"      skipped {n} x: {r}")
    print(f"  counts {'all equal to by_type' if ok_all else 'MISMATCH somewhere'}")
    return ok_all


# --- 2. Duplex: ours against the plain iterator ----------------------------------------------


def plain_iterator_pass(path: Path, global_ids: set[str]) -> tuple[float, int, float]:
    """What a plain script does: open, one single-process geom.iterator over the elements.

    Returns ``(wall s, shapes, CPU s)``.
    """
    import ifcopenshell
    import ifcopenshell.geom

    c = time.process_time()
    t = time.perf_counter()
    f = ifcopenshell.open(str(path))
    elements = [f.by_guid(g) for g in sorted(global_ids)]
    s = ifcopenshell.geom.settings()
    s.set("use-world-coords", True)
    it = ifcopenshell.geom.iterator(s, f, 1, include=elements)
    n = 0
    if it.initialize():
        while True:
            shape = it.get()
            np.frombuffer(shape.geometry.verts_buffer, dtype=np.float64)
            n += 1
            if not it.next():
                break
    return time.perf_counter() - t, n, time.process_time() - c


def ours_pass(
    path: Path, processes: int = 2, kernel: str | None = None, cull_openings: bool = True
) -> tuple[float, dict]:
    """The product's way: :func:`load_model` then both silhouette modes.  Returns ``(wall s, info)``."""
    c = time.process_time()
    t = time.perf_counter()
    m = load_model(
        path, classes=["IfcElement"], processes=processes, kernel=kernel, cull_openings=cull_openings
    )
    t_load = time.perf_counter() - t
    sc = scene_for(m, prefer_wall=False)
    so = silhouettes(sc)
    se = silhouettes(sc, eye_for(sc))
    total = time.perf_counter() - t
    ts = m.timings_s
    return total, {
        "cpu_total": time.process_time() - c + ts.get("workers_cpu_total", 0.0),
        "load": t_load,
        "silhouettes": total - t_load,
        "timings": ts,
        "model": m,
        "sets": (so, se),
        "ids": {e.info.global_id for e in m.elements},
    }


def compare_geometry(fast: dict, ref: dict) -> dict:
    """Meshes and outlines of the default (fast) load against the ordinary per-element pass."""
    em = {e.info.global_id: e for e in ref["model"].elements}
    bbox, area = 0.0, 0.0
    for e in fast["model"].elements:
        r = em[e.info.global_id]
        bbox = max(
            bbox,
            float(np.abs(e.vertices_m.min(axis=0) - r.vertices_m.min(axis=0)).max()),
            float(np.abs(e.vertices_m.max(axis=0) - r.vertices_m.max(axis=0)).max()),
        )

        def surface(m):
            t = m.vertices_m[m.faces]
            return 0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum()

        area = max(area, abs(surface(e) - surface(r)) / max(surface(r), 1e-12))
    dist = []
    for sf, sr in zip(fast["sets"], ref["sets"], strict=True):
        by = sr.by_global_id()
        dist.append(max((outline_distance_mm(o, by[o.global_id]) for o in sf.outlines), default=0.0))
    same = {e.info.global_id for e in fast["model"].elements} == set(em)
    return {"bbox_mm": bbox * 1e3, "area_rel": area, "outline_mm": dist, "same_elements": same}


def bench_duplex(repeat: int) -> bool | None:
    path = SHARED_IFC / "Duplex_A_20110907.ifc"
    print("\n[2] Duplex_A: load + silhouettes (ours, 2 processes) vs a plain single-process iterator pass")
    if not path.is_file():
        print(f"  (missing {path})")
        return None
    print(f"  {load_avg()} at start")
    t_cold, info = ours_pass(path)  # the first call also starts the forkserver
    print(f"  first (cold) run of ours, forkserver start included: {t_cold:.2f} s")
    ids = info["ids"]
    plain, plain_cpu, ours, ours1, parts = [], [], [], [], []
    for _ in range(repeat):  # interleaved, so a change in the machine's load hits all alike
        t, n, c = plain_iterator_pass(path, ids)
        plain.append(t)
        plain_cpu.append(c)
        t, p = ours_pass(path)
        ours.append(t)
        parts.append(p)
        t, _ = ours_pass(path, processes=1)
        ours1.append(t)
    ratio = med(ours) / med(plain)
    print(f"  same {len(ids)} elements (IfcElement minus openings; plain iterator gave {n} shapes)")
    print(
        f"  plain ifcopenshell.geom.iterator, 1 process, default kernel : median {med(plain):.2f} s  {[round(x, 2) for x in plain]}"
    )
    print(
        f"  ours: load (2 processes) + silhouettes ortho & observer:       median {med(ours):.2f} s  "
        f"{[round(x, 2) for x in ours]}  (load {med([p['load'] for p in parts]):.2f} s, "
        f"silhouettes {med([p['silhouettes'] for p in parts]):.2f} s, "
        f"outlines {tuple(len(s.outlines) for s in parts[-1]['sets'])})"
    )
    print(
        f"  ours with 1 process:                                          median {med(ours1):.2f} s  "
        f"{[round(x, 2) for x in ours1]}  (ratio {med(ours1) / med(plain):.2f})"
    )
    print(f"  ratio ours / plain = {ratio:.2f}  (target < 0.5: {'PASS' if ratio < 0.5 else 'FAIL'})")
    ts = [p["timings"] for p in parts]

    def tm(key):
        return med([t.get(key, 0.0) for t in ts])

    print(
        f"  where ours goes (medians, wall s; passes summed over both processes): open {tm('open'):.2f}, "
        f"metadata {tm('metadata_cpu'):.2f} CPU, worker file parse {tm('pass_open'):.2f}, "
        f"first pass without openings (CGAL) {tm('pass_first'):.2f}, openings' boxes {tm('pass_openings'):.2f}, "
        f"openings subtracted from straight extrusions (manifold) {tm('pass_booleans'):.2f}, "
        f"ordinary pass for the rest (hybrid) {tm('pass_ordinary'):.2f}; "
        f"scene + silhouettes {med([p['silhouettes'] for p in parts]):.2f}"
    )
    print(
        f"  CPU: plain {med(plain_cpu):.2f} s, ours {med([p['cpu_total'] for p in parts]):.2f} s in both processes "
        f"(ratio {med([p['cpu_total'] for p in parts]) / med(plain_cpu):.2f})"
    )
    # the geometry the fast passes give, against the ordinary pass of every element
    _, ref = ours_pass(path, processes=1, cull_openings=False)
    cmp = compare_geometry(parts[-1], ref)
    print(
        f"  against the ordinary pass over every element (cull_openings=False): same elements "
        f"{cmp['same_elements']}, mesh bbox max diff {cmp['bbox_mm']:.4f} mm, surface area max diff "
        f"{cmp['area_rel'] * 100:.4f} %, outline distance max ortho {cmp['outline_mm'][0]:.2f} mm / "
        f"observer {cmp['outline_mm'][1]:.2f} mm (raster cell 2 mm)"
    )
    print(f"  {load_avg()} at end")
    return ratio < 0.5


# --- 3. the live path ------------------------------------------------------------------------


def _cylinder(p0, p1, r, n=32):
    p0, p1 = np.asarray(p0, float), np.asarray(p1, float)
    axis = (p1 - p0) / np.linalg.norm(p1 - p0)
    ref = np.array([0, 0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0, 0])
    u = np.cross(axis, ref)
    u /= np.linalg.norm(u)
    w = np.cross(axis, u)
    a = np.linspace(0, 2 * np.pi, n, endpoint=False)
    ring = np.cos(a)[:, None] * u + np.sin(a)[:, None] * w
    v = np.vstack([p0 + r * ring, p1 + r * ring, [p0, p1]])
    i = np.arange(n)
    j = (i + 1) % n
    side = np.vstack([np.stack([i, j, n + j], 1), np.stack([i, n + j, n + i], 1)])
    caps = np.vstack(
        [np.stack([np.full(n, 2 * n), j, i], 1), np.stack([np.full(n, 2 * n + 1), n + i, n + j], 1)]
    )
    return v, np.vstack([side, caps])


def _elbow(center, r_bend, r, start_dir, end_dir, n=32, m=16):
    """A closed 90 degree bend around ``center``: it leaves along ``start_dir``'s path end and
    turns into ``end_dir`` (the path starts at ``center - r_bend * end_dir``)."""
    c = np.asarray(center, float)
    a, b = np.asarray(start_dir, float), np.asarray(end_dir, float)
    ang = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rings = []
    for k in range(m + 1):
        t = k / m * np.pi / 2
        radial = np.sin(t) * a - np.cos(t) * b  # centre -> path
        tangent = np.cos(t) * a + np.sin(t) * b
        w = np.cross(tangent, radial)
        rings.append(c + r_bend * radial + r * (np.cos(ang)[:, None] * radial + np.sin(ang)[:, None] * w))
    v = np.vstack([*rings, rings[0].mean(axis=0, keepdims=True), rings[-1].mean(axis=0, keepdims=True)])
    i = np.arange(n)
    j = (i + 1) % n
    faces = []
    for k in range(m):
        faces += [
            np.stack([i + k * n, j + k * n, j + (k + 1) * n], 1),
            np.stack([i + k * n, j + (k + 1) * n, i + (k + 1) * n], 1),
        ]
    c0, c1 = len(v) - 2, len(v) - 1
    faces += [np.stack([np.full(n, c0), j, i], 1), np.stack([np.full(n, c1), m * n + i, m * n + j], 1)]
    f = np.vstack(faces)
    t3 = v[f]
    if np.einsum("ij,ij->i", t3[:, 0], np.cross(t3[:, 1], t3[:, 2])).sum() < 0:
        f = f[:, ::-1]  # make it outward-facing
    return v, f


def mep_scene_100k(seed: int = 0) -> list[ElementMesh]:
    """A dense services wall: ~100k triangles of pipes and bends behind a 4 x 2.7 m wall (world m).

    The wall plane is world y = 0 (room at y < 0), like the demo; depths 50..600 mm.
    """
    rng = np.random.default_rng(seed)
    meshes, tris, k = [], 0, 0
    while tris < 100_000:
        y = rng.uniform(0.05, 0.6)
        z0, z1 = sorted(rng.uniform(0.1, 2.6, 2))
        x0, x1 = sorted(rng.uniform(0.1, 3.9, 2))
        r = rng.uniform(0.008, 0.05)
        rb = 2.5 * r
        parts = [
            _cylinder((x0, y, z0), (x1 - rb, y, z0), r),
            _elbow((x1 - rb, y, z0 + rb), rb, r, (1, 0, 0), (0, 0, 1)),
            _cylinder((x1, y, z0 + rb), (x1, y, max(z1, z0 + 2 * rb)), r),
        ]
        for v, f in parts:
            meshes.append(ElementMesh(ElementInfo(f"mep{k}", "IfcPipeSegment", f"mep{k}"), v, f))
            tris += len(f)
            k += 1
    return meshes


def duplex_x4() -> list[ElementMesh] | None:
    path = SHARED_IFC / "Duplex_A_20110907.ifc"
    if not path.is_file():
        return None
    m = load_model(path, classes=["IfcElement"], processes=2)
    b = m.bounds_m()
    out = []
    for k in range(4):
        off = np.array([(b[1, 0] - b[0, 0] + 1.0) * (k % 2), 0.0, (b[1, 2] - b[0, 2] + 1.0) * (k // 2)])
        for e in m.elements:
            info = ElementInfo(f"{e.info.global_id}-{k}", e.info.ifc_class, e.info.name)
            out.append(ElementMesh(info, e.vertices_m + off, e.faces))
    return out


def bench_live(frames: int) -> bool:
    print("\n[3] live: observer-dependent outline of ~100k triangles, moving eye, 1920x1080 projector pixels")
    print(f"  {load_avg()} at start")
    cases = [("MEP services wall (synthetic)", mep_scene_100k())]
    dx = duplex_x4()
    if dx is not None:
        cases.append(("Duplex_A x 4 (real geometry, furniture)", dx))
    proj = Intrinsics.from_throw_ratio(1920, 1080, 1.2)
    all_ok = True
    for name, meshes in cases:
        allv = np.vstack([m.vertices_m for m in meshes])
        lo, hi = allv.min(axis=0), allv.max(axis=0)
        frame = WallFrame.vertical(np.array([lo[0], min(lo[1], 0.0), lo[2]]), (0.0, -1.0))
        sc = WallScene.build(meshes, frame)
        w_mm, h_mm = (hi[0] - lo[0]) * 1000.0, (hi[2] - lo[2]) * 1000.0
        # worst case: the projector shows the whole model (every edge is in view)
        dist = max(w_mm * proj.fx / proj.width, h_mm * proj.fy / proj.height) * 1.05
        pose = look_at([w_mm / 2, h_mm / 2, dist], [w_mm / 2, h_mm / 2, 0.0])
        projector_from_wall = static_projector_from_wall(proj, invert_rigid(pose))
        r = OutlineRenderer(sc)
        canvas = np.zeros((1080, 1920, 3), np.uint8)
        eyes = [
            np.array([w_mm / 2 + 0.3 * w_mm * np.cos(a), h_mm / 2 + 0.3 * h_mm * np.sin(a), 1500.0])
            for a in np.linspace(0, 2 * np.pi, frames, endpoint=False)
        ]
        r.segments_px(projector_from_wall, eyes[0], (1920, 1080))  # warm-up
        seg_t, seg_cpu, nseg = [], [], []
        for e in eyes:
            c0, t0 = time.process_time(), time.perf_counter()
            segs, _ = r.segments_px(projector_from_wall, e, (1920, 1080))
            seg_t.append(time.perf_counter() - t0)
            seg_cpu.append(time.process_time() - c0)
            nseg.append(len(segs))
        draw_t, draw_cpu = [], []
        for e in eyes:
            canvas[:] = 0
            c0, t0 = time.process_time(), time.perf_counter()
            r.draw(canvas, projector_from_wall, e, thickness_px=2)
            draw_t.append(time.perf_counter() - t0)
            draw_cpu.append(time.process_time() - c0)
        upd = 1.0 / med(draw_t)
        upd_cpu = 1.0 / max(med(draw_cpu), 1e-6)
        ok = upd >= 60.0
        all_ok &= ok
        print(
            f"  {name}: {sc.triangle_count} triangles, {r.edge_count} candidate edges, "
            f"~{med(nseg):.0f} outline segments per eye"
        )
        print(
            f"      outline recompute (segments in projector px): median {med(seg_t) * 1e3:.1f} ms = "
            f"{1 / med(seg_t):.0f} updates/s (CPU {med(seg_cpu) * 1e3:.1f} ms)"
        )
        print(
            f"      recompute + draw into 1920x1080 (2 px lines):  median {med(draw_t) * 1e3:.1f} ms = {upd:.0f} updates/s "
            f"(p90 {np.percentile(draw_t, 90) * 1e3:.1f} ms); CPU {med(draw_cpu) * 1e3:.1f} ms = {upd_cpu:.0f} updates/s "
            f"of one core  target >= 60 (wall clock): {'PASS' if ok else 'FAIL'}"
        )
        t_poly = []
        for e in eyes[:: max(1, frames // 5)]:
            t0 = time.perf_counter()
            silhouettes(sc, e)
            t_poly.append(time.perf_counter() - t0)
        print(
            f"      (styled-overlay path, polygon outlines per element in wall mm: median {med(t_poly) * 1e3:.0f} ms)"
        )
    print(f"  {load_avg()} at end")
    return all_ok


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeat", type=int, default=5, help="runs per measurement (medians)")
    ap.add_argument("--frames", type=int, default=120, help="eye positions in the live benchmark")
    ap.add_argument("--skip-models", action="store_true", help="skip section 1")
    ap.add_argument("--skip-duplex", action="store_true", help="skip section 2")
    ap.add_argument("--skip-live", action="store_true", help="skip section 3")
    args = ap.parse_args(argv)
    print(f"bench_ifc: {os.cpu_count()} CPUs, {load_avg()}")
    results = {}
    if not args.skip_models:
        results["models"] = bench_models(max(1, min(args.repeat, 3)))
    if not args.skip_duplex:
        results["duplex"] = bench_duplex(args.repeat)
    if not args.skip_live:
        results["live"] = bench_live(args.frames)
    print(
        "\nsummary:",
        ", ".join(f"{k} {'PASS' if v else ('n/a' if v is None else 'FAIL')}" for k, v in results.items()),
    )
    print(f"reproduce: .venv/bin/python bench/bench_ifc.py --repeat {args.repeat} --frames {args.frames}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
