"""Camera calibration from views of a tag board, saved with the rig.

The rig camera's intrinsics are what turn a tag's four corners into a pose (the scanner tag of
:mod:`mpar_addon.rf.sensor`, the pose-constrained wall registration of the session).  Calibrate
once per camera and lens setting: print a board of tag36h11 tags (:func:`render_board`, or use the
wall's own layout), photograph it with the rig camera from 10-20 directions (tilted 20-50 degrees
about different axes, filling different parts of the frame), then::

    python -m mpar_addon.calibrate shots/*.png --grid 5x3 --pitch-mm 50 --size-mm 36 --rig rig.json

Every tag of the board seen in a view gives four correspondences (board mm, z = 0 -> pixels);
``cv2.calibrateCamera`` fits the pinhole model and the distortion (``k1, k2`` by default).  The
result -- :class:`~mpar_addon.rig.Intrinsics` plus ``camera_distortion`` ``[k1, k2, p1, p2, k3]``
and a ``camera_calibration`` report -- is merged into the rig JSON (other keys kept; a new file
starts from :meth:`~mpar_addon.rig.RigModel.default`) and written atomically.

The projector (``python -m mpar_addon.calibrate projector``): its intrinsics and where it sits
on the rig, by self-calibration (:mod:`mpar_addon.selfcal`) from a recording of the rig moving in
front of the tagged wall while the projector showed the session's markers in their fixed places
(``session.adaptive_markers: false``), or from a views file the session saved::

    python -m mpar_addon.calibrate projector --recording camera_frames/ --scene scene.json --save
    python -m mpar_addon.calibrate projector --views views.json --scene scene.json

``--recording`` is a folder of camera frames (in name order) or a video file; with ``--save``
the calibration goes into the scene's ``rig`` block as ``projector_calibration`` (other keys
kept).  Too little motion: one line naming the motion that is missing, exit status 2.

Conventions: OpenCV pixels (integers at pixel centres), board frame = the layout's wall mm
(x right, y up, z out of the board).
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import sys
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, MparError
from .fileio import atomic_write_json
from .rig import Intrinsics, RigModel
from .tags import TagLayout, load_layout, tag_image

__all__ = [
    "CalibrationResult",
    "ViewCorrespondences",
    "board_correspondences",
    "calibrate_camera",
    "calibrate_images",
    "render_board",
    "save_to_rig",
    "load_camera_calibration",
    "main",
]

DIST_MODELS = {
    # flags for cv2.calibrateCamera; 5 coefficients are always returned, fixed ones are 0
    "pinhole": cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "k1k2": cv2.CALIB_FIX_K3 | cv2.CALIB_ZERO_TANGENT_DIST,
    "full": 0,
}


@dataclass
class ViewCorrespondences:
    """One view's board points ``(N, 3)`` mm (z = 0) and image points ``(N, 2)`` px, with tag ids."""

    name: str
    object_mm: np.ndarray
    image_px: np.ndarray
    tag_ids: list[int]


@dataclass
class CalibrationResult:
    """The fitted camera: intrinsics, distortion ``(5,)``, overall and per-view rms (px)."""

    intrinsics: Intrinsics
    distortion: np.ndarray
    rms_px: float
    view_rms_px: dict[str, float]
    std_intrinsics: dict[str, float]
    model: str
    views_used: list[str] = field(default_factory=list)
    views_rejected: dict[str, str] = field(default_factory=dict)

    def report(self) -> dict:
        k = self.intrinsics
        return {
            "rms_px": round(self.rms_px, 4),
            "model": self.model,
            "views": len(self.views_used),
            "view_rms_px": {n: round(v, 4) for n, v in self.view_rms_px.items()},
            "std": {n: round(v, 4) for n, v in self.std_intrinsics.items()},
            "rejected": self.views_rejected,
            "fx": k.fx,
            "fy": k.fy,
            "cx": k.cx,
            "cy": k.cy,
        }


def render_board(
    layout: TagLayout, px_per_mm: float = 4.0, margin_mm: float = 20.0
) -> tuple[np.ndarray, np.ndarray]:
    """A printable grey image of ``layout`` (white paper, tags upright) and ``board_mm_from_px``.

    Returns ``(image (H, W) uint8, 3x3 homography board mm (y up) <- image px)``.  Print at
    ``px_per_mm`` (e.g. 4 px/mm = 101.6 dpi) and check a tag's size with a ruler.
    """
    if not layout.tags:
        raise ConfigError("the board layout has no tags")
    corners = layout.all_corners_mm()
    lo, hi = corners.min(axis=0) - margin_mm, corners.max(axis=0) + margin_mm
    w = int(math.ceil((hi[0] - lo[0]) * px_per_mm))
    h = int(math.ceil((hi[1] - lo[1]) * px_per_mm))
    img = np.full((h, w), 255, np.uint8)
    s = px_per_mm
    # image px (x right, y down; integer = pixel centre) <-> board mm (y up)
    board_from_px = np.array([[1 / s, 0.0, lo[0] + 0.5 / s], [0.0, -1 / s, hi[1] - 0.5 / s], [0.0, 0.0, 1.0]])
    px_from_board = np.linalg.inv(board_from_px)
    cell_px = 16
    centres = np.array(
        [[1 / cell_px, 0, 0.5 / cell_px], [0, 1 / cell_px, 0.5 / cell_px], [0, 0, 1.0]]
    )  # cell px -> cells
    for t in layout.tags:
        cells = tag_image(t.id, cell_px=cell_px, quiet_cells=0)
        c = px_from_board[:2, :2] @ t.corners_mm().T + px_from_board[:2, 2:3]
        x0, y0 = (max(0, int(v) - 2) for v in np.floor(c.min(axis=1)))
        x1, y1 = min(w, int(np.ceil(c[0].max())) + 3), min(h, int(np.ceil(c[1].max())) + 3)
        shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
        roi = img[y0:y1, x0:x1]
        cv2.warpPerspective(
            cells, shift @ px_from_board @ t.wall_from_cells() @ centres, (x1 - x0, y1 - y0), roi,
            cv2.INTER_NEAREST, cv2.BORDER_TRANSPARENT,
        )  # fmt: skip
    return img, board_from_px


def board_correspondences(
    layout: TagLayout, ids: np.ndarray, corners_px: np.ndarray, name: str = ""
) -> ViewCorrespondences:
    """Match detected tags (``ids`` ``(N,)``, ``corners_px`` ``(N, 4, 2)``) with the board layout.

    An id found at two places in one view (a second print of a tag in the picture) is left out
    of that view: which of the two is the board's cannot be told."""
    by_id = layout.by_id
    ids = np.asarray(ids).reshape(-1)
    twice = {i for i, n in Counter(ids.tolist()).items() if n > 1}
    obj, img, used = [], [], []
    for i, c in zip(ids, np.asarray(corners_px).reshape(-1, 4, 2), strict=True):
        t = by_id.get(int(i))
        if t is None or int(i) in twice:
            continue
        obj.append(np.hstack([t.corners_mm(), np.zeros((4, 1))]))
        img.append(c)
        used.append(int(i))
    if not used:
        return ViewCorrespondences(name, np.zeros((0, 3)), np.zeros((0, 2)), [])
    return ViewCorrespondences(name, np.vstack(obj), np.vstack(img).astype(np.float64), used)


def _detect(gray: np.ndarray, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """The board's tags in one still image: AprilTag 3 over the whole frame at full resolution
    (a board seen far or tilted has small, oblique tags), corners edge-refined as the session
    measures them."""
    from .tag_detect import CascadeDetector

    det = CascadeDetector(gamma=gamma, everywhere=True)
    try:
        dets = det.detect(gray)
    finally:
        det.close()
    return dets.ids, dets.corners


def calibrate_camera(
    views: list[ViewCorrespondences],
    image_size: tuple[int, int],
    model: str = "k1k2",
    min_views: int = 3,
    min_tags: int = 4,
    max_rel_std: float = 0.05,
    max_pp_std_px: float = 15.0,
    min_spread_deg: float = 15.0,
) -> CalibrationResult:
    """Fit intrinsics and distortion to board views (``image_size`` = ``(width, height)``).

    Views with fewer than ``min_tags`` board tags are left out.  Raises ``ConfigError`` with fewer
    than ``min_views`` usable views, when the board's directions span under ``min_spread_deg``,
    or when the focal length is uncertain by more than ``max_rel_std`` or the principal point by
    more than ``max_pp_std_px`` (views too alike: tilt the board more, about different axes).
    """
    if model not in DIST_MODELS:
        raise ConfigError(f"distortion model {model!r} is not one of {', '.join(DIST_MODELS)}")
    w, h = (int(v) for v in image_size)
    rejected = {}
    used = []
    for v in views:
        if len(v.tag_ids) < min_tags:
            rejected[v.name] = f"{len(v.tag_ids)} board tag(s) found, need {min_tags}"
        else:
            used.append(v)
    if len(used) < min_views:
        raise ConfigError(
            f"calibration needs at least {min_views} views with {min_tags}+ board tags; got {len(used)} ({len(views)} given)"
        )
    obj = [np.ascontiguousarray(v.object_mm, np.float32).reshape(-1, 1, 3) for v in used]
    img = [np.ascontiguousarray(v.image_px, np.float32).reshape(-1, 1, 2) for v in used]
    f0 = 0.8 * max(w, h)
    k0 = np.array([[f0, 0, (w - 1) / 2], [0, f0, (h - 1) / 2], [0, 0, 1.0]])
    flags = DIST_MODELS[model] | cv2.CALIB_USE_INTRINSIC_GUESS
    try:
        rms, k, dist, rvecs, tvecs, std_in, _, per_view = cv2.calibrateCameraExtended(
            obj, img, (w, h), k0, np.zeros(5), flags=flags
        )
    except cv2.error as e:
        raise ConfigError(f"calibration failed: {e.err}") from None
    std_in = np.asarray(std_in).reshape(-1)
    fx, fy, cx, cy = float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2])
    if not all(map(math.isfinite, (fx, fy, cx, cy, rms))) or fx <= 0 or fy <= 0:
        raise ConfigError("calibration did not converge (non-finite intrinsics)")
    # Views of a plane from one direction leave the focal length unobservable, and OpenCV's
    # standard deviations then understate it: check the spread of the board's normal directly.
    normals = np.array([cv2.Rodrigues(np.asarray(r, np.float64))[0][:, 2] for r in rvecs])
    spread = math.degrees(math.acos(float(np.clip(np.min(normals @ normals.T), -1.0, 1.0))))
    too_alike = (
        "the views are too alike; tilt the board 20-50 degrees about different axes and cover the frame"
    )
    if spread < min_spread_deg:
        raise ConfigError(
            f"the board's directions span only {spread:.1f} deg (need {min_spread_deg:g}): {too_alike}"
        )
    rel = max(std_in[0] / fx, std_in[1] / fy)
    pp = max(std_in[2], std_in[3])
    if not (rel <= max_rel_std and pp <= max_pp_std_px):
        raise ConfigError(f"focal length uncertain by {rel:.1%}, principal point by {pp:.1f} px: {too_alike}")
    return CalibrationResult(
        Intrinsics(fx, fy, cx, cy, w, h),
        np.asarray(dist, np.float64).reshape(-1)[:5],
        float(rms),
        {v.name: float(e) for v, e in zip(used, np.asarray(per_view).reshape(-1), strict=True)},
        {"fx": float(std_in[0]), "fy": float(std_in[1]), "cx": float(std_in[2]), "cy": float(std_in[3])},
        model,
        [v.name for v in used],
        rejected,
    )


def calibrate_images(
    images: list[str | Path],
    layout: TagLayout,
    model: str = "k1k2",
    gamma: float = 2.2,
    min_views: int = 3,
    min_tags: int = 4,
) -> CalibrationResult:
    """Detect the board in each image file and calibrate (all images must have the same size)."""
    views, size = [], None
    unreadable = {}
    for p in images:
        p = Path(p)
        gray = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            unreadable[p.name] = "cannot be read as an image"
            continue
        s = (gray.shape[1], gray.shape[0])
        if size is None:
            size = s
        elif s != size:
            raise ConfigError(
                f"{p.name} is {s[0]}x{s[1]}, the first image {size[0]}x{size[1]}: one camera mode per calibration"
            )
        ids, corners = _detect(gray, gamma)
        views.append(board_correspondences(layout, ids, corners, p.name))
    if size is None:
        raise ConfigError("no readable calibration image")
    res = calibrate_camera(views, size, model, min_views, min_tags)
    res.views_rejected.update(unreadable)
    return res


def save_to_rig(result: CalibrationResult, rig_path: str | Path) -> Path:
    """Merge the calibration into the rig JSON at ``rig_path`` (atomically; other keys kept)."""
    rig_path = Path(rig_path)
    if rig_path.exists():
        try:
            data = json.loads(rig_path.read_text(encoding="utf-8"))
        except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
            raise ConfigError(f"rig file {rig_path} is not valid JSON: {e}") from None
        if not isinstance(data, dict):
            raise ConfigError(f"rig file {rig_path} must hold a JSON object")
        target = data["rig"] if isinstance(data.get("rig"), dict) else data
    else:
        data = RigModel.default().to_dict()
        target = data
    target["camera"] = result.intrinsics.to_dict()
    target["camera_distortion"] = [float(v) for v in result.distortion]
    target["camera_calibration"] = result.report()
    if "projector" in target and "projector_from_camera3d" in target:
        RigModel.from_dict(target)  # still a valid rig
    return atomic_write_json(rig_path, data)


def load_camera_calibration(rig_path: str | Path) -> tuple[Intrinsics, np.ndarray]:
    """``(intrinsics, distortion (5,))`` from a rig JSON (distortion zeros if none was saved)."""
    try:
        data = json.loads(Path(rig_path).read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"rig file not found: {rig_path}") from None
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ConfigError(f"rig file {rig_path} is not valid JSON: {e}") from None
    d = data.get("rig", data) if isinstance(data, dict) else None
    if not isinstance(d, dict) or "camera" not in d:
        raise ConfigError(f"rig file {rig_path} has no 'camera'")
    dist = np.asarray(d.get("camera_distortion", [0.0] * 5), np.float64).reshape(-1)
    if dist.shape != (5,) or not np.all(np.isfinite(dist)):
        raise ConfigError(f"rig file {rig_path}: camera_distortion must be 5 finite numbers")
    return Intrinsics.from_dict(d["camera"]), dist


def _board_from_args(args) -> TagLayout:
    if args.layout:
        return load_layout(args.layout)
    if not args.grid:
        raise ConfigError("give the board: --layout FILE, or --grid COLSxROWS with --pitch-mm and --size-mm")
    try:
        cols, rows = (int(v) for v in args.grid.lower().split("x"))
    except ValueError:
        raise ConfigError(f"--grid {args.grid!r} is not COLSxROWS (e.g. 6x4)") from None
    if args.pitch_mm is None or args.size_mm is None:
        raise ConfigError("--grid needs --pitch-mm and --size-mm")
    if not (0 < args.size_mm < args.pitch_mm):
        raise ConfigError("--size-mm must be positive and smaller than --pitch-mm")
    return TagLayout.grid(cols, rows, args.pitch_mm, args.size_mm, first_id=args.first_id)


def _recorded_frames(path: Path, fps: float):
    """``(image, timestamp_s)`` of a folder of images (name order) or a video file."""
    import re

    if path.is_dir():
        exts = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
        files = [p for p in path.iterdir() if p.suffix.lower() in exts]
        files.sort(key=lambda p: [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", p.name)])
        if not files:
            raise ConfigError(f"recording {path}: no images in the folder")
        for k, f in enumerate(files):
            img = cv2.imread(str(f), cv2.IMREAD_COLOR)
            if img is None:
                raise ConfigError(f"recording {path}: {f.name} cannot be read as an image")
            yield img, k / fps
        return
    if not path.is_file():
        raise ConfigError(f"recording not found: {path}")
    cap = cv2.VideoCapture(str(path))
    if not cap.isOpened():
        raise ConfigError(f"recording {path}: not a folder of images or a readable video file")
    k = 0
    try:
        while True:
            ok, img = cap.read()
            if not ok:
                break
            yield img, k / fps
            k += 1
    finally:
        cap.release()
    if k == 0:
        raise ConfigError(f"recording {path}: no frame could be read")


def projector_main(argv: list[str]) -> int:
    """``python -m mpar_addon.calibrate projector``: see the module docstring."""
    ap = argparse.ArgumentParser(
        prog="python -m mpar_addon.calibrate projector",
        description="Calibrate the projector (intrinsics and its pose on the rig) from a recording of ordinary use.",
    )
    ap.add_argument("--scene", required=True, help="the scene (tag layout, camera, projector size)")
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--recording", help="camera frames: a folder of images or a video file")
    src.add_argument("--views", help="a calibration views file saved by the session")
    ap.add_argument("--fps", type=float, default=30.0, help="the recording's frame rate")
    ap.add_argument("--save", action="store_true", help="write the calibration into the scene's rig block")
    ap.add_argument("--views-out", help="also save the views collected from the recording (JSON)")
    args = ap.parse_args(argv)
    try:
        from .scene import load_scene
        from .selfcal import calibrate_projector, load_views, save_views
        from .session import ProjectionSession

        if not (math.isfinite(args.fps) and args.fps > 0):
            raise ConfigError(f"--fps must be a positive number, got {args.fps}")
        scene = load_scene(args.scene)
        camera = scene.camera_intrinsics or (scene.rig.camera if scene.rig else None)
        if camera is None:
            raise ConfigError(
                f"{args.scene}: the projector calibration needs the camera's intrinsics (camera.intrinsics)"
            )
        if args.views:
            views, cam, size = load_views(args.views)
            if cam.size != camera.size or size != tuple(scene.projector_size):
                raise ConfigError(
                    f"{args.views}: views of a {cam.width}x{cam.height} camera and a {size[0]}x{size[1]} projector, "
                    f"the scene has {camera.width}x{camera.height} and {scene.projector_size[0]}x{scene.projector_size[1]}"
                )
        else:
            cfg = scene.session_config()
            cfg.adaptive_markers, cfg.self_calibrate, cfg.markers = False, True, "on"
            cfg.detect_every, cfg.display_latency_s, cfg.predict = 1, 0.1, False
            cfg.jump_mm = 1e5  # a recording may jump between views: every frame counts
            cfg.self_calibrate_every_s = 1e9  # solved once, below
            session = ProjectionSession(
                scene.layout,
                scene.projector_size,
                camera,
                None,
                cfg,
                camera_distortion=scene.camera_distortion,
            )
            n = 0
            for img, t in _recorded_frames(Path(args.recording), args.fps):
                if (img.shape[1], img.shape[0]) != camera.size:
                    raise ConfigError(
                        f"recording {args.recording}: frames are {img.shape[1]}x{img.shape[0]}, the scene's camera "
                        f"{camera.width}x{camera.height}"
                    )
                session.step(img, t)
                n += 1
            views = session.calibrated.selfcal.views
            print(f"{n} frames, {len(views)} distinct views with markers")
            if args.views_out:
                save_views(views, args.views_out, camera, scene.projector_size)
        res = calibrate_projector(views, camera, scene.projector_size)
        if not res.converged:
            raise ConfigError(res.message())
        print(res.message())
        if args.save:
            _save_projector_calibration(Path(args.scene), res.calibration)
            print(f"saved into {args.scene} (rig.projector_calibration)")
        return 0
    except MparError as e:
        print(f"calibrate projector: {e}", file=sys.stderr)
        return 2


def _save_projector_calibration(scene_path: Path, calibration) -> Path:
    """Put ``calibration`` into the scene file's ``rig`` block (atomically; other keys kept)."""
    from .fileio import read_json

    data = read_json(scene_path, "scene file")
    rig = data.get("rig")
    if not isinstance(rig, dict):
        rig = RigModel(
            calibration.camera, calibration.projector, calibration.projector_from_camera3d
        ).to_dict()
        data["rig"] = rig
    rig["projector_calibration"] = calibration.to_dict()
    return atomic_write_json(scene_path, data)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    if argv[:1] == ["projector"]:
        return projector_main(argv[1:])
    ap = argparse.ArgumentParser(
        prog="python -m mpar_addon.calibrate",
        description="Calibrate the rig camera from photos of a tag board and save it into the rig JSON.",
    )
    ap.add_argument("images", nargs="*", help="board photos (globs are expanded)")
    ap.add_argument("--layout", help="board layout JSON (e.g. the wall's tag layout)")
    ap.add_argument("--grid", help="board as a grid of tags: COLSxROWS, ids row by row from the bottom-left")
    ap.add_argument("--pitch-mm", type=float, help="grid: distance between tag centres")
    ap.add_argument("--size-mm", type=float, help="grid: edge of each tag's black square")
    ap.add_argument("--first-id", type=int, default=0, help="grid: id of the bottom-left tag")
    ap.add_argument("--rig", help="rig JSON to update (created from the default rig if missing)")
    ap.add_argument("--model", default="k1k2", choices=sorted(DIST_MODELS), help="distortion model")
    ap.add_argument("--gamma", type=float, default=2.2, help="the camera's encoding gamma")
    ap.add_argument("--min-views", type=int, default=3)
    ap.add_argument("--min-tags", type=int, default=4, help="fewest board tags for a view to count")
    ap.add_argument("--make-board", metavar="PNG", help="write a printable board image and exit")
    ap.add_argument("--px-per-mm", type=float, default=4.0, help="--make-board resolution")
    args = ap.parse_args(argv)
    try:
        board = _board_from_args(args)
        if args.make_board:
            from .fileio import atomic_write_image

            img, _ = render_board(board, args.px_per_mm)
            atomic_write_image(args.make_board, img)
            print(
                f"board {args.make_board}: {img.shape[1]}x{img.shape[0]} px at {args.px_per_mm:g} px/mm ({args.px_per_mm * 25.4:.1f} dpi), "
                f"{img.shape[1] / args.px_per_mm:.0f} x {img.shape[0] / args.px_per_mm:.0f} mm: print at 100 % scale on paper that large"
            )
            return 0
        files = sorted({f for pat in args.images for f in (glob.glob(pat) or [pat])})
        if not files:
            raise ConfigError("no calibration images given")
        res = calibrate_images(files, board, args.model, args.gamma, args.min_views, args.min_tags)
        k = res.intrinsics
        print(
            f"camera {k.width}x{k.height}: fx {k.fx:.2f} (±{res.std_intrinsics['fx']:.2f}) fy {k.fy:.2f} (±{res.std_intrinsics['fy']:.2f}) "
            f"cx {k.cx:.2f} cy {k.cy:.2f}; distortion {np.round(res.distortion, 5).tolist()}"
        )
        print(
            f"rms {res.rms_px:.3f} px over {len(res.views_used)} views; worst view "
            f"{max(res.view_rms_px, key=res.view_rms_px.get)} {max(res.view_rms_px.values()):.3f} px"
        )
        for name, why in res.views_rejected.items():
            print(f"  left out {name}: {why}")
        if args.rig:
            save_to_rig(res, args.rig)
            print(f"saved into {args.rig}")
        return 0
    except MparError as e:
        print(f"calibrate: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())
