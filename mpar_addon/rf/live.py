"""The live scan path: the RF scanner's map and detections in the projection, frame by frame.

Paper §4.2 on the loop of §3.  Per camera frame (:meth:`LiveScan.step`)::

    session.step(frame, t, before_draw=scan stage)   the scan stage runs once the frame's pose is
        decided, before the session draws, on the session's own frame:
    the scanner's back tag in the session's own frame (its grey / linear-light image and its
        detections):  in the session's full detection (every ``detect_every`` frames), else
        tracked -- predicted from its last placements on the wall through this frame's
        camera_from_wall, re-measured by registration.refine_corners, its code verified by
        registration.verify_codes -- else searched for by aruco in a window around the
        prediction; not confirmed -> the frame is skipped (never fused at a guessed pose)
    pipeline.process(corners, sensor frame, camera_from_wall, projector_from_camera)
                                    -> fused wall map, live detections (equation 5)
    session.set_overlay(base + pipeline.overlay(live=True))     drawn into this projector frame
    session.set_dark_regions([scanner footprint])               idem

Timing of the dark region: projector frame ``k`` is drawn with the scanner's placement measured
in camera frame ``k`` and is seen by the camera (and lights the scanner) at frame ``k + 1``; so
the region kept dark is the scanner's footprint grown by ``dark_margin_mm`` plus how far it
moves in ``lead_frames`` (3: one, and two of slack) frames at its recent speed (in any direction:
it turns round at the end of a pass).  While the scanner is not seen the last region stays dark
for ``dark_hold_s``, so content does not light the tag while it is being re-acquired.

Frames (conventions of :mod:`mpar_addon.geometry`): ``wall_from_sensor`` 3x3 rigid mm; camera
pixels OpenCV; the scanner's tag corners ``(4, 2)`` camera px in aruco order.
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import ConfigError, GeometryError
from ..geometry import apply_homography
from ..overlay import Overlay, Polyline, Text
from ..registration import Detections, refine_corners, verify_codes
from ..rig import Intrinsics, pose_from_homography
from ..tags import tag_image
from .design import DesignedElement
from .pipeline import ScanPipeline, ScanResult
from .sensor import (
    ScannerSpec,
    ScannerTagDetector,
    SensorFrame,
    camera_from_tag_plane,
    scanner_polygon_mm,
    tag_corners_on_wall,
)

__all__ = [
    "ScannerTagTracker",
    "LiveScan",
    "LiveStep",
    "LoopScan",
    "design_overlay",
    "make_simulated",
    "run_simulated",
]


def _extrapolate(hist: list[tuple[float, np.ndarray]], t: float) -> np.ndarray:
    """2D rigid placement at time ``t`` from the recent ones ``[(t_i, wall_from_sensor_i)]``:
    a least-squares constant-velocity fit (translation and turn) over them, so that the hand's
    jitter in any one frame does not double into the prediction."""
    ts = np.array([h[0] for h in hist])
    xy = np.array([h[1][:2, 2] for h in hist])
    ang = np.unwrap([math.atan2(h[1][1, 0], h[1][0, 0]) for h in hist])
    if len(hist) >= 2 and ts[-1] - ts[0] > 1e-9:
        tc = ts - ts.mean()
        den = float(tc @ tc)
        dt = t - ts.mean()
        xy_t = xy.mean(axis=0) + dt * (tc @ (xy - xy.mean(axis=0))) / den
        a = float(ang.mean() + dt * (tc @ (ang - ang.mean())) / den)
    else:
        xy_t, a = xy[-1], float(ang[-1])
    out = np.eye(3)
    out[:2, :2] = [[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]]
    out[:2, 2] = xy_t
    return out


class ScannerTagTracker:
    """Finds the scanner's back tag in the session's frame, cheaply between full detections.

    Order: the session's detections of the frame (a full detection includes every tag in
    view, the scanner's too); else the tag predicted from its last two confirmed placements on
    the wall (constant velocity, at most ``max_age_s`` old) and this frame's ``camera_from_wall``,
    re-measured by the session's edge refinement and accepted only if all four corners were
    re-measured within ``max_shift_px`` and the code under them is the scanner's; else aruco in
    a window around the prediction; else, while no placement is recent, the whole frame every
    ``search_every`` frames.  ``how`` says which (``"detected"``, ``"tracked"``, ``"searched"``,
    ``""`` = not found); ``counts`` sums them.

    Args:
        spec: the scanner (tag id, size, place on the sensor, thickness).
        intrinsics: the camera's.
        gamma: the camera's encoding gamma (for the window search's refinement).
    """

    def __init__(
        self,
        spec: ScannerSpec,
        intrinsics: Intrinsics,
        gamma: float = 2.2,
        max_age_s: float = 0.25,
        max_shift_px: float = 4.0,
        search_every: int = 5,
        history: int = 5,
        search_px: int = 8,
        min_match: float = 0.5,
    ):
        if not isinstance(intrinsics, Intrinsics):
            raise ConfigError(
                f"intrinsics must be mpar_addon.rig.Intrinsics, got {type(intrinsics).__name__}"
            )
        self.spec = spec
        self.intrinsics = intrinsics
        #: ideal pinhole camera px -> px in the frame (the session's lens model; identity without)
        self.distort: Callable[[np.ndarray], np.ndarray] = lambda p: p
        self.max_age_s = float(max_age_s)
        self.max_shift_px = float(max_shift_px)
        self.search_every = max(1, int(search_every))
        self.history = max(1, int(history))
        self.search_px = int(search_px)
        self.min_match = float(min_match)
        # the tag's 10 x 10 cells (black square and one white cell around), cell i centred at i + 0.5
        self._cells = np.where(tag_image(spec.tag_id, 1, 1) > 127, 1.0, 0.0).astype(np.float32)
        self._window = ScannerTagDetector(spec.tag_id, gamma)
        self._hist: list[tuple[float, np.ndarray]] = []
        self._since_search = 0
        self.how = ""
        self.counts: Counter[str] = Counter()

    def predict(self, timestamp_s: float) -> np.ndarray | None:
        """``wall_from_sensor`` extrapolated to ``timestamp_s``, or ``None`` (none recent)."""
        if not self._hist or timestamp_s - self._hist[-1][0] > self.max_age_s:
            return None
        return _extrapolate(self._hist, timestamp_s)

    def recent_speed_mm_s(self) -> float:
        """The fastest the scanner moved between its recent confirmed placements (mm/s)."""
        h = self._hist
        v = [
            float(np.linalg.norm(b[1][:2, 2] - a[1][:2, 2])) / (b[0] - a[0])
            for a, b in zip(h[:-1], h[1:], strict=True)
            if b[0] > a[0]
        ]
        return max(v, default=0.0)

    def confirm(self, timestamp_s: float, wall_from_sensor: np.ndarray) -> None:
        """The pipeline placed the scanner at this frame (its placement passed the gates)."""
        t = float(timestamp_s)
        hist = [h for h in self._hist if t - h[0] <= self.max_age_s]
        self._hist = (hist + [(t, np.asarray(wall_from_sensor, np.float64))])[-self.history :]

    def reset(self) -> None:
        self._hist = []
        self._window.reset()

    def predicted_corners(self, timestamp_s: float, camera_from_wall: np.ndarray) -> np.ndarray | None:
        """``(4, 2)`` camera px where the tag should be at ``timestamp_s``, or ``None``."""
        pred = self.predict(timestamp_s)
        if pred is None:
            return None
        camera3d_from_wall3d = pose_from_homography(self.intrinsics, camera_from_wall)
        h = camera_from_tag_plane(self.intrinsics, camera3d_from_wall3d, self.spec.thickness_mm)
        quad = self.distort(apply_homography(h, tag_corners_on_wall(self.spec, pred)))
        return quad if np.all(np.isfinite(quad)) else None

    def find(
        self,
        timestamp_s: float,
        gray: np.ndarray,
        linear: np.ndarray,
        detections: Detections | None,
        camera_from_wall: np.ndarray | None,
    ) -> np.ndarray | None:
        """The tag's ``(4, 2)`` corners in this frame, or ``None`` when not confirmed.

        ``gray`` / ``linear``: the session's ``last_gray`` / ``last_linear`` of this frame;
        ``detections``: its ``last_detections``; ``camera_from_wall``: its registration (3x3).
        """
        self.how = ""
        tid = self.spec.tag_id
        if detections is not None and len(detections.ids):
            hit = np.flatnonzero(np.asarray(detections.ids) == tid)
            if hit.size:
                c = np.asarray(detections.corners[hit[0]], np.float64)
                if np.all(np.isfinite(c)):
                    return self._found("detected", c)
        pred = None
        if camera_from_wall is not None:
            try:
                pred = self.predicted_corners(timestamp_s, camera_from_wall)
            except (GeometryError, np.linalg.LinAlgError):
                pred = None
        h, w = gray.shape[:2]
        if pred is not None:
            pred = self._align(linear, pred)
        if pred is not None and np.all((pred >= 3) & (pred < [w - 4, h - 4])):
            refined, ok = refine_corners(
                linear, pred[None], iterations=2, max_shift_px=self.max_shift_px, return_ok=True
            )
            if ok.all() and verify_codes(linear, np.array([tid]), refined)[0]:
                return self._found("tracked", refined[0])
        if pred is not None:
            c = self._window.detect(gray, near_px=pred)
            if c is not None:
                return self._found("searched", c)
        elif not self._hist or self._since_search + 1 >= self.search_every:
            self._since_search = 0
            self._window.reset()
            c = self._window.detect(gray)
            if c is not None:
                return self._found("searched", c)
        else:
            self._since_search += 1
        self.counts["lost"] += 1
        return None

    def _align(self, linear: np.ndarray, pred: np.ndarray) -> np.ndarray | None:
        """Shift the predicted quad to where the tag's pattern (with its white margin) best
        matches the frame within ``search_px`` (normalised cross-correlation): the edge
        refinement captures about one cell, the hand's turn at the end of a pass moves the
        tag by more.  ``None`` when nothing there looks like the tag."""
        r = int(self.search_px)
        lo = np.floor(pred.min(axis=0)).astype(int)
        hi = np.ceil(pred.max(axis=0)).astype(int)
        side = float(np.mean(np.linalg.norm(pred - np.roll(pred, 1, axis=0), axis=1)))
        m = int(math.ceil(side / 8))  # the white margin
        x0, y0 = lo - m
        x1, y1 = hi + m + 1
        hh, ww = linear.shape
        if x0 - r < 0 or y0 - r < 0 or x1 + r > ww or y1 + r > hh or side < 8:
            return pred  # at the border: leave it to the refinement and the search
        # the expected view: the tag's cells (white margin of one cell) through the predicted quad
        cells_from_quad = cv2.getPerspectiveTransform(
            (pred - [x0, y0]).astype(np.float32), np.float32([[0.5, 0.5], [8.5, 0.5], [8.5, 8.5], [0.5, 8.5]])
        )
        tmpl = cv2.warpPerspective(
            self._cells, cells_from_quad, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0,
        )  # fmt: skip
        area = linear[y0 - r : y1 + r, x0 - r : x1 + r]
        score = cv2.matchTemplate(area, tmpl, cv2.TM_CCOEFF_NORMED)
        _, best, _, (bx, by) = cv2.minMaxLoc(score)
        if not best >= self.min_match:
            return None
        return pred + [bx - r, by - r]

    def _found(self, how: str, corners: np.ndarray) -> np.ndarray:
        self.how = how
        self.counts[how] += 1
        self._since_search = 0
        return corners


@dataclass
class LiveStep:
    """One frame of the live scan: the session's result and the scan path's.

    ``stage_ms``: the scan path's cost on top of the session step, by stage: ``tag`` (finding /
    tracking the scanner's tag), ``chain`` (its pose and equation 5), ``fusion``, ``detect``
    (incremental), ``overlay`` (building the scan overlay, when the map changed) and ``total``.
    """

    step: object  # mpar_addon.session.StepResult
    scan: ScanResult
    tag_how: str
    stage_ms: dict[str, float] = field(default_factory=dict)

    @property
    def projector_frame(self) -> np.ndarray:
        return self.step.projector_frame

    @property
    def diag(self):
        return self.step.diag


def design_overlay(designed: list[DesignedElement], color=(200, 120, 40), width_mm: float = 10.0) -> Overlay:
    """The as-designed elements as projection content (wall mm): each line run drawn solid,
    labelled with its name; the scan overlay draws its comparison over it."""
    prims: list = []
    for el in designed:
        pts = el.points_2d
        prims.append(Polyline(pts, color, width_mm, layer="design"))
        if len(pts) >= 2:
            d = pts[-1] - pts[0]
            n = np.array([-d[1], d[0]]) / max(float(np.hypot(*d)), 1e-9)
            if n[1] < 0:
                n = -n
            prims.append(Text(el.name, pts[-1] + n * 30.0 - d / max(float(np.hypot(*d)), 1e-9) * 180.0,
                              24.0, color, "design"))  # fmt: skip
    return Overlay(prims, "design")


class LiveScan:
    """The projection session and the scan pipeline on the same camera frames.

    Args:
        session: a :class:`mpar_addon.session.ProjectionSession` with the camera's intrinsics.
        pipeline: a :class:`mpar_addon.rf.pipeline.ScanPipeline` (same camera, the scanner).
        base_overlay: the content shown besides the scan (the as-designed model).
        tracker: a :class:`ScannerTagTracker` (default: made from the pipeline's scanner).
        dark_margin_mm: margin around the scanner's back face kept dark.
        lead_frames: how many frames of motion the dark region covers (3: the 1 of the module doc and two of slack for the hand turning).
        dark_hold_s: how long the last dark region stays while the scanner is not seen.
    """

    def __init__(
        self,
        session,
        pipeline: ScanPipeline,
        base_overlay: Overlay | None = None,
        tracker: ScannerTagTracker | None = None,
        dark_margin_mm: float = 15.0,
        lead_frames: float = 3.0,
        dark_hold_s: float = 1.0,
    ):
        intr = getattr(session, "intrinsics", None)
        if intr is None:
            raise ConfigError("the live scan needs the camera's intrinsics in the session (use_intrinsics)")
        if pipeline.layout is not None and pipeline.layout is not session.layout:
            if sorted(t.id for t in pipeline.layout.tags) != sorted(t.id for t in session.layout.tags):
                raise ConfigError("the scan pipeline and the session have different tag layouts")
        if pipeline.spec.tag_id in session.layout.by_id:
            raise ConfigError(f"scanner tag id {pipeline.spec.tag_id} is on the wall layout")
        self.session = session
        self.pipeline = pipeline
        self.base = base_overlay if base_overlay is not None else Overlay()
        self.tracker = tracker or ScannerTagTracker(pipeline.spec, intr, session.config.camera_gamma)
        self.tracker.distort = session.distort_px  # predictions (ideal pinhole px) -> frame px
        self.dark_margin_mm = float(dark_margin_mm)
        self.lead_frames = float(lead_frames)
        self.dark_hold_s = float(dark_hold_s)
        self._dark: list[np.ndarray] = []
        self._dark_t = -math.inf
        self._last_t: float | None = None
        self._dt = None
        self.results: list[ScanResult] = []
        self._scan_overlay = Overlay()
        session.set_overlay(self.base)
        session.set_dark_regions([])

    @property
    def intrinsics(self) -> Intrinsics:
        return self.session.intrinsics

    def step(self, frame: np.ndarray, timestamp_s: float, sensor_frame: SensorFrame | None) -> LiveStep:
        """One camera frame and the sensor frame taken with it (``None``: none came)."""
        t = float(timestamp_s)
        box: dict = {}

        def scan_stage(d) -> None:  # runs inside the session step, before it draws
            box["scan"], box["stage"] = self._scan(d, t, sensor_frame)

        res = self.session.step(frame, t, before_draw=scan_stage)
        scan, stage = box["scan"], box["stage"]
        self.results.append(scan)
        return LiveStep(res, scan, self.tracker.how, stage)

    def _scan(self, d, t: float, sensor_frame: SensorFrame | None):
        """The scan path on the session's frame: tag, chain, fusion, detection, overlay.  Runs
        before the session draws, so the content and dark region it sets show in this frame."""
        if self._last_t is not None and t > self._last_t:
            self._dt = t - self._last_t
        self._last_t = t
        stage: dict[str, float] = {}
        t0 = time.perf_counter()
        corners = None
        cfw = d.camera_from_wall
        if cfw is not None and d.camera_from_projector is not None and sensor_frame is not None:
            corners = self.tracker.find(
                t, self.session.last_gray, self.session.last_linear, self.session.last_detections, cfw
            )
            if corners is not None:  # measured in the frame as the lens shows it
                corners = self.session.undistort_px(corners)
        stage["tag"] = (time.perf_counter() - t0) * 1e3
        pfc = None
        if d.camera_from_projector is not None:
            try:
                pfc = np.linalg.inv(d.camera_from_projector)
            except np.linalg.LinAlgError:
                cfw = None  # a singular chain: no registration for this frame
        wall_pts = None
        if self.pipeline.fusion == "two_frame" and self.session.last_detections is not None:
            lay = self.session.layout.by_id
            dets = self.session.last_detections
            wall_pts = {int(i): c for i, c in zip(dets.ids, dets.corners, strict=True) if int(i) in lay}
        if sensor_frame is None:
            scan = self.pipeline.skip_frame("bad_sensor_frame", "no sensor frame with this camera frame", t)
        else:
            scan = self.pipeline.process(corners, sensor_frame, t, cfw, pfc, wall_pts)
        for k in ("chain", "fusion", "detect"):
            stage[k] = scan.stage_ms.get(k, 0.0)
        t0 = time.perf_counter()
        if scan.fused:
            self.tracker.confirm(t, scan.geometry.wall_from_sensor)
            self._set_dark(scan, t)
            self._scan_overlay = self.pipeline.overlay(live=True)
            self._apply_overlay()
        elif scan.reason_code == "implausible_pose":
            self.tracker.reset()  # what was tracked is not the scanner flat on the wall
        if not scan.fused and self._dark and t - self._dark_t > self.dark_hold_s:
            self._dark = []
            self.session.set_dark_regions([])
            self._apply_overlay()
        stage["overlay"] = (time.perf_counter() - t0) * 1e3
        stage["total"] = stage["tag"] + stage["chain"] + stage["fusion"] + stage["detect"] + stage["overlay"]
        return scan, stage

    def _apply_overlay(self) -> None:
        self.session.set_overlay(self.base.extend(self._scan_overlay))

    def _set_dark(self, scan: ScanResult, t: float) -> None:
        # The footprint grown by how far the scanner may have moved by the time the frame is seen
        # (its speed times the lead): it may as well turn round at the end of a pass.
        now = scan.geometry.wall_from_sensor
        dt = self._dt or 0.0
        ahead = self.tracker.predict(t + self.lead_frames * dt) if dt > 0 else None
        reach = 0.0 if ahead is None else float(np.linalg.norm(ahead[:2, 2] - now[:2, 2]))
        reach = max(reach, self.tracker.recent_speed_mm_s() * self.lead_frames * dt)
        hull = scanner_polygon_mm(self.pipeline.spec, now, self.dark_margin_mm + reach)
        self._dark = [hull]
        self._dark_t = t
        self.session.set_dark_regions(self._dark)  # kept unlit, and the session's markers kept off it

    # the session's other entry points, for the worker's loop
    def no_frame(self, timestamp_s: float, reason: str = "no camera frame"):
        return self.session.no_frame(timestamp_s, reason)

    def blank_frame(self) -> np.ndarray:
        return self.session.blank_frame()


class LoopScan:
    """A :class:`LiveScan` with the session's interface (``step(frame, t)``, ``no_frame``,
    ``blank_frame``, ``intrinsics``), so the worker's projection loop runs it unchanged: each
    step takes its sensor frame from ``sensor_for(t)`` (e.g. the simulated source's
    ``sensor_frame``, or the newest frame of a live scanner) and keeps the live steps' stage
    times and tag counts."""

    def __init__(self, live: LiveScan, sensor_for: Callable[[float], SensorFrame | None]):
        self.live = live
        self.sensor_for = sensor_for
        self.stage_ms: dict[str, list[float]] = {}
        self.fused_stage_ms: dict[str, list[float]] = {}
        self.session_ms: list[float] = []

    @property
    def intrinsics(self) -> Intrinsics:
        return self.live.intrinsics

    def step(self, frame: np.ndarray, timestamp_s: float | None = None):
        t = 0.0 if timestamp_s is None else float(timestamp_s)
        t0 = time.perf_counter()
        out = self.live.step(frame, t, self.sensor_for(t))
        self.session_ms.append((time.perf_counter() - t0) * 1e3 - out.stage_ms["total"])
        for k, v in out.stage_ms.items():
            self.stage_ms.setdefault(k, []).append(v)
            if out.scan.fused:
                self.fused_stage_ms.setdefault(k, []).append(v)
        return out.step

    def no_frame(self, timestamp_s: float, reason: str = "no camera frame"):
        return self.live.no_frame(timestamp_s, reason)

    def blank_frame(self) -> np.ndarray:
        return self.live.blank_frame()


def make_simulated(
    n_frames: int = 300,
    seed: int = 0,
    *,
    sim_options: dict | None = None,
    covered_frames=(),
    designed: list[DesignedElement] | None = None,
    session_config=None,
    source_kw: dict | None = None,
    **pipeline_kw,
) -> tuple[LiveScan, object]:
    """The live scan on the simulated rig: ``(live, source)``.

    ``source`` is a :class:`mpar_addon.rf.sim_sweep.LiveSweepSource` (the scanner sweeping the
    default scene's hidden pipes, ``covered_frames``: frames where a hand covers its tag);
    ``live`` a :class:`LiveScan` of a real :class:`~mpar_addon.session.ProjectionSession` (the
    simulated camera's intrinsics) and a :class:`ScanPipeline` over the sweep (map: the sweep
    rectangle + 200 mm), compared with ``designed`` (default
    :func:`mpar_addon.rf.sim_sweep.default_design`), the design drawn as the base content.
    """
    from ..session import ProjectionSession
    from .sim_sweep import LiveSweepSource, default_design

    source = LiveSweepSource(
        n_frames=n_frames,
        seed=seed,
        sim_options=sim_options,
        covered_frames=covered_frames,
        **(source_kw or {}),
    )
    designed = default_design() if designed is None else list(designed)
    x0, y0, x1, y1 = source.sweep.sweep_rect
    pipeline_kw.setdefault("map_rect_mm", (x0 - 200.0, y0 - 200.0, x1 + 200.0, y1 + 200.0))
    pipeline_kw.setdefault("started_utc", "2024-01-01T00:00:00Z")
    pipeline_kw.setdefault("detect_every", 3)
    rig = source.rig
    pipeline = ScanPipeline(
        rig.camera, source.spec, source.layout, designed=designed, projector_size=rig.projector.size,
        **pipeline_kw,
    )  # fmt: skip
    session = ProjectionSession(source.layout, rig.projector.size, rig.camera, None, session_config)
    return LiveScan(session, pipeline, design_overlay(designed)), source


def run_simulated(
    live: LiveScan, source, on_step: Callable[[LiveStep, object], None] | None = None
) -> list[LiveStep]:
    """Run the closed loop to the source's end: each camera frame is rendered with the previous
    projector frame; ``on_step(step, source)`` is called after each frame (the source still
    holds that frame's truth).  Returns the steps (their projector frames are not kept)."""
    steps = []
    for image, t in source:
        st = live.step(image, t, source.sensor_frame(t))
        source.observe_output(st.projector_frame.copy())
        if on_step is not None:
            on_step(st, source)
        steps.append(LiveStep(None, st.scan, st.tag_how, st.stage_ms))
    return steps
