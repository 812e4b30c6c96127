"""The projection session: one camera frame in, one projector frame out (paper §3.1–3.2, §4.1).

Per frame::

    camera_from_wall       <- the wall's printed tags (registration.estimate_camera_from_wall)
    camera_from_projector  <- the markers the projector throws (projector_markers.MarkerTiles)
    projector_from_wall     = inv(camera_from_projector) @ camera_from_wall        (equation 2)
    projector frame         = overlay drawn through projector_from_wall            (equation 3)

Both homographies come from the same camera frame, so they are consistent however the rig moves.

Tracking: after a full detection, later frames re-measure the known tags and markers where the
last estimate predicts them (no decoding), which is several times cheaper; a full detection runs
every ``detect_every`` frames, and at once whenever tracking loses its grip.

Safety: a frame whose estimate is missing or fails the quality gates never moves the content.
The last good ``projector_from_wall`` is held for ``hold_s`` seconds (state ``"held"``), then the
content is blanked (state ``"blank"``) while the markers stay on so the rig can re-acquire.

Typical use::

    session = ProjectionSession(layout, projector_size=(1920, 1080), overlay=overlay)
    for frame, t in source:
        result = session.step(frame, t)
        sink.push(result.projector_frame, result.diag.as_dict())
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import cv2
import numpy as np

from .calibrated import CalibratedMode
from .errors import ConfigError, GeometryError
from .geometry import apply_homography, check_homography, normalize_homography
from .motion.latency import LatencyMeter
from .motion.predict import PointPredictor, PosePredictor
from .overlay import DrawOp, Overlay, compile_overlay, rasterize
from .projector_calibration import ProjectorCalibration
from .projector_markers import MarkerTiles, Tile
from .registration import (
    Detections,
    PlaneFit,
    PoseConstrainedModel,
    check_gray,
    estimate_camera_from_wall,
    refine_corners,
    verify_codes,
)
from .rig import Intrinsics, distort_px, lens_distortion, undistort_px
from .session_config import SESSION_RANGES, SessionConfig  # noqa: F401 - part of the session's API
from .tag_detect import CascadeDetector
from .tags import CELLS_BLACK, TagLayout


class OverlayProvider(Protocol):
    def overlay_for(self, eye_mm: np.ndarray | None) -> Overlay: ...


@dataclass
class Diagnostics:
    """What one step measured and decided."""

    state: str  # "fresh" | "held" | "blank"
    projector_from_wall: np.ndarray | None
    camera_from_wall: np.ndarray | None
    camera_from_projector: np.ndarray | None
    rms_px: float
    marker_rms_px: float
    tags_used: int
    markers_used: int
    tracked: bool
    pose_age_s: float
    reason: str = ""
    stage_ms: dict = field(default_factory=dict)
    #: the ``projector_from_wall`` the frame was drawn with: ``projector_from_wall`` predicted to
    #: ``display_time_s`` (the same when not predicting; the last drawn one while held)
    display_projector_from_wall: np.ndarray | None = None
    #: the display latency used (s; ``None``: not known yet) and where it came from:
    #: ``"fixed"`` (the setting), ``"measured"``, ``"unmeasured"``
    latency_s: float | None = None
    latency_source: str = ""
    #: when the frame is expected to be shown (the camera frame's timestamp + latency)
    display_time_s: float = float("nan")
    #: the motion sensor's part in the prediction (:meth:`ProjectionSession.set_motion_fusion`):
    #: ``"fused"``, ``"aligning"``, ``"vision only: stalled"`` ...; ``""`` without a sensor
    motion: str = ""
    #: where the projector's pose came from: ``"markers"`` (equation 2) or ``"calibrated"`` (the
    #: camera pose and the projector calibration, :mod:`mpar_addon.calibrated`), and the
    #: calibration's state in words
    mode: str = "markers"
    calibration: str = ""

    def as_dict(self) -> dict:
        def m(x):
            return None if x is None else np.asarray(x).tolist()

        return {
            "state": self.state,
            "projector_from_wall": m(self.projector_from_wall),
            "camera_from_wall": m(self.camera_from_wall),
            "camera_from_projector": m(self.camera_from_projector),
            "rms_px": self.rms_px,
            "marker_rms_px": self.marker_rms_px,
            "tags_used": self.tags_used,
            "markers_used": self.markers_used,
            "tracked": self.tracked,
            "pose_age_s": self.pose_age_s,
            "reason": self.reason,
            "stage_ms": dict(self.stage_ms),
            "display_projector_from_wall": m(self.display_projector_from_wall),
            "latency_s": self.latency_s,
            "latency_source": self.latency_source,
            "display_time_s": self.display_time_s,
            "motion": self.motion,
            "mode": self.mode,
            "calibration": self.calibration,
        }


@dataclass
class DisplayList:
    """The projector frame as drawing operations, for outputs that rasterise themselves.

    In order: clear to black; draw ``ops`` (content, projector pixels); fill ``dark_px``
    (polygons over the printed tags and dark regions that content touches) black; put each of
    ``tiles`` (a projected marker: its 8 x 8-cell black square at ``x0, y0``, ``cell_px`` per cell,
    on a white quiet zone of ``quiet_px``).  :meth:`ProjectionSession.step` rasterises exactly
    this into ``projector_frame``.
    """

    size: tuple[int, int]
    ops: list[DrawOp]
    dark_px: list[np.ndarray]
    tiles: list[Tile]
    quiet_px: int


@dataclass
class StepResult:
    projector_frame: np.ndarray
    diag: Diagnostics
    display: DisplayList | None = None


def to_gray(frame: np.ndarray) -> np.ndarray:
    """Camera frame (``(H, W)`` or ``(H, W, 3)`` BGR, uint8) -> grey; raises ``GeometryError`` otherwise."""
    if not isinstance(frame, np.ndarray):
        raise GeometryError(f"camera frame must be a numpy array, got {type(frame).__name__}")
    if frame.dtype != np.uint8:
        raise GeometryError(f"camera frame must be uint8, got {frame.dtype}")
    if frame.ndim == 3 and frame.shape[2] == 3 and frame.size:
        return cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY)
    if frame.ndim == 3 and frame.shape[2] == 1 and frame.size:
        return frame[..., 0]
    check_gray(frame)
    return frame


class ProjectionSession:
    """The observer-independent MPAR loop (observer-dependent content via an :class:`OverlayProvider`).

    Args:
        layout: the wall's tags (defines the wall frame).
        projector_size: ``(width, height)`` of the projector's frames.
        camera_intrinsics: the camera's pinhole model, when calibrated; constrains
            ``camera_from_wall`` to a rigid pose.
        overlay: an :class:`~mpar_addon.overlay.Overlay` (wall mm) or an :class:`OverlayProvider`.
        config: :class:`SessionConfig`.
        camera_distortion: the camera's lens distortion ``(k1, k2, p1, p2, k3)`` from its
            calibration (``python -m mpar_addon.calibrate``), with its intrinsics: corners are
            measured in the frame as it is, then undistorted, so every homography of the session
            (``camera_from_wall``, ``camera_from_projector``) is in ideal pinhole pixels.
        projector_calibration: the projector's calibration
            (:class:`~mpar_addon.projector_calibration.ProjectorCalibration`); refused with a
            ``ConfigError`` when made for another camera or resolution.  With it (or once
            self-calibration converges) the projector's pose comes from the camera's alone.
    """

    def __init__(
        self,
        layout: TagLayout,
        projector_size: tuple[int, int] = (1920, 1080),
        camera_intrinsics: Intrinsics | None = None,
        overlay: Overlay | OverlayProvider | None = None,
        config: SessionConfig | None = None,
        camera_distortion=None,
        projector_calibration: ProjectorCalibration | None = None,
    ):
        if not layout.tags:
            raise ConfigError("the tag layout has no tags: nothing defines the wall frame")
        self.layout = layout
        self.config = config or SessionConfig()
        self.intrinsics = camera_intrinsics if self.config.use_intrinsics else None
        self.camera_distortion = lens_distortion(camera_distortion)
        if self.camera_distortion is not None and camera_intrinsics is None:
            raise ConfigError("camera distortion needs the camera's intrinsics")
        self._K = camera_intrinsics.K if camera_intrinsics is not None else None
        self._K_inv = np.linalg.inv(self._K) if self._K is not None else None
        w, h = (int(v) for v in projector_size)
        if w <= 0 or h <= 0:
            raise ConfigError(f"projector size must be positive, got {projector_size}")
        self.projector_size = (w, h)
        if projector_calibration is not None:
            projector_calibration.check_applies(self.intrinsics, (w, h))
        if self.intrinsics is None and self.config.markers in ("check", "off"):
            raise ConfigError(f"markers: {self.config.markers} needs the camera's intrinsics (its pose)")
        self.calibrated = CalibratedMode(self.intrinsics, (w, h), projector_calibration, self.config)
        self._mode = "markers"  # this frame's estimate: from the markers or from the calibration
        self.markers = MarkerTiles(
            (w, h),
            cell_px=self.config.marker_cell_px,
            max_active=self.config.max_active_markers,
            adaptive=self.config.adaptive_markers,
            mode="tiles" if self.config.marker_mode == "tiles" else "single",
        )
        self.detector = CascadeDetector(gamma=self.config.camera_gamma)  # AprilTag 3, fast + thorough
        self._wall_model = (
            PoseConstrainedModel(self.intrinsics, warm_start=True) if self.intrinsics is not None else None
        )
        self._canvas = np.zeros((h, w, 3), np.uint8)
        # each tag's black square grown by its 1-cell quiet zone and a little more (10/8 + 10 %)
        quads = []
        for t in layout.tags:
            c = t.corners_mm()
            quads.append(c.mean(axis=0) + (c - c.mean(axis=0)) * 1.4)
        self._tag_mask_quads_mm = np.array(quads)
        self._dark_mm: list[np.ndarray] = []
        #: the last frame's grey image, its linear-light version and its detections (full or
        #: tracked), for other stages working on the same camera frame (e.g. the RF scan path)
        self.last_gray: np.ndarray | None = None
        self.last_linear: np.ndarray | None = None
        self.last_detections: Detections | None = None
        self._eye_mm: np.ndarray | None = None
        self._provider: OverlayProvider | None = None
        self._overlay = Overlay()
        self.set_overlay(overlay)
        self._last_good: np.ndarray | None = None
        self._last_good_t = -math.inf
        self._candidate: tuple[np.ndarray, float] | None = None  # the last estimate and its time
        self._rough: np.ndarray | None = None  # this frame's untrusted estimate (for tile placement)
        self._fit_hist: list[
            tuple[np.ndarray, np.ndarray]
        ] = []  # (camera_from_wall, camera_from_projector), last two
        self._layout_ids = [t.id for t in layout.tags]
        self._layout_set = frozenset(self._layout_ids)
        #: the main wall's layout tags' corners (4, 2) mm by id, for placing the layout in a frame
        self._wall_corners_mm = {
            t.id: c
            for t, c in zip(layout.tags, layout.all_corners_mm().reshape(-1, 4, 2), strict=True)
            if not t.surface
        }
        self._layout_corners_mm = layout.all_corners_mm()
        self._frames_since_detect = 0
        self.frame_index = 0
        # display time: the predictor of the rig's motion and the loop's latency meter
        cfg = self.config
        if self.intrinsics is not None:
            self._predictor = PosePredictor(cfg.predict_alpha, cfg.predict_beta, cfg.predict_still_mm)
        else:
            self._predictor = PointPredictor(cfg.predict_alpha, cfg.predict_beta, cfg.predict_still_mm)
        self._latency_meter = (
            LatencyMeter(probe_every=cfg.latency_probe_every, exposure_s=cfg.camera_exposure_s)
            if cfg.display_latency_s is None
            else None
        )
        self._last_drawn: np.ndarray | None = None
        self._fusion = None  # a motion sensor's fusion (set_motion_fusion), or None
        self._probe_cp: np.ndarray | None = None  # this frame's camera_from_projector, for probes
        self._probe_pts: dict = {}  # tile -> its probe points (projector px)
        # without intrinsics the predictor follows the wall points seen at these camera pixels
        cw_, ch_ = camera_intrinsics.size if camera_intrinsics is not None else (1280, 720)
        self._cam_quad = np.array(
            [[0.2 * cw_, 0.2 * ch_], [0.8 * cw_, 0.2 * ch_], [0.8 * cw_, 0.8 * ch_], [0.2 * cw_, 0.8 * ch_]]
        )

    # -- content ------------------------------------------------------------------------------

    def set_motion_fusion(self, fusion) -> None:
        """Gyro-aided prediction: ``fusion`` (:class:`mpar_addon.motion.fusion.GyroFusion`, or
        ``None`` to stop) is given every measured camera pose and becomes the predictor's rotation
        and translation source, which fall back to vision alone whenever the sensor cannot cover
        an interval.  Needs the camera's intrinsics (the pose predictor)."""
        if fusion is not None and not isinstance(self._predictor, PosePredictor):
            raise ConfigError("a motion sensor needs the camera's intrinsics (the 6-DoF pose predictor)")
        self._fusion = fusion
        self._predictor.set_rotation_source(None if fusion is None else fusion.rotation)
        self._predictor.set_translation_source(None if fusion is None else fusion.translation)

    def set_overlay(self, overlay: Overlay | OverlayProvider | None) -> None:
        if overlay is None:
            self._provider, self._overlay = None, Overlay()
        elif isinstance(overlay, Overlay):
            self._provider, self._overlay = None, overlay
        elif hasattr(overlay, "overlay_for"):
            self._provider = overlay
            self._overlay = overlay.overlay_for(self._eye_mm)
        else:
            raise ConfigError(
                f"overlay must be an Overlay or have overlay_for(eye_mm), got {type(overlay).__name__}"
            )

    def set_eye(self, eye_mm) -> None:
        """Move the observer (wall mm, z > 0 in the room) or ``None`` for observer-independent content."""
        eye = None if eye_mm is None else np.asarray(eye_mm, dtype=np.float64).reshape(3)
        if eye is not None and not np.all(np.isfinite(eye)):
            raise GeometryError("eye position contains NaN or infinite values")
        same = (eye is None and self._eye_mm is None) or (
            eye is not None and self._eye_mm is not None and np.array_equal(eye, self._eye_mm)
        )
        self._eye_mm = eye
        if self._provider is not None and not same:
            self._overlay = self._provider.overlay_for(eye)

    def set_dark_regions(self, polygons_mm) -> None:
        """Wall regions (polygons in wall mm, e.g. a handheld scanner's body and its tag) kept dark
        in the projector frame like the printed tags, so content never lights them (projected
        markers are placed off them too); ``[]`` clears."""
        polys = []
        for p in polygons_mm or []:
            a = np.asarray(p, dtype=np.float64)
            if a.ndim != 2 or a.shape[1] != 2 or len(a) < 3 or not np.all(np.isfinite(a)):
                raise GeometryError(
                    f"a dark region must be a finite (K>=3, 2) polygon in wall mm, got {a.shape}"
                )
            polys.append(a)
        self._dark_mm = polys

    def set_rotation_source(self, fn) -> None:
        """Take the rig's rotation between a camera frame and its display time from ``fn(t0_s,
        t1_s) -> camera0_from_camera1`` (3x3, or ``None`` when it cannot cover the interval; a gyro
        aligned with the camera, times on the camera frames' clock), or from vision again with
        ``None`` (see :mod:`mpar_addon.motion.predict`).  Needs the camera's intrinsics."""
        if not isinstance(self._predictor, PosePredictor):
            raise ConfigError("a rotation source needs the camera's intrinsics (the 6-DoF pose prediction)")
        self._predictor.set_rotation_source(fn)

    @property
    def latency(self) -> tuple[float | None, str]:
        """The display latency in use (s, or ``None`` before it is measured) and its source:
        ``"fixed"``, ``"measured"`` or ``"unmeasured"``."""
        return self._latency()

    @property
    def overlay(self) -> Overlay:
        return self._overlay

    # -- the step -----------------------------------------------------------------------------

    def step(
        self,
        frame: np.ndarray,
        timestamp_s: float | None = None,
        before_draw: Callable[[Diagnostics], None] | None = None,
    ) -> StepResult:
        """Process one camera frame; return the projector frame to show and the diagnostics.

        ``before_draw(diag)``, when given, runs once the frame's pose is decided and before the
        projector frame is drawn: a stage working on the same camera frame (``last_gray``,
        ``last_linear``, ``last_detections``) may set the overlay and dark regions shown in it.
        """
        t_now = time.perf_counter() if timestamp_s is None else float(timestamp_s)
        if not math.isfinite(t_now):
            raise GeometryError(f"timestamp must be finite, got {timestamp_s}")
        stage: dict[str, float] = {}
        t0 = time.perf_counter()
        gray = to_gray(frame)
        linear = self.detector.linearize(gray)
        self.last_gray, self.last_linear, self.last_detections = gray, linear, None
        stage["prepare"] = _ms(t0)

        t0 = time.perf_counter()
        tracked = False
        dets = None
        want_detect = not self._fit_hist or self._frames_since_detect + 1 >= self.config.detect_every
        want_detect = want_detect or self.calibrated.expect_markers(t_now, self._latency()[0])
        if not want_detect:
            dets = self._track_refine(linear, gray.shape)
            tracked = dets is not None
        stage["track" if tracked else "detect"] = _ms(t0)

        fit, reason = None, ""
        self._rough = None
        if tracked:
            t0 = time.perf_counter()
            fit, reason = self._estimate(dets)
            stage["estimate"] = _ms(t0)
        if fit is None:  # detect (scheduled, or tracking failed)
            t0 = time.perf_counter()
            dets = self.detector.detect(
                gray,
                expected=self._expected_tags(gray.shape),
                predict=self._layout_predictor(gray.shape),
                printed=self._layout_set,
            )
            tracked = False
            self._frames_since_detect = 0
            stage["detect"] = stage.get("detect", 0.0) + _ms(t0)
            t0 = time.perf_counter()
            fit, reason = self._estimate(dets)
            stage["estimate"] = stage.get("estimate", 0.0) + _ms(t0)
            if fit is None and self.detector.note:  # e.g. a black frame: say so
                reason = f"{reason} ({self.detector.note})"
        else:
            self._frames_since_detect += 1
        self.last_detections = dets

        t0 = time.perf_counter()
        if fit is not None and not self._confirmed(fit[2], t_now):
            # A jump: the pose moved further than the rig can move in one frame.  Nothing is
            # projected with it (nor with the old pose, now wrong) until the next frame agrees.
            self._fit_hist = [(fit[0].dst_from_src, fit[1].dst_from_src)]
            fit, reason = None, "pose jumped; waiting for the next frame to confirm it"
            self._last_good = None
            self._predictor.reset()
        if fit is not None:
            fcw, fcp, projector_from_wall = fit
            if not self.calibrated.active:  # every marker-mode frame is a calibration view
                self.calibrated.observe(fcw, fcp, t_now)
            self._last_good, self._last_good_t = projector_from_wall, t_now
            self._fit_hist = (self._fit_hist + [(fcw.dst_from_src, fcp.dst_from_src)])[-2:]
            state = "fresh"
        else:
            if not reason.startswith("pose jumped"):
                self._fit_hist = []
            fcw = fcp = None
            age = t_now - self._last_good_t
            state = "held" if self._last_good is not None and age <= self.config.hold_s else "blank"
        pose = self._last_good if state != "blank" else None
        t_pred = time.perf_counter()
        latency_s, latency_source = self._latency()
        if state == "fresh":
            drawn = self._predicted(fcw.dst_from_src, fcp.dst_from_src, projector_from_wall, t_now, latency_s)
            self._last_drawn = drawn
        elif state == "held":
            drawn = self._last_drawn if self._last_drawn is not None else pose
        else:
            drawn = self._last_drawn = None
            self._predictor.reset()
        if self._latency_meter is not None:
            self._probe_cp = None if fcp is None else fcp.dst_from_src
            self._latency_meter.observe(t_now, self._tile_contrast)
        stage["predict"] = _ms(t_pred)  # prediction and latency probes (part of "draw" below)
        diag = Diagnostics(
            state=state,
            projector_from_wall=None if pose is None else pose.copy(),
            camera_from_wall=None if fcw is None else fcw.dst_from_src,
            camera_from_projector=None if fcp is None else fcp.dst_from_src,
            rms_px=fcw.rms_px if fcw else float("nan"),
            marker_rms_px=fcp.rms_px if fcp else float("nan"),
            tags_used=fcw.count if fcw else 0,
            markers_used=fcp.count if fcp else 0,
            tracked=tracked,
            pose_age_s=0.0
            if state == "fresh"
            else (t_now - self._last_good_t if self._last_good is not None else float("inf")),
            reason=reason,
            stage_ms=stage,
            display_projector_from_wall=None if drawn is None else drawn.copy(),
            latency_s=latency_s,
            latency_source=latency_source,
            display_time_s=t_now + (latency_s or 0.0),
            motion="" if self._fusion is None else self._fusion.state,
            mode=self._mode if state == "fresh" else "",
            calibration=self.calibrated.status,
        )
        stage["draw"] = _ms(t0)
        if before_draw is not None:
            # e.g. the RF scan path: it measures on this same camera frame and sets the content
            # and dark regions this very projector frame shows (no frame of lag)
            t1 = time.perf_counter()
            before_draw(diag)
            stage["before_draw"] = _ms(t1)
        t0 = time.perf_counter()
        if state == "fresh":  # clear of the printed tags where they will be when it is shown
            self.markers.select(drawn, self.layout, avoid_mm=self._dark_mm)
        elif self._rough is not None:
            self.markers.select(self._rough, self.layout, avoid_mm=self._dark_mm)
        leave_out = None
        if self._latency_meter is not None:
            t_pred = time.perf_counter()
            leave_out = self._latency_meter.plan(
                t_now,
                [t.id for t in self.markers.tiles],
                self._tile_contrast,
                may_probe=state == "fresh" and fcp.count >= self.config.min_markers + 3,
                eligible=lambda: self._spare_markers(fcp),
            )
            stage["predict"] += _ms(t_pred)
        self.calibrated.latency_ready = latency_s is not None
        check = self.calibrated.check_frame()
        canvas, display = self._render(drawn, leave_out, check)
        self.calibrated.next_frame(check, t_now)
        stage["draw"] += _ms(t0)
        self.frame_index += 1
        return StepResult(canvas, diag, display)

    # -- internals ----------------------------------------------------------------------------

    def undistort_px(self, points_px: np.ndarray) -> np.ndarray:
        """Camera pixels as the lens puts them -> the ideal pinhole pixels every homography of the
        session is in (``(..., 2)``; unchanged without a calibrated distortion)."""
        if self.camera_distortion is None:
            return np.asarray(points_px, dtype=np.float64)
        return undistort_px(points_px, self._K, self.camera_distortion)

    def distort_px(self, points_px: np.ndarray) -> np.ndarray:
        """Ideal pinhole camera pixels -> where the lens puts them in the frame (the inverse)."""
        if self.camera_distortion is None:
            return np.asarray(points_px, dtype=np.float64)
        return distort_px(points_px, self._K, self.camera_distortion)

    def _latency(self) -> tuple[float | None, str]:
        """The display latency in use (s, or ``None``) and its source."""
        if self.config.display_latency_s is not None:
            return float(self.config.display_latency_s), "fixed"
        if self._latency_meter is not None and self._latency_meter.latency_s is not None:
            return self._latency_meter.latency_s, "measured"
        return None, "unmeasured"

    def _predicted(
        self,
        camera_from_wall: np.ndarray,
        camera_from_projector: np.ndarray,
        projector_from_wall: np.ndarray,
        t_s: float,
        latency_s: float | None,
    ) -> np.ndarray:
        """``projector_from_wall`` at ``t_s + latency_s``: the rig's motion extrapolated.

        The camera and the projector are rigid, so over the latency ``camera_from_projector``
        changes only with the wall's depth and tilt as seen from the rig (the parallax of their
        ~0.1 m baseline at ~2 m, a fraction of a millimetre over 0.1 s of hand-held motion): it is
        held, and the predicted ``camera_from_wall`` is chained through it (equation 2).
        """
        if not self.config.predict:
            return projector_from_wall
        try:
            if isinstance(self._predictor, PosePredictor):
                wall3d_from_camera3d = self._camera_pose(camera_from_wall)
                self._predictor.update(t_s, wall3d_from_camera3d)
                if self._fusion is not None:
                    self._fusion.add_vision_pose(t_s, wall3d_from_camera3d)
                if latency_s is None or not self._predictor.ready:
                    return projector_from_wall
                pred = self._predictor.predict(t_s + latency_s)
                if self.calibrated.active:  # the projector's own pose at display time: no parallax
                    out = self.calibrated.predicted(pred)
                    return out if np.all(np.isfinite(out)) and self._plausible(out) else projector_from_wall
                r_t = pred[:3, :3].T  # camera_from_wall3d's rotation: K [r1 r2 t] of the pose
                cw = self._K @ np.column_stack((r_t[:, 0], r_t[:, 1], -r_t @ pred[:3, 3]))
            else:
                self._predictor.update(t_s, apply_homography(np.linalg.inv(camera_from_wall), self._cam_quad))
                if latency_s is None or not self._predictor.ready:
                    return projector_from_wall
                cw = _homography_4pt(self._predictor.predict(t_s + latency_s), self._cam_quad)
            out = np.linalg.solve(camera_from_projector, cw)
            out /= out[2, 2]
        except (GeometryError, np.linalg.LinAlgError, ZeroDivisionError, FloatingPointError):
            return projector_from_wall
        return out if np.all(np.isfinite(out)) and self._plausible(out) else projector_from_wall

    def _camera_pose(self, camera_from_wall: np.ndarray) -> np.ndarray:
        """``wall3d_from_camera3d`` (4x4 mm) of a pose-constrained ``camera_from_wall`` (exactly
        ``K [r1 r2 t]``, so no re-orthogonalisation is needed)."""
        b = self._K_inv @ camera_from_wall
        b *= 2.0 / (math.hypot(*b[:, 0]) + math.hypot(*b[:, 1]))
        if b[2, 2] < 0:
            b = -b
        r1, r2, t = b[:, 0], b[:, 1], b[:, 2]
        r3 = np.array(
            [r1[1] * r2[2] - r1[2] * r2[1], r1[2] * r2[0] - r1[0] * r2[2], r1[0] * r2[1] - r1[1] * r2[0]]
        )
        r = np.column_stack((r1, r2, r3))
        out = np.eye(4)
        out[:3, :3] = r.T
        out[:3, 3] = -r.T @ t
        return out

    def _spare_markers(self, fcp: PlaneFit) -> set[int]:
        """Markers seen in this frame that a latency probe may blink: without one of them the
        others still cover 1.5 times ``min_marker_coverage`` of the picture."""
        pts = fcp.src_points
        ids = fcp.ids_used
        if pts is None or len(pts) != 4 * len(ids):
            return set()
        need = 1.5 * self.config.min_marker_coverage
        out = set()
        for i, tid in enumerate(ids):
            rest = np.delete(pts, slice(4 * i, 4 * i + 4), axis=0)
            if _hull_fraction(rest, self.projector_size) >= need:
                out.add(int(tid))
        return out

    def _tile_contrast(self, tile_id: int) -> float | None:
        """A projected marker's contrast in this camera frame (linear light, its white quiet zone
        minus its black border), or ``None`` when it cannot be measured."""
        cp, linear = self._probe_cp, self.last_linear
        tile = self.markers.tile_for(tile_id)
        if cp is None or linear is None or tile is None:
            return None
        pts = self._probe_pts.get(tile)
        if pts is None:
            pts = self._probe_pts[tile] = _probe_points(tile)
        hom = pts @ cp[:, :2].T + cp[:, 2]
        if np.any(hom[:, 2] <= 0):
            return None
        cam = hom[:, :2] / hom[:, 2:]
        if self.camera_distortion is not None:
            cam = self.distort_px(cam)
        h, w = linear.shape
        ij = np.rint(cam).astype(np.int64)
        if ij.min() < 0 or ij[:, 0].max() >= w or ij[:, 1].max() >= h:
            return None
        v = linear[ij[:, 1], ij[:, 0]]
        n = len(v) // 2
        return float(v[n:].mean()) - float(v[:n].mean())

    def _estimate(self, dets: Detections) -> tuple[tuple[PlaneFit, PlaneFit, np.ndarray] | None, str]:
        cfg = self.config
        if self.camera_distortion is not None and len(dets):
            dets = Detections(dets.ids, self.undistort_px(dets.corners))
        try:
            fcw = estimate_camera_from_wall(
                self.layout, dets, self.intrinsics, cfg.reject_px, self._wall_model
            )
        except GeometryError as e:
            return None, f"wall: {e}"
        self._mode = "calibrated" if self.calibrated.active else "markers"
        if self.calibrated.active:
            return self._estimate_calibrated(fcw, dets)
        try:
            fcp = self.markers.estimate_camera_from_projector(dets, cfg.reject_px)
        except GeometryError as e:
            self.markers.shuffle()  # none seen: the tiles may all sit on printed tags; move them
            return None, f"projector markers: {e}"
        self._rough = None
        try:  # good enough to move the tiles off the printed tags, even when not to project
            rough = normalize_homography(np.linalg.solve(fcp.dst_from_src, fcw.dst_from_src))
            if self._plausible(rough):
                self._rough = rough
        except (GeometryError, np.linalg.LinAlgError):
            pass
        if fcw.count < cfg.min_wall_tags:
            return None, f"only {fcw.count} wall tag(s) usable"
        if fcp.count < cfg.min_markers:
            return None, f"only {fcp.count} projected marker(s) usable"
        coverage = _hull_fraction(fcp.src_points, self.projector_size)
        if coverage < cfg.min_marker_coverage:
            return None, f"projected markers seen cover only {coverage:.0%} of the picture"
        if fcw.rms_px > cfg.max_rms_px or fcp.rms_px > cfg.max_rms_px:
            return None, f"fit too poor (wall {fcw.rms_px:.2f} px, markers {fcp.rms_px:.2f} px RMS)"
        try:
            projector_from_wall = normalize_homography(np.linalg.solve(fcp.dst_from_src, fcw.dst_from_src))
            check_homography(projector_from_wall)
        except (GeometryError, np.linalg.LinAlgError) as e:
            return None, f"degenerate chain: {e}"
        if not self._plausible(projector_from_wall):
            return None, "estimate puts the wall behind the projector"
        return (fcw, fcp, projector_from_wall), ""

    def _estimate_calibrated(self, fcw: PlaneFit, dets: Detections):
        """The projector's pose from the camera's and the calibration (no markers needed)."""
        cfg = self.config
        if fcw.count < cfg.min_wall_tags:
            return None, f"only {fcw.count} wall tag(s) usable"
        if fcw.rms_px > cfg.max_rms_px:
            return None, f"fit too poor (wall {fcw.rms_px:.2f} px RMS)"
        try:
            fcp, projector_from_wall = self.calibrated.estimate(fcw, self.markers, dets)
            check_homography(projector_from_wall)
        except (GeometryError, np.linalg.LinAlgError) as e:
            return None, f"calibrated: {e}"
        if not self._plausible(projector_from_wall):
            return None, "estimate puts the wall behind the projector"
        self._rough = projector_from_wall
        return (fcw, fcp, projector_from_wall), ""

    def _confirmed(self, projector_from_wall: np.ndarray, t_now: float) -> bool:
        """Whether a new estimate may be shown: close to the previous one (fresh or candidate)."""
        ref, ref_t = (
            (self._last_good, self._last_good_t)
            if self._last_good is not None and t_now - self._last_good_t <= self.config.hold_s
            else (None, t_now)
        )
        if ref is None and self._candidate is not None and t_now - self._candidate[1] <= self.config.hold_s:
            ref, ref_t = self._candidate
        self._candidate = (projector_from_wall, t_now)
        if ref is None:
            return not self.config.confirm_first
        w, h = self.projector_size
        corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        try:
            a = apply_homography(np.linalg.inv(ref), corners)
            b = apply_homography(np.linalg.inv(projector_from_wall), corners)
        except np.linalg.LinAlgError:
            return False
        moved = float(np.nanmax(np.linalg.norm(a - b, axis=1)))
        # jump_mm is what the rig may move in one frame at jump_ref_fps; over a longer gap (a slow
        # camera, frames held) it may have moved further, up to 4 frames' worth
        frames = min(4.0, max(1.0, (t_now - ref_t) * self.config.jump_ref_fps))
        return bool(np.isfinite(moved) and moved <= self.config.jump_mm * frames)

    def no_frame(self, timestamp_s: float, reason: str = "no camera frame") -> StepResult:
        """What to project while the camera gives nothing (dropped out, or a stage failed):
        the last good pose until ``hold_s`` has passed, then markers only."""
        t_now = float(timestamp_s)
        self._fit_hist = []
        held = self._last_good is not None and t_now - self._last_good_t <= self.config.hold_s
        if self._latency_meter is not None:
            self._latency_meter.abort()
        drawn = (self._last_drawn if self._last_drawn is not None else self._last_good) if held else None
        canvas, display = self._render(drawn)
        latency_s, latency_source = self._latency()
        diag = Diagnostics(
            state="held" if held else "blank",
            projector_from_wall=self._last_good.copy() if held else None,
            camera_from_wall=None,
            camera_from_projector=None,
            rms_px=float("nan"),
            marker_rms_px=float("nan"),
            tags_used=0,
            markers_used=0,
            tracked=False,
            pose_age_s=t_now - self._last_good_t if self._last_good is not None else float("inf"),
            reason=reason,
            display_projector_from_wall=None if drawn is None else drawn.copy(),
            latency_s=latency_s,
            latency_source=latency_source,
            display_time_s=t_now + (latency_s or 0.0),
        )
        return StepResult(canvas, diag, display)

    def blank_frame(self) -> np.ndarray:
        """A projector frame with no content, only the markers (what to show when in doubt)."""
        frame = np.zeros((self.projector_size[1], self.projector_size[0], 3), np.uint8)
        return self.markers.stamp(frame)

    def _render(
        self, pose: np.ndarray | None, leave_out: int | None = None, check: bool = False
    ) -> tuple[np.ndarray, DisplayList]:
        """The projector frame for ``pose`` (``None``: markers only), and it as a display list;
        the marker ``leave_out`` (a latency probe) is left dark.  In calibrated mode the markers
        are shown only in a ``check`` frame, and only a few of them, off the content."""
        canvas = self._canvas
        canvas[:] = 0
        ops: list[DrawOp] = []
        dark: list[np.ndarray] = []
        if pose is not None:
            ops = compile_overlay(self._overlay, pose, self.projector_size)
            rasterize(ops, canvas)
            dark = self._dark_polygons_px(pose, ops, canvas)
            for q in dark:  # one call each: fillPoly on several polygons leaves overlaps unfilled
                cv2.fillPoly(
                    canvas, [np.round(q * 16).astype(np.int32).reshape(-1, 1, 2)], (0, 0, 0), cv2.LINE_8, 4
                )
        only = None
        if not self.calibrated.wants_markers():
            only = self.calibrated.check_tiles(self.markers, canvas) if check else set()
        self.markers.stamp(canvas, only)
        tiles = [t for t in self.markers.tiles if only is None or t.id in only]
        if leave_out is not None:
            for t, (x0, y0, x1, y1) in zip(self.markers.tiles, self.markers.tile_boxes(), strict=True):
                if t.id == leave_out:
                    canvas[y0:y1, x0:x1] = 0
            tiles = [t for t in tiles if t.id != leave_out]
        display = DisplayList(self.projector_size, ops, dark, tiles, self.markers.quiet_px)
        return canvas, display

    def _dark_polygons_px(
        self, projector_from_wall: np.ndarray, ops: list[DrawOp], canvas: np.ndarray
    ) -> list[np.ndarray]:
        # Content edges crossing a printed tag would draw false edges into it and spoil its
        # corners (and the tag is there to be seen, not lit over): keep each tag and its quiet
        # zone dark in the projector frame, and the dark regions too.  Only polygons where some
        # content was drawn are needed (the rest of the frame is black already).
        if not ops:
            return []
        boxes = np.array([op.bbox for op in ops], float)
        quads = apply_homography(projector_from_wall, self._tag_mask_quads_mm.reshape(-1, 2)).reshape(
            -1, 4, 2
        )
        lo, hi = quads.min(axis=1), quads.max(axis=1)
        ok = np.all(np.isfinite(quads), axis=(1, 2)) & np.all(np.abs(quads) < 1e6, axis=(1, 2))
        touch = (
            (lo[:, None, 0] < boxes[None, :, 2])
            & (boxes[None, :, 0] < hi[:, None, 0])
            & (lo[:, None, 1] < boxes[None, :, 3])
            & (boxes[None, :, 1] < hi[:, None, 1])
        ).any(axis=1)
        h, w = canvas.shape[:2]
        sel = ok & touch
        cand = quads[sel]
        box = np.concatenate([np.floor(lo[sel]), np.floor(hi[sel]) + 2], axis=1)
        box = np.clip(box, 0, [w, h, w, h]).astype(int).tolist()
        flat = canvas.reshape(h, w * 3)  # one channel-interleaved plane for cv2.hasNonZero
        out = []
        for q, (x0, y0, x1, y1) in zip(cand, box, strict=True):
            if x1 > x0 and y1 > y0 and cv2.hasNonZero(flat[y0:y1, 3 * x0 : 3 * x1]):  # content lit there
                out.append(q)
        for poly in self._dark_mm:
            q = apply_homography(projector_from_wall, poly)
            if np.all(np.isfinite(q)) and np.all(np.abs(q) < 1e6):
                out.append(q)
        return out

    def _plausible(self, projector_from_wall: np.ndarray) -> bool:
        # Every wall tag the picture shows must be in front of the projector (w > 0 for all of
        # the picture's area): a sign flip would draw content mirrored through the horizon.
        w, h = self.projector_size
        corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        try:
            wall_pts = apply_homography(np.linalg.inv(projector_from_wall), corners)
        except np.linalg.LinAlgError:
            return False
        if not np.all(np.isfinite(wall_pts)):
            return False
        hom = wall_pts @ projector_from_wall[2, :2] + projector_from_wall[2, 2]
        return bool(np.all(hom > 0))

    def _expected_tags(self, shape: tuple[int, int]) -> Detections | None:
        """The layout tags the last pose puts in this frame (the full search looks again, at full
        resolution, where one of them was not found), or ``None`` without a pose."""
        if not self._fit_hist:
            return None
        return self._layout_in_frame(self._fit_hist[-1][0], shape)

    def _layout_predictor(self, shape: tuple[int, int]) -> Callable[[Detections], Detections | None]:
        """For the full search: the layout tags in this frame, placed by the tags its fast pass
        found (a plane fit to 2 or more of them; ``None`` with fewer, or when they disagree)."""

        def predict(found: Detections) -> Detections | None:
            ids = [int(i) for i in found.ids]
            count = Counter(ids)
            use = [k for k, i in enumerate(ids) if i in self._wall_corners_mm and count[i] == 1]
            if len(use) < 2:
                return None
            src = np.vstack([self._wall_corners_mm[ids[k]] for k in use]).astype(np.float64)
            dst = self.undistort_px(found.corners[use]).reshape(-1, 2)
            camera_from_wall, inl = cv2.findHomography(src, dst, cv2.RANSAC, 3.0)
            if camera_from_wall is None or int(inl.sum()) < 8:
                return None  # fewer than two tags' worth agree
            return self._layout_in_frame(camera_from_wall, shape)

        return predict

    def _layout_in_frame(self, camera_from_wall: np.ndarray, shape: tuple[int, int]) -> Detections:
        """The layout tags ``camera_from_wall`` (undistorted pixels from wall mm) puts inside a
        frame of ``shape``, as distorted pixel quads."""
        h, w = shape
        quads = self.distort_px(apply_homography(camera_from_wall, self._layout_corners_mm).reshape(-1, 4, 2))
        inside = np.all(np.isfinite(quads), axis=(1, 2)) & np.all(
            (quads[..., 0] > 0) & (quads[..., 0] < w - 1) & (quads[..., 1] > 0) & (quads[..., 1] < h - 1),
            axis=1,
        )
        return Detections(np.array(self._layout_ids)[inside], quads[inside])

    def _track_refine(self, linear: np.ndarray, shape: tuple[int, int]) -> Detections | None:
        """Re-measure every layout tag and shown marker where the motion model puts it, or ``None``.

        The last two frames' homographies give the image motion (constant velocity); each tag's
        and each recently shown marker's corners are predicted through it and re-measured by the
        edge refinement, with no decoding.  Tracking counts as lost when fewer than half of the
        predicted tags, or fewer than 3 markers, are re-measured.
        """
        hist = self._fit_hist
        if not hist:
            return None
        cw, cp = hist[-1]
        if len(hist) == 2:
            cw = cw @ np.linalg.solve(hist[0][0], cw)
            cp = cp @ np.linalg.solve(hist[0][1], cp)
        h, w = shape
        tag_quads = apply_homography(cw, self._layout_corners_mm).reshape(-1, 4, 2)
        need_markers = 0 if self.calibrated.active else 3  # calibrated: the pose needs no marker
        tiles = [] if self.calibrated.active else self.markers.recent_tiles(self.markers.min_cooldown_frames)
        marker_quads = (
            apply_homography(cp, np.vstack([t.corners_px() for t in tiles])).reshape(-1, 4, 2)
            if tiles
            else np.zeros((0, 4, 2))
        )
        pred = self.distort_px(np.concatenate([tag_quads, marker_quads]))  # where they are in the frame
        ids_a = np.array(self._layout_ids + [t.id for t in tiles])
        is_tag_a = np.arange(len(pred)) < len(tag_quads)
        size = np.linalg.norm(pred[:, 1] - pred[:, 0], axis=1)
        inside = np.all(np.isfinite(pred), axis=(1, 2)) & (size > 12)
        inside &= np.all(
            (pred[..., 0] > 4) & (pred[..., 0] < w - 5) & (pred[..., 1] > 4) & (pred[..., 1] < h - 5), axis=1
        )
        n_tags, n_markers = int((inside & is_tag_a).sum()), int((inside & ~is_tag_a).sum())
        if n_tags < 4 or n_markers < need_markers:
            return None
        k = self.config.max_track_tags
        if k and n_tags > k:
            keep = _spread(pred[inside & is_tag_a].mean(axis=1), k)
            tag_idx = np.flatnonzero(inside & is_tag_a)
            inside[tag_idx] = False
            inside[tag_idx[keep]] = True
            n_tags = k
        refined, ok_corner = refine_corners(
            linear,
            pred[inside],
            iterations=2,  # tracking predictions are within ~1 px: two fine passes,
            max_shift_px=4.0,
            return_ok=True,
            coarse_first=False,
            settle_px=0.2,  # the second only where the first still moved a corner
            clipped=is_tag_a[inside],  # the print's contrast is known, the projector's is not
        )
        ok = ok_corner.all(axis=1)  # a corner that was not re-measured is stale: drop its tag
        ok &= verify_codes(linear, ids_a[inside], refined)  # and a quad showing another tag
        tags_ok = int((ok & is_tag_a[inside]).sum())
        markers_ok = int((ok & ~is_tag_a[inside]).sum())
        if tags_ok < max(4, 0.5 * n_tags) or markers_ok < need_markers:
            return None
        return Detections(ids_a[inside][ok], refined[ok])


def _probe_points(tile) -> np.ndarray:
    """Projector pixels ``(64, 2)``: 32 centres of the black border's cells, then 32 points in
    the white quiet zone beside them (0.6 cell out)."""
    c = float(tile.cell_px)
    a = np.array([tile.x0 - 0.5, tile.y0 - 0.5])
    u = (np.arange(CELLS_BLACK) + 0.5) * c
    n = CELLS_BLACK * c
    black, white = [], []
    for edge, out in ((0.5 * c, -0.6 * c), (n - 0.5 * c, n + 0.6 * c)):
        black += [np.column_stack([u, np.full_like(u, edge)]), np.column_stack([np.full_like(u, edge), u])]
        white += [np.column_stack([u, np.full_like(u, out)]), np.column_stack([np.full_like(u, out), u])]
    return a + np.vstack(black + white)


def _homography_4pt(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    """The homography ``dst_from_src`` through 4 point pairs ``(4, 2)`` (float64, exact)."""
    a = np.zeros((8, 8))
    b = np.zeros(8)
    for i, ((x, y), (u, v)) in enumerate(zip(src, dst, strict=True)):
        a[2 * i] = [x, y, 1, 0, 0, 0, -u * x, -u * y]
        a[2 * i + 1] = [0, 0, 0, x, y, 1, -v * x, -v * y]
        b[2 * i], b[2 * i + 1] = u, v
    return np.append(np.linalg.solve(a, b), 1.0).reshape(3, 3)


def _spread(points: np.ndarray, k: int) -> np.ndarray:
    """Indices of ``k`` of ``points`` ``(N, 2)`` spread over their extent (farthest-point
    sampling from the point farthest from the centroid; deterministic)."""
    d_c = np.sum((points - points.mean(axis=0)) ** 2, axis=1)
    chosen = [int(np.argmax(d_c))]
    d = np.sum((points - points[chosen[0]]) ** 2, axis=1)
    for _ in range(k - 1):
        i = int(np.argmax(d))
        chosen.append(i)
        d = np.minimum(d, np.sum((points - points[i]) ** 2, axis=1))
    return np.array(chosen)


def _hull_fraction(points_px: np.ndarray | None, size: tuple[int, int]) -> float:
    if points_px is None or len(points_px) < 3:
        return 0.0
    hull = cv2.convexHull(np.asarray(points_px, np.float32).reshape(-1, 1, 2))
    return float(cv2.contourArea(hull)) / float(size[0] * size[1])


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1000.0
