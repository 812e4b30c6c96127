"""Projection on several known surfaces with a calibrated projector (no projected markers).

Per camera frame::

    tags (every surface)   -> camera3d_from_room3d          (PnP on the tags' 3D corners)
    projector3d_from_room3d = projector_from_camera3d @ camera3d_from_room3d   (the rig's extrinsic)
    projector frame         = each surface's content through its own plane homography
                              K_p [r1 r2 t], kept where that surface is the first one the
                              projector's ray meets (:func:`mpar_addon.surfaces.surface_id_map`)

Tags on two planes (a corner) make the PnP non-coplanar, which pins the pose better than one
wall.  Content crossing an edge between two surfaces is continuous when the two content frames
meet along it (as :func:`mpar_addon.sim.corner.corner_scene`'s do): each surface's plane is drawn
in full and cut per projector pixel at the edge, where both planes pass through the same 3D line.

The projector model is plugged in through :class:`ProjectorModel` (``projector`` intrinsics and
``projector_from_camera3d``): a :class:`~mpar_addon.rig.RigModel` is one, and so is whatever a
self-calibration produces; :meth:`SurfaceSession.set_calibration` swaps it while running.

Frames and conventions: :mod:`mpar_addon.surfaces` (room mm, surface mm, OpenCV devices).
"""

from __future__ import annotations

import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from .errors import ConfigError, GeometryError
from .overlay import Overlay, Polyline, compile_overlay, rasterize
from .registration import Detections, TagDetector
from .rig import Intrinsics, invert_rigid, lens_distortion, plane_homography, rigid, undistort_px
from .session_config import SessionConfig
from .surfaces import Surface, device_px_from_surface, surface_labels, tag_corners_room_mm
from .tags import TagLayout

__all__ = [
    "ProjectorModel",
    "PoseFit",
    "estimate_camera_pose",
    "SurfaceRenderer",
    "SurfaceDiagnostics",
    "SurfaceStepResult",
    "SurfaceSession",
]


class ProjectorModel(Protocol):
    """What the multi-surface step needs of the projector: its pinhole intrinsics and the rig's
    extrinsic ``projector_from_camera3d`` (4x4, mm).  :class:`~mpar_addon.rig.RigModel` has both;
    a calibration result plugs in by offering the same two attributes."""

    projector: Intrinsics
    projector_from_camera3d: np.ndarray


# ---------------------------------------------------------------------------------------------
# Camera pose from tags on several planes


@dataclass
class PoseFit:
    """A robust PnP fit: ``camera3d_from_room3d`` (4x4, mm) and how good it is."""

    camera3d_from_room3d: np.ndarray
    rms_px: float
    ids_used: list[int]
    ids_rejected: list[int] = field(default_factory=list)

    @property
    def count(self) -> int:
        return len(self.ids_used)


def _pnp(obj: np.ndarray, img: np.ndarray, k: np.ndarray, guess: np.ndarray | None):
    """``(rvec, tvec)`` of ``camera_from_object``: SQPnP (planar or not, no start needed), or LM
    from ``guess``; then Levenberg-Marquardt refinement.  ``None`` when it fails."""
    obj = obj.reshape(-1, 1, 3)
    img = img.reshape(-1, 1, 2)
    sol = None
    if guess is not None:
        rvec, _ = cv2.Rodrigues(guess[:3, :3])
        ok, rvec, tvec = cv2.solvePnP(
            obj, img, k, None, rvec, guess[:3, 3].reshape(3, 1).copy(), True, cv2.SOLVEPNP_ITERATIVE
        )
        if ok:
            sol = (rvec, tvec)
    if sol is None:
        ok, rvec, tvec = cv2.solvePnP(obj, img, k, None, flags=cv2.SOLVEPNP_SQPNP)
        if not ok:
            return None
        sol = (rvec, tvec)
    rvec, tvec = cv2.solvePnPRefineLM(obj, img, k, None, sol[0], sol[1])
    return rvec, tvec


def estimate_camera_pose(
    corners_room_mm: Mapping[int, np.ndarray],
    detections: Detections,
    intrinsics: Intrinsics,
    reject_px: float = 1.5,
    guess: np.ndarray | None = None,
    warm_max_rms_px: float = 1.0,
) -> PoseFit:
    """``camera3d_from_room3d`` from every visible tag whose 3D corners are known.

    Args:
        corners_room_mm: ``{id: (4, 3)}`` room mm (:func:`mpar_addon.surfaces.tag_corners_room_mm`).
        detections: tags in ideal pinhole pixels (lens distortion already undone).
        intrinsics: the camera's.
        reject_px: the worst-fitting tag is dropped whole (and the next one tried) while its
            worst corner lies further than ``max(reject_px, 4 x median)`` px from the pose the
            other tags give, the median over their worst corners: leave one out, since a
            least-squares pose spreads one bad tag's error over all of them.
        guess: a previous ``camera3d_from_room3d`` to start from (a tracked rig moves little);
            a start that ends worse than ``warm_max_rms_px`` is redone from scratch.

    Raises:
        GeometryError: fewer than one known tag, or no solution.
    """
    ids, obj, img = [], [], []
    for i, c in zip(detections.ids, detections.corners, strict=True):
        x = corners_room_mm.get(int(i))
        if x is not None:
            ids.append(int(i))
            obj.append(np.asarray(x, np.float64))
            img.append(np.asarray(c, np.float64))
    if not ids:
        raise GeometryError("no layout tag visible")
    k = intrinsics.K

    def solve(keep: list[int], start: np.ndarray | None):
        o = np.vstack([obj[i] for i in keep])
        p = np.vstack([img[i] for i in keep])
        sol = _pnp(o, p, k, start)
        if sol is not None and start is not None:
            if _rms(o, p, sol, k) > warm_max_rms_px:
                sol = None  # the start was too far (or a bad tag is in): solve from scratch
        if sol is None and start is not None:
            sol = _pnp(o, p, k, None)
        return sol

    def worst_px(sol, idx: list[int]) -> np.ndarray:
        o = np.vstack([obj[i] for i in idx])
        p = np.vstack([img[i] for i in idx])
        proj, _ = cv2.projectPoints(o.reshape(-1, 1, 3), sol[0], sol[1], k, None)
        return np.linalg.norm(proj.reshape(-1, 2) - p, axis=1).reshape(-1, 4).max(axis=1)

    keep = list(range(len(ids)))
    rejected: list[int] = []
    sol = solve(keep, guess)
    if sol is None:
        raise GeometryError("no camera pose fits the visible tags")
    while len(keep) > 2:
        # a bad tag drags a least-squares pose towards itself: judge the worst one against the
        # pose the others give (leave one out), as an independent witness would
        j = int(np.argmax(worst_px(sol, keep)))
        others = keep[:j] + keep[j + 1 :]
        sol_o = solve(others, None)
        if sol_o is None:
            break
        w_others = worst_px(sol_o, others)
        limit = max(reject_px, 4.0 * float(np.median(w_others)))
        if worst_px(sol_o, [keep[j]])[0] <= limit:
            break
        rejected.append(ids[keep[j]])
        keep, sol = others, sol_o
    o = np.vstack([obj[i] for i in keep])
    p = np.vstack([img[i] for i in keep])
    rms = _rms(o, p, sol, k)
    r, _ = cv2.Rodrigues(sol[0])
    pose = rigid(r, sol[1].reshape(3))
    if not np.all(np.isfinite(pose)) or np.mean(o @ pose[2, :3] + pose[2, 3]) <= 0:
        raise GeometryError("the pose puts the tags behind the camera")
    return PoseFit(pose, rms, [ids[i] for i in keep], rejected)


def _rms(obj: np.ndarray, img: np.ndarray, sol, k: np.ndarray) -> float:
    proj, _ = cv2.projectPoints(obj.reshape(-1, 1, 3), sol[0], sol[1], k, None)
    return float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - img) ** 2, axis=1))))


# ---------------------------------------------------------------------------------------------
# Drawing on several surfaces


#: solid polylines are drawn in pieces at most this long (mm), each with its own width in pixels
PIECE_MM = 150.0


class SurfaceRenderer:
    """Draws per-surface content into projector frames of ``size = (width, height)``.

    ``dark_room_mm``: polygons in room mm ``(K, 3)`` (the printed tags and their quiet zones)
    kept dark on whichever surface they lie on, so content never lights a tag.
    """

    def __init__(
        self, surfaces: Sequence[Surface], size: tuple[int, int], dark_room_mm: Sequence[np.ndarray] = ()
    ):
        names = [s.name for s in surfaces]
        if len(set(names)) != len(names):
            dup = sorted({n for n in names if names.count(n) > 1})
            raise ConfigError(f"surface names must be unique, {', '.join(map(repr, dup))} is used twice")
        self.surfaces = list(surfaces)
        w, h = (int(v) for v in size)
        if w <= 0 or h <= 0:
            raise ConfigError(f"projector size must be positive, got {size}")
        self.size = (w, h)
        self._canvas = np.zeros((h, w, 3), np.uint8)
        self._pieces_cache: dict[int, tuple[Overlay, Overlay]] = {}
        # each dark polygon on the surface whose plane holds it (within 5 mm), in its mm
        self._dark_mm: list[list[np.ndarray]] = [[] for _ in self.surfaces]
        for poly in dark_room_mm:
            p = np.asarray(poly, dtype=np.float64)
            if p.ndim != 2 or p.shape[1] != 3 or len(p) < 3:
                raise GeometryError(f"a dark polygon must have shape (K >= 3, 3), got {p.shape}")
            for i, s in enumerate(self.surfaces):
                local = s.to_surface_mm(p)
                if np.abs(local[:, 2]).max() < 5.0:
                    self._dark_mm[i].append(local[:, :2])

    def _pieces(self, content: Overlay) -> Overlay:
        """``content`` with solid polylines cut into pieces of at most :data:`PIECE_MM`: a line's
        width in pixels is set once per polyline (at its centre), and on a surface seen at an
        angle it must follow the perspective, or a line crossing an edge would change width there
        (cached per overlay object)."""
        key = id(content)
        hit = self._pieces_cache.get(key)
        if hit is not None and hit[0] is content:
            return hit[1]
        prims = []
        for p in content.primitives:
            if not isinstance(p, Polyline) or p.dashed:
                prims.append(p)
                continue
            pts = np.vstack([p.points_mm, p.points_mm[:1]]) if p.closed else p.points_mm
            dense = [pts[:1]]
            for a, b in zip(pts[:-1], pts[1:], strict=True):
                n = max(1, int(math.ceil(np.linalg.norm(b - a) / PIECE_MM)))
                dense.append(a + (b - a) * (np.arange(1, n + 1)[:, None] / n))
            dense = np.vstack(dense)
            for i in range(len(dense) - 1):
                prims.append(Polyline(dense[i : i + 2], p.color, p.width_mm, False, False, p.layer))
        out = Overlay(prims, content.name)
        if len(self._pieces_cache) > 64:
            self._pieces_cache.clear()
        self._pieces_cache[key] = (content, out)
        return out

    def render(
        self,
        projector: Intrinsics,
        projector3d_from_room3d: np.ndarray,
        contents: Mapping[str, Overlay],
        out: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """The projector frame ``(H, W, 3)`` uint8 and its ``(H, W)`` int16 surface map.

        Each surface's overlay (its mm) goes through the surface's own homography and is kept
        only where the surface is the first one the projector's ray meets (back faces, surfaces
        behind others and pixels off the polygon get nothing from it).
        """
        w, h = self.size
        if projector.size != self.size:
            raise ConfigError(
                f"the projector model is for {projector.width}x{projector.height}, the frames are {w}x{h}"
            )
        frame = np.zeros((h, w, 3), np.uint8) if out is None else out
        frame[:] = 0
        labels = surface_labels(projector, projector3d_from_room3d, self.surfaces)
        canvas = self._canvas
        for i, s in enumerate(self.surfaces):
            content = contents.get(s.name)
            if content is None or not content.primitives:
                continue
            m = device_px_from_surface(projector, projector3d_from_room3d, s)
            ops = compile_overlay(self._pieces(content), m, self.size)
            if not ops:
                continue
            boxes = np.array([op.bbox for op in ops])
            x0, y0 = boxes[:, :2].min(axis=0)
            x1, y1 = boxes[:, 2:].max(axis=0)
            canvas[y0:y1, x0:x1] = 0  # every op draws inside its box
            rasterize(ops, canvas)
            for q in self._dark_mm[i]:
                hom = q @ m[:, :2].T + m[:, 2]
                if np.all(hom[:, 2] > 0):
                    px = hom[:, :2] / hom[:, 2:]
                    if np.all(np.abs(px) < 1e6):
                        cv2.fillPoly(
                            canvas,
                            [np.round(px * 16).astype(np.int32).reshape(-1, 1, 2)],
                            (0, 0, 0),
                            cv2.LINE_8,
                            4,
                        )
            mask = cv2.compare(labels[y0:y1, x0:x1], i + 1, cv2.CMP_EQ)
            cv2.copyTo(canvas[y0:y1, x0:x1], mask, frame[y0:y1, x0:x1])
        ids = labels.astype(np.int16) - 1
        return frame, ids


# ---------------------------------------------------------------------------------------------
# The multi-surface step


@dataclass
class SurfaceDiagnostics:
    """What one multi-surface step measured and decided."""

    state: str  # "fresh" | "held" | "blank"
    camera3d_from_room3d: np.ndarray | None
    projector3d_from_room3d: np.ndarray | None
    rms_px: float
    tags_used: int
    surfaces_seen: list[str]
    pose_age_s: float
    reason: str = ""
    stage_ms: dict = field(default_factory=dict)
    #: the main wall's (room z = 0) homography ``projector_from_wall`` of the pose drawn, so the
    #: worker's loop, its status line and its ground-truth check read this step as a
    #: :class:`~mpar_addon.session.Diagnostics` (``None`` when blank)
    projector_from_wall: np.ndarray | None = None
    markers_used: int = 0  # no projected markers: the projector is a calibrated pinhole
    latency_s: float | None = None  # no display-time prediction (yet): drawn for the capture pose
    latency_source: str = "unmeasured"
    motion: str = ""

    @property
    def display_projector_from_wall(self) -> np.ndarray | None:
        return self.projector_from_wall

    def as_dict(self) -> dict:
        def m(x):
            return None if x is None else np.asarray(x).tolist()

        return {
            "state": self.state,
            "camera3d_from_room3d": m(self.camera3d_from_room3d),
            "projector3d_from_room3d": m(self.projector3d_from_room3d),
            "projector_from_wall": m(self.projector_from_wall),
            "rms_px": self.rms_px,
            "tags_used": self.tags_used,
            "markers_used": 0,
            "surfaces_seen": list(self.surfaces_seen),
            "pose_age_s": self.pose_age_s,
            "reason": self.reason,
            "stage_ms": dict(self.stage_ms),
        }


@dataclass
class SurfaceStepResult:
    projector_frame: np.ndarray
    diag: SurfaceDiagnostics
    surface_map: np.ndarray | None = None  # (H, W) int16: which surface each projector pixel lights
    display: None = None  # no display list: outputs take the raster frame


def _to_gray(frame: np.ndarray) -> np.ndarray:
    if not isinstance(frame, np.ndarray) or frame.dtype != np.uint8 or frame.size == 0:
        raise GeometryError(
            f"camera frame must be a non-empty uint8 array, got {getattr(frame, 'shape', type(frame).__name__)}"
        )
    if frame.ndim == 3 and frame.shape[2] == 3:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if frame.ndim == 3 and frame.shape[2] == 1:
        return frame[..., 0]
    if frame.ndim != 2:
        raise GeometryError(f"camera frame must be (H, W) or (H, W, 3), got {frame.shape}")
    return frame


class SurfaceSession:
    """The loop on several surfaces: one camera frame in, one projector frame out.

    Args:
        layout: the tags, each on its surface (``surface`` absent: the main wall, room z = 0).
        surfaces: the room's surfaces.
        contents: ``{surface name: Overlay}`` (each in that surface's mm).
        calibration: a :class:`ProjectorModel` (``projector`` intrinsics, ``projector_from_camera3d``).
        camera_intrinsics: the camera's pinhole model (required: the pose is a PnP).
        config: :class:`~mpar_addon.session_config.SessionConfig` (``hold_s``, ``max_rms_px``,
            ``min_wall_tags``, ``reject_px``, ``camera_gamma`` are used).
        camera_distortion: ``(k1, k2, p1, p2, k3)``; corners are undistorted before the fit.
    """

    def __init__(
        self,
        layout: TagLayout,
        surfaces: Sequence[Surface],
        contents: Mapping[str, Overlay],
        calibration: ProjectorModel,
        camera_intrinsics: Intrinsics,
        config: SessionConfig | None = None,
        camera_distortion=None,
    ):
        if not layout.tags:
            raise ConfigError("the tag layout has no tags: nothing defines the room frame")
        if camera_intrinsics is None:
            raise ConfigError("projecting on several surfaces needs the camera's intrinsics")
        self.layout = layout
        self.surfaces = list(surfaces)
        self.config = config or SessionConfig()
        self.intrinsics = camera_intrinsics
        self.camera_distortion = lens_distortion(camera_distortion)
        try:
            self._corners_room = tag_corners_room_mm(layout, self.surfaces)
        except GeometryError as e:
            raise ConfigError(str(e)) from None
        known = {s.name for s in self.surfaces}
        unknown = sorted(set(contents) - known)
        if unknown:
            raise ConfigError(f"content for surface {unknown[0]!r}, which is not in the surface list")
        self.contents = dict(contents)
        # the name each tag's surface goes by in diagnostics (a main-wall tag: the surface holding it)
        self._surface_of_tag = {}
        for t in layout.tags:
            on = [
                s.name
                for s in self.surfaces
                if np.abs(s.to_surface_mm(self._corners_room[t.id])[:, 2]).max() < 5.0
            ]
            self._surface_of_tag[t.id] = t.surface or (on[0] if on else "main wall")
        self.set_calibration(calibration)
        dark = []
        for t in layout.tags:  # each tag's square grown by its quiet zone and a little more
            c = self._corners_room[t.id]
            dark.append(c.mean(axis=0) + (c - c.mean(axis=0)) * 1.4)
        self.renderer = SurfaceRenderer(self.surfaces, self.calibration.projector.size, dark)
        self.detector = TagDetector(gamma=self.config.camera_gamma, refine="edges")
        self._last_pose: np.ndarray | None = None  # camera3d_from_room3d
        self._last_t = -math.inf
        self._frame = np.zeros((self.renderer.size[1], self.renderer.size[0], 3), np.uint8)

    @property
    def projector_size(self) -> tuple[int, int]:
        return self.renderer.size

    def set_calibration(self, calibration: ProjectorModel) -> None:
        """Use another projector model from the next frame (a new or refined calibration)."""
        proj = getattr(calibration, "projector", None)
        ext = np.asarray(getattr(calibration, "projector_from_camera3d", None), dtype=np.float64)
        if not isinstance(proj, Intrinsics) or ext.shape != (4, 4) or not np.all(np.isfinite(ext)):
            raise ConfigError(
                "a projector model needs projector intrinsics and a finite 4x4 projector_from_camera3d"
            )
        if hasattr(self, "renderer") and proj.size != self.renderer.size:
            raise ConfigError(
                f"the calibration is for a {proj.width}x{proj.height} projector, the session draws {self.renderer.size[0]}x{self.renderer.size[1]}"
            )
        self.calibration = calibration

    def set_content(self, name: str, overlay: Overlay | None) -> None:
        if name not in {s.name for s in self.surfaces}:
            raise ConfigError(f"no surface named {name!r}")
        if overlay is None:
            self.contents.pop(name, None)
        else:
            self.contents[name] = overlay

    def step(self, frame_bgr: np.ndarray, timestamp_s: float) -> SurfaceStepResult:
        """Estimate the pose from ``frame_bgr`` and draw the projector frame for it."""
        t0 = time.perf_counter()
        t_now = float(timestamp_s)
        gray = _to_gray(frame_bgr)
        dets = self.detector.detect(gray)
        t1 = time.perf_counter()
        if self.camera_distortion is not None and len(dets):
            dets = Detections(dets.ids, undistort_px(dets.corners, self.intrinsics.K, self.camera_distortion))
        cfg = self.config
        fit, reason = None, ""
        try:
            fit = estimate_camera_pose(
                self._corners_room, dets, self.intrinsics, cfg.reject_px, self._last_pose
            )
            if fit.count < max(1, cfg.min_wall_tags):
                fit, reason = None, f"only {fit.count} tag(s) usable"
            elif fit.rms_px > cfg.max_rms_px:
                fit, reason = None, f"fit too poor ({fit.rms_px:.2f} px RMS)"
        except GeometryError as e:
            reason = f"tags: {e}"
        t2 = time.perf_counter()
        if fit is not None:
            self._last_pose, self._last_t = fit.camera3d_from_room3d, t_now
        result = self._result(t_now, fit, reason)
        result.diag.stage_ms = {
            "detect": (t1 - t0) * 1e3,
            "pose": (t2 - t1) * 1e3,
            "draw": (time.perf_counter() - t2) * 1e3,
        }
        return result

    def no_frame(self, timestamp_s: float, reason: str = "no camera frame") -> SurfaceStepResult:
        """What to project while the camera gives nothing: the last good pose until ``hold_s``
        has passed, then nothing."""
        return self._result(float(timestamp_s), None, reason)

    def blank_frame(self) -> np.ndarray:
        """A projector frame with nothing on it (what to show when in doubt)."""
        w, h = self.renderer.size
        return np.zeros((h, w, 3), np.uint8)

    def _result(self, t_now: float, fit: PoseFit | None, reason: str) -> SurfaceStepResult:
        if fit is not None:
            state = "fresh"
        elif self._last_pose is not None and t_now - self._last_t <= self.config.hold_s:
            state = "held"
        else:
            state = "blank"
        pose = self._last_pose if state != "blank" else None
        projector3d_from_room3d = projector_from_wall = ids = None
        if pose is not None:
            projector3d_from_room3d = np.asarray(self.calibration.projector_from_camera3d) @ pose
            frame, ids = self.renderer.render(
                self.calibration.projector, projector3d_from_room3d, self.contents, self._frame
            )
            try:
                projector_from_wall = plane_homography(self.calibration.projector, projector3d_from_room3d)
            except GeometryError:  # the room origin on the projector's focal plane: no such homography
                projector_from_wall = None
        else:
            frame = self._frame
            frame[:] = 0
        seen = sorted({self._surface_of_tag[i] for i in (fit.ids_used if fit else [])})
        diag = SurfaceDiagnostics(
            state=state,
            camera3d_from_room3d=None if pose is None else pose.copy(),
            projector3d_from_room3d=projector3d_from_room3d,
            rms_px=fit.rms_px if fit else float("nan"),
            tags_used=fit.count if fit else 0,
            surfaces_seen=seen,
            pose_age_s=t_now - self._last_t if self._last_pose is not None else float("inf"),
            reason=reason,
            projector_from_wall=projector_from_wall,
        )
        return SurfaceStepResult(frame, diag, ids)

    @classmethod
    def from_scene(
        cls,
        scene,
        calibration: ProjectorModel | None = None,
        camera_intrinsics: Intrinsics | None = None,
        config: SessionConfig | None = None,
    ) -> SurfaceSession:
        """The session for a scene with ``surfaces`` (:class:`mpar_addon.scene.Scene`).

        Contents: each surface's overlay; the scene's own overlay goes on the main wall (the
        surface whose frame is the room frame).  ``calibration``: the projector model (default:
        the scene's ``rig``); ``camera_intrinsics``: default the scene's camera, else the rig's.
        Surfaces still without geometry (an IFC element not resolved, see
        :func:`mpar_addon.bim.surfaces.resolve_scene_surfaces`) are refused.
        """
        calibration = calibration or scene.rig
        if calibration is None:
            raise ConfigError(
                "projecting on several surfaces needs the projector's calibration (the scene's rig block)"
            )
        pending = [s.name for s in scene.surfaces if s.surface is None]
        if pending:
            raise ConfigError(f"surface {pending[0]!r} has no geometry yet (its IFC element was not read)")
        surfaces = [s.surface for s in scene.surfaces]
        contents = {s.name: s.overlay for s in scene.surfaces}
        if scene.overlay.primitives:
            main = [s.name for s in surfaces if np.array_equal(s.room3d_from_surface3d, np.eye(4))]
            if not main:
                raise ConfigError(
                    "the scene's overlay is on the main wall, but no surface is the main wall (give one without origin_mm/x_axis/normal)"
                )
            contents[main[0]] = (
                contents[main[0]].extend(scene.overlay) if contents[main[0]].primitives else scene.overlay
            )
        intr = camera_intrinsics or scene.camera_intrinsics or getattr(calibration, "camera", None)
        return cls(
            scene.layout,
            surfaces,
            contents,
            calibration,
            intr,
            config or scene.session_config(),
            scene.camera_distortion,
        )

    def room3d_from_projector3d(self) -> np.ndarray | None:
        """The last good projector pose in the room (``None`` before the first)."""
        if self._last_pose is None:
            return None
        return invert_rigid(np.asarray(self.calibration.projector_from_camera3d) @ self._last_pose)
