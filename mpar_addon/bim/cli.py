"""Command line for BIM models on the wall.

::

    python -m mpar_addon.bim.cli info FILE.ifc [--classes C ...] [--systems S ...] [--json]
    python -m mpar_addon.bim.cli silhouettes FILE.ifc [wall] [--eye X Y Z] --out OUT.json [--overlay O.json]
    python -m mpar_addon.bim.cli preview FILE.ifc [wall] [--layout L.json] [--eye X Y Z] [--out-dir DIR]
    python -m mpar_addon.bim.cli record FILE.ifc --start X Y Z --end X Y Z --diameter-mm D --confidence C

The wall (``[wall]``): ``--wall GLOBALID_OR_NAME`` picks an ``IfcWall`` of the file;
``--wall-origin X Y Z --wall-normal X Y Z [--wall-x X Y Z]`` gives one explicitly (world metres,
normal into the room); without either, a file with exactly one ``IfcWall`` uses it, any other
gets a vertical plane just in front of the model (facing world -Y).  ``--eye`` is in wall mm.

Errors in the input (not IFC, truncated, unknown schema, unknown wall or class) print one line
on stderr and exit with code 2.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

from ..errors import IfcError, MparError
from ..fileio import atomic_write_image, atomic_write_json
from ..overlay import overlay_to_dict
from ..tags import load_layout
from ..wall import WallFrame
from .model import IfcModel, load_model
from .overlay import BimOverlayProvider, BimStyle, default_eye_mm, preview_bounds_mm, render_preview
from .projection import check_eye
from .wall_face import auto_wall_frame, wall_face
from .wall_scene import WallScene

__all__ = ["main", "build_scene"]


def _progress_printer(enabled: bool):
    if not enabled:
        return None
    tty = sys.stderr.isatty()
    state = {"last": -1.0}

    def progress(done: int, total: int) -> None:
        now = time.perf_counter()
        if tty:
            if done == total or now - state["last"] > 0.1:
                sys.stderr.write(f"\rgeometry {done}/{total}")
                if done == total:
                    sys.stderr.write("\n")
                sys.stderr.flush()
                state["last"] = now
        elif done == total and total:
            sys.stderr.write(f"geometry {done}/{total}\n")

    return progress


def _load(args) -> IfcModel:
    return load_model(
        args.file,
        classes=args.classes,
        systems=args.systems,
        processes=args.processes,
        progress=_progress_printer(not args.quiet),
        kernel=args.kernel,
        cull_openings=not args.all_openings,
    )


def build_scene(model: IfcModel, args) -> tuple[WallScene, str]:
    """The wall scene for the CLI's wall options; returns it and a one-line description."""
    window = tuple(args.window) if args.window else None
    if args.wall:
        face = wall_face(model, args.wall, args.wall_side)
        desc = (
            f"wall {face.name or ''} {face.global_id}: {face.length_mm:.0f} x {face.height_mm:.0f} mm, "
            f"{face.thickness_mm:.0f} mm thick, room on its local {face.side} side"
        )
        return WallScene.build(model, face, window), desc
    if args.wall_origin or args.wall_normal:
        if not (args.wall_origin and args.wall_normal):
            raise IfcError("an explicit wall needs both --wall-origin and --wall-normal")
        normal = np.array(args.wall_normal, dtype=float)
        if args.wall_x:
            frame = WallFrame(np.array(args.wall_origin), np.array(args.wall_x), normal)
        else:
            frame = WallFrame.vertical(np.array(args.wall_origin), normal[:2])
        scene = WallScene.build(model, frame, window)
        if window is None:
            scene.window_mm = scene.extent_mm(scene.depth_max_mm > 0)
        return scene, f"explicit wall at {args.wall_origin} m, normal {args.wall_normal}"
    walls = model.file.by_type("IfcWall") if model.file is not None else []
    if len(walls) == 1:
        args.wall = walls[0].GlobalId
        return build_scene(model, args)
    frame, auto_window = auto_wall_frame(model)
    return WallScene.build(
        model, frame, window or auto_window
    ), "automatic wall plane in front of the model (-Y side)"


def _cmd_info(args) -> int:
    model = _load(args)
    if args.json:
        print(json.dumps(model.summary(), indent=2))
        return 0
    print(f"{model.path.name}: {model.schema}, length unit {model.length_unit} ({model.unit_scale_m:g} m)")
    print(f"kernel {model.kernel}, {model.processes} process(es), {model.timings_s['total']:.2f} s")
    print(f"{len(model.elements)} elements, {model.triangle_count} triangles, {len(model.skipped)} skipped")
    for cls, c in model.counts.items():
        extra = "".join(f", {k} {c[k]}" for k in ("filtered", "never") if c[k])
        print(
            f"  {cls:28s} by_type {c['by_type']:4d}  loaded {c['loaded']:4d}  skipped {c['skipped']:4d}{extra}"
        )
    for s in model.skipped:
        print(f"  skipped {s.ifc_class} {s.global_id} {s.name or ''}: {s.reason}")
    for n in model.notes:
        print(f"  note: {n}")
    if args.verbose:
        for e in model.elements:
            i = e.info
            systems = ", ".join(x.label for x in i.systems) or "-"
            print(
                f"  {i.ifc_class:24s} {i.global_id} {i.name or '':24s} kind={i.kind} type={i.type_name or '-'} "
                f"systems={systems} material={i.material or '-'} size={i.nominal_size_label() or '-'}"
            )
    return 0


def _eye(args, scene: WallScene) -> np.ndarray:
    if args.eye is not None:
        return check_eye(args.eye)
    window = scene.window_mm or scene.extent_mm() or (0.0, 0.0, 1000.0, 1000.0)
    return default_eye_mm(window)


def _cmd_silhouettes(args) -> int:
    model = _load(args)
    scene, desc = build_scene(model, args)
    provider = BimOverlayProvider(scene, _style(args), args.resolution_mm, max_depth_mm=args.max_depth_mm)
    eye = None if args.orthographic else _eye(args, scene)
    sil = provider.silhouettes_for(eye)
    data = {
        "file": str(model.path),
        "wall": desc,
        "wall_frame": scene.wall.to_dict(),
        **sil.to_dict(),
        "skipped": [s.to_dict() for s in model.skipped],
    }
    atomic_write_json(args.out, data)
    if args.overlay:
        atomic_write_json(args.overlay, overlay_to_dict(provider.overlay_for(eye)))
    if not args.quiet:
        print(f"{desc}")
        print(
            f"{sil.mode}: {len(sil.outlines)} outlines, {len(sil.excluded)} excluded, {sil.elapsed_ms:.1f} ms -> {args.out}"
        )
    return 0


def _style(args) -> BimStyle:
    return BimStyle(color_by=args.color_by, near_depth_mm=args.near_depth_mm, labels=not args.no_labels)


def _cmd_preview(args) -> int:
    model = _load(args)
    scene, desc = build_scene(model, args)
    layout = load_layout(args.layout) if args.layout else None
    provider = BimOverlayProvider(scene, _style(args), args.resolution_mm, max_depth_mm=args.max_depth_mm)
    eye = _eye(args, scene)
    out_dir = Path(args.out_dir)
    stem = model.path.stem
    images = []
    modes = (("orthographic", None), ("observer", eye))
    overlays = [provider.overlay_for(e) for _, e in modes]
    bounds = preview_bounds_mm(overlays, scene.window_mm, layout, eye)  # one framing for both
    for (mode, e), overlay in zip(modes, overlays, strict=True):
        title = f"{model.path.name}: {'observer-independent (orthographic)' if e is None else 'observer-dependent (eq. 4)'}"
        img, _ = render_preview(overlay, scene.window_mm, layout, e, args.width_px, title, bounds)
        path = out_dir / f"{stem}_{mode}.png"
        atomic_write_image(path, img)
        images.append(img)
        if not args.quiet:
            print(f"{mode}: {path}")
    h = max(i.shape[0] for i in images)
    padded = [np.pad(i, ((0, h - i.shape[0]), (0, 8), (0, 0))) for i in images]
    both = out_dir / f"{stem}_both.png"
    atomic_write_image(both, np.hstack(padded))
    if not args.quiet:
        print(f"{desc}\nboth modes side by side: {both}")
    return 0


def _cmd_record(args) -> int:
    from .writeback import Detection, record_detection

    start, end = np.array(args.start, float), np.array(args.end, float)
    if args.frame == "wall":
        model = load_model(args.file, classes=args.classes, processes=1, kernel=args.kernel)
        if not args.wall:
            raise IfcError("--frame wall needs --wall (the IfcWall whose frame the points are in)")
        frame = wall_face(model, args.wall, args.wall_side).frame
        start, end = frame.to_world_m(np.vstack([start, end]))
    det = Detection(
        tuple(start),
        tuple(end),
        args.diameter_mm,
        args.confidence,
        args.source,
        args.time,
        args.name,
        args.system,
    )
    gid = record_detection(args.file, det, args.out)
    print(f"recorded {args.name} {gid} in {args.out or args.file}")
    return 0


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="python -m mpar_addon.bim.cli", description="BIM models on the wall")
    sub = ap.add_subparsers(dest="command", required=True)

    def common(p, wall: bool = True):
        p.add_argument("file", type=Path, help="IFC file (IFC2X3, IFC4)")
        p.add_argument(
            "--classes",
            nargs="+",
            help="IFC classes to load (default: flow segments, fittings, terminals, proxies)",
        )
        p.add_argument(
            "--systems", nargs="+", help="keep only elements of these systems (name, GlobalId or type)"
        )
        p.add_argument(
            "--processes",
            type=int,
            default=2,
            help="processes meshing geometry, this one included (default 2)",
        )
        p.add_argument(
            "--kernel", default=None, help="ifcopenshell geometry library (default hybrid CGAL/OpenCASCADE)"
        )
        p.add_argument(
            "--all-openings",
            action="store_true",
            help="mesh every element the ordinary way (default: skip openings that miss their element, "
            "subtract those of straight extrusions with the manifold kernel)",
        )
        p.add_argument("--quiet", action="store_true", help="no progress or summary output")
        if wall:
            p.add_argument("--wall", help="GlobalId or name of the IfcWall to project on")
            p.add_argument(
                "--wall-side", default="auto", choices=["auto", "-y", "+y"], help="room side of the wall"
            )
            p.add_argument(
                "--wall-origin",
                nargs=3,
                type=float,
                metavar=("X", "Y", "Z"),
                help="explicit wall: a point on the face, world m",
            )
            p.add_argument(
                "--wall-normal",
                nargs=3,
                type=float,
                metavar=("X", "Y", "Z"),
                help="explicit wall: face normal into the room",
            )
            p.add_argument(
                "--wall-x",
                nargs=3,
                type=float,
                metavar=("X", "Y", "Z"),
                help="explicit wall: in-plane x axis (default horizontal)",
            )
            p.add_argument(
                "--window",
                nargs=4,
                type=float,
                metavar=("X0", "Y0", "X1", "Y1"),
                help="wall area to keep, wall mm",
            )
            p.add_argument(
                "--resolution-mm", type=float, default=2.0, help="raster cell of non-convex outlines"
            )
            p.add_argument(
                "--max-depth-mm", type=float, default=None, help="leave out elements deeper than this"
            )
            p.add_argument("--color-by", choices=["system", "class"], default="system")
            p.add_argument(
                "--near-depth-mm",
                type=float,
                default=100.0,
                help="solid outline up to this depth, dashed beyond",
            )
            p.add_argument("--no-labels", action="store_true")

    p = sub.add_parser("info", help="load a model and list what was loaded and skipped")
    common(p, wall=False)
    p.add_argument("--json", action="store_true", help="machine-readable summary")
    p.add_argument("-v", "--verbose", action="store_true", help="one line per element")
    p.set_defaults(func=_cmd_info)

    p = sub.add_parser("silhouettes", help="per-element outlines on the wall (JSON)")
    common(p)
    p.add_argument(
        "--eye",
        nargs=3,
        type=float,
        metavar=("X", "Y", "Z"),
        help="observer's eye, wall mm (default: 1.5 m in front)",
    )
    p.add_argument("--orthographic", action="store_true", help="observer-independent outlines")
    p.add_argument("--out", type=Path, required=True, help="silhouettes JSON")
    p.add_argument("--overlay", type=Path, help="also write the styled overlay (mpar_addon.overlay JSON)")
    p.set_defaults(func=_cmd_silhouettes)

    p = sub.add_parser("preview", help="PNGs of the wall overlay in both observer modes")
    common(p)
    p.add_argument("--layout", type=Path, help="tag layout JSON to draw the tags")
    p.add_argument("--eye", nargs=3, type=float, metavar=("X", "Y", "Z"), help="observer's eye, wall mm")
    p.add_argument("--out-dir", type=Path, default=Path("out/ifc_preview"))
    p.add_argument("--width-px", type=int, default=1600)
    p.set_defaults(func=_cmd_preview)

    p = sub.add_parser("record", help="write a detected pipe into the model (atomic save)")
    common(p, wall=False)
    p.add_argument("--start", nargs=3, type=float, required=True, metavar=("X", "Y", "Z"))
    p.add_argument("--end", nargs=3, type=float, required=True, metavar=("X", "Y", "Z"))
    p.add_argument(
        "--frame", choices=["world", "wall"], default="world", help="world m, or wall mm of --wall"
    )
    p.add_argument("--wall", help="IfcWall whose frame --frame wall refers to")
    p.add_argument("--wall-side", default="auto", choices=["auto", "-y", "+y"])
    p.add_argument("--diameter-mm", type=float, required=True)
    p.add_argument("--confidence", type=float, required=True)
    p.add_argument("--source", default="RF scanner")
    p.add_argument("--time", default=None, help="ISO 8601 (default now, UTC)")
    p.add_argument("--name", default="Detected pipe")
    p.add_argument("--system", default=None, help="existing system to join")
    p.add_argument("--out", type=Path, default=None, help="output file (default: in place)")
    p.set_defaults(func=_cmd_record)
    return ap


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except MparError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
