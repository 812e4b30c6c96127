"""The scan path of the RF-scanner feature: tag pose -> equation 5 -> fusion -> detection -> output.

One :class:`ScanPipeline` per wall and sweep::

    pipeline = ScanPipeline(camera_intrinsics, ScannerSpec(), layout)
    for each frame:
        result = pipeline.process(camera_frame_or_tag_corners, sensor_frame, t,
                                  camera_from_wall, projector_from_camera)
        session.set_overlay(base_overlay.extend(pipeline.overlay()))
    pipeline.save("scan.rfmap.npz")                       # reload with ScanPipeline.load
    pipeline.write_log("scan.json"); pipeline.write_log("scan.csv")
    pipeline.bim_save("model.ifc", "model_scanned.ifc", wall_frame)

Per frame (:meth:`ScanPipeline.process`), in this order, any failure skips the frame with a
reason and fuses nothing (``ScanResult.status == "skipped"``; the counts are in
:attr:`ScanPipeline.skipped`):

* ``no_registration``: the session had no ``camera_from_wall`` for the frame;
* ``bad_sensor_frame``: wrong shape, NaN / inf, bad confidence;
* ``timestamp``: not finite, or not after the last fused frame;
* ``tag_not_visible``: the scanner's back tag is not in the camera frame (never fused at a
  guessed or an old pose);
* ``implausible_pose``: the tag's pose puts the scanner tilted or off the wall;
* ``outside_map``: the scan lies outside the map's rectangle.

Fusion ``"map"`` (default) writes every scan into a :class:`~mpar_addon.rf.fusion.WallMap`;
``"two_frame"`` is the paper's fusion in the projector image
(:class:`~mpar_addon.rf.fusion.TwoFrameFusion`), kept for comparison (``bench/bench_rf.py``
measures both).  Outputs are deterministic: the same recording gives the same map, detections,
log and model, byte for byte on one machine (no wall-clock time is written unless given as
``started_utc``).
"""

from __future__ import annotations

import datetime as _dt
import json
import math
import time
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError, GeometryError, ScanError
from ..fileio import atomic_write_image, atomic_write_json, atomic_write_text
from ..geometry import normalize_homography
from ..overlay import Overlay, Polyline, Raster, Text
from ..rig import Intrinsics
from ..tags import TagLayout
from ..wall import WallFrame
from .channels import DetectionChannels, band_summary
from .design import Comparison, DesignedElement, compare_with_design
from .detections import Detection, DetectParams
from .fusion import MapGeometry, TwoFrameFusion, WallMap, interframe_homography, sensor_window
from .records import add_simple_pset, detections_to_records, log_csv_text
from .sensor import (
    ScanGeometry,
    ScannerSpec,
    ScannerTagDetector,
    SensorFrame,
    given_pose_geometry,
    pose_sigma_mm,
    scan_geometry,
    scanner_polygon_mm,
    validate_bands,
    validate_sensor_image,
)

__all__ = [
    "ScanPipeline",
    "ScanResult",
    "FUSION_METHODS",
    "detections_to_records",
    "replay",
    "run_simulated_scan",
    "load_log",
]

FUSION_METHODS = ("map", "two_frame")
LOG_FORMAT = "mpar-rf-scan-log"

# overlay colours, BGR
_BLACK = (0, 0, 0)
_GREEN, _ORANGE, _RED, _CYAN, _GREY, _WHITE = (
    (80, 255, 80),
    (0, 160, 255),
    (60, 60, 255),
    (255, 210, 40),
    (150, 150, 150),
    (255, 255, 255),
)
_STATUS_COLOR = {"agrees": _GREEN, "offset": _ORANGE, "unexpected": _RED}


@dataclass
class ScanResult:
    """What :meth:`ScanPipeline.process` did with one frame.

    Attributes:
        status: ``"fused"`` or ``"skipped"``.
        reason_code: ``""`` when fused, else one of the codes in the module docstring.
        reason: a one-line human message.
        timestamp_s: the frame's time.
        geometry: the placement (wall_from_sensor, camera_from_sensor, projector_from_image of
            equation 5, tilt, gap) when the chain was computed.
        tag_corners_px: ``(4, 2)`` camera px of the scanner tag when found.
        detections: the current detections (after this frame).
        stage_ms: wall-clock milliseconds per stage (``tag``, ``chain``, ``fusion``, ``detect``).
    """

    status: str
    reason_code: str
    reason: str
    timestamp_s: float
    geometry: ScanGeometry | None = None
    tag_corners_px: np.ndarray | None = None
    detections: list[Detection] = field(default_factory=list)
    stage_ms: dict[str, float] = field(default_factory=dict)

    @property
    def fused(self) -> bool:
        return self.status == "fused"

    def scanner_polygon_mm(self, spec: ScannerSpec, margin_mm: float = 15.0) -> np.ndarray | None:
        """``(4, 2)`` wall mm: the scanner's back face (``spec.body_mm``, grown by ``margin_mm``)
        where this frame placed it, for the session to keep unlit so that the projected content
        does not cover the scanner's tag; ``None`` when the frame had no placement."""
        if self.geometry is None:
            return None
        return scanner_polygon_mm(spec, self.geometry.wall_from_sensor, margin_mm)


def _default_rect(layout: TagLayout | None, margin_mm: float = 150.0) -> tuple[float, float, float, float]:
    if layout is None or not layout.tags:
        raise ConfigError("ScanPipeline needs map_rect_mm or a tag layout to place the map")
    c = layout.all_corners_mm()
    lo, hi = c.min(axis=0) - margin_mm, c.max(axis=0) + margin_mm
    return (float(lo[0]), float(lo[1]), float(hi[0]), float(hi[1]))


def _iso_utc(started_utc: str | None, offset_s: float | None) -> str | None:
    if started_utc is None or offset_s is None:
        return None
    try:
        t0 = _dt.datetime.fromisoformat(started_utc.replace("Z", "+00:00"))
    except ValueError:
        raise ConfigError(f"started_utc {started_utc!r} is not an ISO 8601 time") from None
    return (t0 + _dt.timedelta(seconds=float(offset_s))).isoformat().replace("+00:00", "Z")


class ScanPipeline:
    """Fuses an RF scanner's frames into a wall map and finds utilities in it.

    Args:
        camera: the rig camera's intrinsics (from its calibration, :mod:`mpar_addon.calibrate`).
        spec: the scanner (default: a Walabot with its 21 x 21 px arena, tag 530 on its back).
        layout: the wall's tag layout: checked against the scanner tag id, and gives the map's
            default extent (its tags' bounding box + 150 mm).
        map_rect_mm: ``[x0, y0, x1, y1]`` wall mm of the map (overrides the layout's extent).
        mm_per_px: map resolution (4 mm: finer than the sensor's 6 mm samples, and the detector's
            working grid, so detection reads the map without resampling).
        fusion: ``"map"`` (global wall map, default) or ``"two_frame"`` (the paper's).
        rule: ``"mean"`` (confidence-weighted, default), ``"max"`` or ``"latest"``.
        pose_method: ``"on_wall"`` (default) or ``"free"`` (the paper's 6-DoF tag pose), see
            :mod:`mpar_addon.rf.sensor`.
        projector_size: ``(width, height)`` of the projector (two-frame fusion's canvas).
        designed: as-designed elements on this wall, to compare with.
        detect_params: detector settings.
        detect_every: re-run detection every N fused frames (1 = every frame).
        started_utc: ISO 8601 UTC time of timestamp 0 (written into the log and the model).
        max_tilt_deg, max_gap_mm: pose plausibility gates.
    """

    def __init__(
        self,
        camera: Intrinsics,
        spec: ScannerSpec | None = None,
        layout: TagLayout | None = None,
        *,
        map_rect_mm: tuple[float, float, float, float] | None = None,
        mm_per_px: float = 4.0,
        fusion: str = "map",
        rule: str = "mean",
        pose_method: str = "on_wall",
        projector_size: tuple[int, int] = (1920, 1080),
        designed: list[DesignedElement] | tuple = (),
        detect_params: DetectParams | None = None,
        detect_every: int = 1,
        started_utc: str | None = None,
        max_tilt_deg: float = 20.0,
        max_gap_mm: float = 25.0,
        depth_bands: int | None = None,
        max_pose_sigma_mm: float = 10.0,
    ):
        if not isinstance(camera, Intrinsics):
            raise ConfigError(f"camera must be mpar_addon.rig.Intrinsics, got {type(camera).__name__}")
        self.camera = camera
        self.spec = spec or ScannerSpec()
        if layout is not None and self.spec.tag_id in layout.by_id:
            raise ConfigError(
                f"scanner tag id {self.spec.tag_id} is also on the wall layout; give the scanner its own id"
            )
        if fusion not in FUSION_METHODS:
            raise ConfigError(f"fusion {fusion!r} is not one of {', '.join(FUSION_METHODS)}")
        if pose_method not in ("on_wall", "free"):
            raise ConfigError(f"pose_method {pose_method!r} is not 'on_wall' or 'free'")
        if int(detect_every) < 1:
            raise ConfigError(f"detect_every must be >= 1, got {detect_every}")
        _iso_utc(started_utc, 0.0)  # validates
        self.layout = layout
        self.fusion = fusion
        self.pose_method = pose_method
        self.projector_size = (int(projector_size[0]), int(projector_size[1]))
        self.designed = list(designed)
        self.detect_params = detect_params or DetectParams()
        self.detect_every = int(detect_every)
        self.started_utc = started_utc
        self.max_tilt_deg = float(max_tilt_deg)
        self.max_gap_mm = float(max_gap_mm)
        self.map = WallMap(
            MapGeometry(tuple(map_rect_mm) if map_rect_mm is not None else _default_rect(layout), mm_per_px),
            rule,
        )
        self.two_frame = TwoFrameFusion(self.projector_size, rule) if fusion == "two_frame" else None
        self._pending_seed: WallMap | None = None
        self.tag_detector = ScannerTagDetector(self.spec.tag_id)
        self._window = sensor_window(self.spec.shape)
        self.skipped: Counter[str] = Counter()
        self.n_fused = 0
        self.last_timestamp_s: float | None = None
        self._detections: list[Detection] = []
        self._detections_at = -1  # n_fused when last detected
        if depth_bands is not None and int(depth_bands) < 0:
            raise ConfigError(f"depth_bands must be >= 0, got {depth_bands}")
        if fusion == "two_frame" and depth_bands:
            raise ConfigError("depth bands need the global map (fusion='map')")
        # depth bands: fixed here, or by the first frame that carries them (None)
        self.depth_bands = None if depth_bands is None else int(depth_bands)
        if fusion == "two_frame":
            self.depth_bands = 0
        self.channels = (
            DetectionChannels(self.spec, self.map.geometry, rule, self.detect_params, self.depth_bands)
            if self.depth_bands is not None
            else None
        )
        self.max_pose_sigma_mm = float(max_pose_sigma_mm)
        self.pose_sources: Counter[str] = Counter()
        self._pose_sigmas: list[float] = []
        self._prev_reg: tuple[np.ndarray, np.ndarray, dict | None] | None = (
            None  # two-frame's last aligned frame
        )
        self._last_projector_from_wall: np.ndarray | None = None
        self._live_overlay: tuple[tuple, Overlay] | None = None
        self._live_comps: tuple[list, list] | None = None
        self._live_img: tuple | None = None  # (key, full-map BGR image, n_fused at rescale, (vmin, vmax))
        self._live_changed: tuple[int, int, int, int] | None = None
        #: the live overlay's map colour scale is refreshed every this many fused frames
        self.live_rescale_every = 10

    @property
    def rule(self) -> str:
        return self.map.rule

    # -- per frame ------------------------------------------------------------------------

    def _skip(self, code: str, msg: str, t: float, stage: dict, corners=None, geom=None) -> ScanResult:
        self.skipped[code] += 1
        return ScanResult("skipped", code, msg, t, geom, corners, self._detections, stage)

    def skip_frame(self, reason_code: str, reason: str, timestamp_s: float) -> ScanResult:
        """Count a frame the caller could not give to :meth:`process` (e.g. no sensor frame came
        with the camera frame) as skipped; nothing is fused."""
        return self._skip(str(reason_code), str(reason), float(timestamp_s), {})

    def process(
        self,
        camera: np.ndarray | None,
        sensor_frame: SensorFrame | np.ndarray,
        timestamp_s: float | None = None,
        camera_from_wall: np.ndarray | None = None,
        projector_from_camera: np.ndarray | None = None,
        wall_points_px: dict[int, np.ndarray] | None = None,
    ) -> ScanResult:
        """Fuse one sensed frame.

        Args:
            camera: the camera frame (``(H, W)`` grey or ``(H, W, 3)`` BGR uint8) in which to find
                the scanner's back tag, or the tag's ``(4, 2)`` corners already found by the
                session's detection pass (aruco order), or ``None`` if not seen.
            sensor_frame: a :class:`~mpar_addon.rf.sensor.SensorFrame`, or a bare ``(H, W)`` image.
            timestamp_s: the frame's time; defaults to the sensor frame's.
            camera_from_wall: 3x3 wall mm -> camera px of this camera frame (the session's).
            projector_from_camera: 3x3 camera px -> projector px (via the wall) of this frame;
                needed for equation 5's ``projector_from_image`` and the two-frame fusion.
            wall_points_px: ``{wall tag id: (4, 2) camera px}``: lets the two-frame fusion
                estimate the inter-frame homography by DLT between frames, as the paper does
                (otherwise it is taken from the two frames' registrations).
        """
        stage: dict[str, float] = {}
        if not isinstance(sensor_frame, SensorFrame):
            sensor_frame = SensorFrame(
                sensor_frame, float("nan") if timestamp_s is None else float(timestamp_s)
            )
        t = float(sensor_frame.timestamp_s if timestamp_s is None else timestamp_s)
        if camera_from_wall is None:
            return self._skip("no_registration", "no wall registration for this frame", t, stage)
        try:
            camera_from_wall = normalize_homography(camera_from_wall)
            if projector_from_camera is not None:
                projector_from_camera = normalize_homography(projector_from_camera)
        except GeometryError as e:
            return self._skip("no_registration", f"unusable registration: {e}", t, stage)
        if projector_from_camera is not None:
            m = projector_from_camera @ camera_from_wall
            self._last_projector_from_wall = (
                m / m[2, 2] if abs(m[2, 2]) > 1e-12 else self._last_projector_from_wall
            )
        if self.two_frame is not None:
            t0 = time.perf_counter()
            msg = self._advance_two_frame(camera_from_wall, projector_from_camera, wall_points_px)
            stage["fusion"] = _ms(t0)
            if msg:
                return self._skip("no_registration", msg, t, stage)
        checked = self._check_frame(sensor_frame, t, stage)
        if isinstance(checked, ScanResult):
            return checked

        t0 = time.perf_counter()
        corners = self._tag_corners(camera)
        stage["tag"] = _ms(t0)
        if corners is None:
            return self._skip(
                "tag_not_visible", f"scanner tag {self.spec.tag_id} not visible: frame skipped", t, stage
            )

        t0 = time.perf_counter()
        try:
            geom = scan_geometry(
                self.camera,
                self.spec,
                corners,
                camera_from_wall,
                projector_from_camera,
                self.pose_method,
                self.max_tilt_deg,
                self.max_gap_mm,
                inputs_checked=True,
            )
        except (ScanError, GeometryError) as e:
            stage["chain"] = _ms(t0)
            return self._skip("implausible_pose", f"scanner pose rejected: {e}", t, stage, corners)
        stage["chain"] = _ms(t0)

        res = self._fuse(geom, checked, t, stage, corners)
        if res.fused:
            self.pose_sources["tag"] += 1
        return res

    def _check_frame(self, sensor_frame: SensorFrame, t: float, stage: dict):
        """The frame's arrays validated ``(image, depth, bands, band_depth, confidence)``, or the
        skip's :class:`ScanResult`."""
        try:
            image = validate_sensor_image(sensor_frame.image, self.spec)
            depth = None
            if sensor_frame.depth_mm is not None:
                depth = validate_sensor_image(sensor_frame.depth_mm, self.spec, "sensor depth channel")
            conf = float(sensor_frame.confidence)
            if not (math.isfinite(conf) and 0.0 <= conf <= 1.0):
                raise ScanError(f"sensor frame confidence {conf} is not in 0..1")
            bands = band_depth = None
            if sensor_frame.bands is not None:
                k = len(sensor_frame.bands) if self.depth_bands is None else self.depth_bands
                if k == 0:
                    raise ScanError("sensor frame carries depth bands, this scan fuses none (depth_bands=0)")
                bands = validate_bands(sensor_frame.bands, self.spec, k)
                if sensor_frame.band_depth_mm is not None:
                    band_depth = validate_bands(
                        sensor_frame.band_depth_mm, self.spec, k, "sensor band depths"
                    )
            elif self.depth_bands:
                raise ScanError(f"sensor frame has no depth bands, this scan fuses {self.depth_bands}")
        except ScanError as e:
            return self._skip("bad_sensor_frame", str(e), t, stage)
        if not math.isfinite(t):
            return self._skip("timestamp", "sensor frame has no valid timestamp", t, stage)
        if self.last_timestamp_s is not None and t <= self.last_timestamp_s:
            return self._skip(
                "timestamp",
                f"timestamp {t:.6f} s is not after the last fused frame ({self.last_timestamp_s:.6f} s)",
                t,
                stage,
            )
        return image, depth, bands, band_depth, conf

    def _fuse(self, geom: ScanGeometry, checked: tuple, t: float, stage: dict, corners=None, pose_weight=1.0):
        """Fuse a validated frame placed by ``geom``; then detection (incremental)."""
        image, depth, bands, band_depth, conf = checked
        t0 = time.perf_counter()
        weight = self._window * np.float32(conf * pose_weight)
        if self.two_frame is not None:
            if geom.projector_from_image is None:
                return self._skip(
                    "no_registration", "two-frame fusion needs projector_from_camera", t, stage, corners, geom
                )
            ok = self.two_frame.add(image, geom.projector_from_image, weight, depth, t)
        else:
            if self.channels is None:  # the first frame decides: depth bands or not
                self.depth_bands = 0 if bands is None else len(bands)
                self.channels = DetectionChannels(
                    self.spec, self.map.geometry, self.rule, self.detect_params, self.depth_bands
                )
            ok = self.map.add(image, geom.wall_from_image, weight, depth, t)
            if ok and bands is not None:
                self.channels.add_bands(bands, band_depth, geom.wall_from_image, weight, t)
            if ok:
                r = self.map.last_roi
                self.channels.mark_changed(r)
                self._live_changed = _union(self._live_changed, r)
        stage["fusion"] = stage.get("fusion", 0.0) + _ms(t0)
        if not ok:
            return self._skip("outside_map", "scan lies outside the map area", t, stage, corners, geom)
        self.n_fused += 1
        self.last_timestamp_s = t

        t0 = time.perf_counter()
        if (self.n_fused - 1) % self.detect_every == 0:
            self._detect(incremental=True)
        stage["detect"] = _ms(t0)
        return ScanResult("fused", "", "", t, geom, corners, self._detections, stage)

    def process_pose(
        self,
        sensor_frame: SensorFrame | np.ndarray,
        timestamp_s: float | None = None,
        *,
        wall_from_sensor: np.ndarray | None = None,
        camera_from_sensor: np.ndarray | None = None,
        camera_from_wall: np.ndarray | None = None,
        projector_from_camera: np.ndarray | None = None,
        sigma_mm: float | None = None,
        sigma_deg: float | None = None,
        covariance: np.ndarray | None = None,
        source: str = "tracker",
    ) -> ScanResult:
        """Fuse one sensed frame placed by any tracker (robot arm, total station, the rig's own
        tracking) instead of the scanner's tag.

        Args:
            sensor_frame: as for :meth:`process`.
            timestamp_s: the frame's time (default: the sensor frame's).
            wall_from_sensor: 3x3 rigid, sensor mm -> wall mm (the sensing plane on the wall),
                or a 4x4 ``wall3d_from_sensor3d`` (refused when tilted or off the wall beyond
                the pipeline's ``max_tilt_deg`` / ``max_gap_mm``).
            camera_from_sensor: instead, 3x3 sensor mm -> camera px, with ``camera_from_wall``.
            camera_from_wall, projector_from_camera: this frame's registration, for equation 5's
                ``projector_from_image`` (optional with ``wall_from_sensor``).
            sigma_mm, sigma_deg: the pose's one-sigma uncertainty on the wall (position per
                axis, rotation about the normal); or ``covariance``: 3x3 of (x mm, y mm, angle
                rad).  Required.
            source: a name for the log (``pose_sources`` counts frames by it).

        The uncertainty weights the fusion: the frame's weight is multiplied by
        ``1 / (1 + s^2 / b^2)``, ``s`` the placement's rms error over the arena (position and
        rotation times the arena's rms radius), ``b`` the beam's sigma at the near end of the
        depth range (an error well under the beam blurs nothing); a pose with ``s`` over
        ``max_pose_sigma_mm`` is skipped (``pose_uncertain``).

        Raises:
            ConfigError: no uncertainty given, or a negative / non-finite one; neither or both
                of ``wall_from_sensor`` and ``camera_from_sensor``.
        """
        s_eff = pose_sigma_mm(self.spec, sigma_mm, sigma_deg, covariance)
        if (wall_from_sensor is None) == (camera_from_sensor is None):
            raise ConfigError("process_pose needs exactly one of wall_from_sensor and camera_from_sensor")
        stage: dict[str, float] = {}
        if not isinstance(sensor_frame, SensorFrame):
            sensor_frame = SensorFrame(
                sensor_frame, float("nan") if timestamp_s is None else float(timestamp_s)
            )
        t = float(sensor_frame.timestamp_s if timestamp_s is None else timestamp_s)
        checked = self._check_frame(sensor_frame, t, stage)
        if isinstance(checked, ScanResult):
            return checked
        t0 = time.perf_counter()
        try:
            geom = given_pose_geometry(
                self.spec, wall_from_sensor, camera_from_sensor, camera_from_wall, projector_from_camera,
                self.max_tilt_deg, self.max_gap_mm,
            )  # fmt: skip
        except (ScanError, GeometryError) as e:
            stage["chain"] = _ms(t0)
            return self._skip("implausible_pose", f"scanner pose rejected: {e}", t, stage)
        stage["chain"] = _ms(t0)
        if s_eff > self.max_pose_sigma_mm:
            return self._skip(
                "pose_uncertain",
                f"pose uncertain by {s_eff:.1f} mm over the arena (limit {self.max_pose_sigma_mm:g})",
                t, stage, None, geom,
            )  # fmt: skip
        if projector_from_camera is not None and camera_from_wall is not None:
            m = normalize_homography(projector_from_camera) @ normalize_homography(camera_from_wall)
            self._last_projector_from_wall = m / m[2, 2]
        b = float(self.spec.beam_sigma_mm(self.spec.depth_range_mm[0]))
        res = self._fuse(geom, checked, t, stage, None, 1.0 / (1.0 + (s_eff / b) ** 2))
        if res.fused:
            self.pose_sources[str(source)] += 1
            self._pose_sigmas.append(s_eff)
        return res

    def _tag_corners(self, camera) -> np.ndarray | None:
        if camera is None:
            return None
        arr = np.asarray(camera)
        if arr.shape == (4, 2):
            arr = arr.astype(np.float64)
            return arr if np.all(np.isfinite(arr)) else None
        if arr.shape == (1, 4, 2) or arr.shape == (4, 1, 2):
            return arr.reshape(4, 2).astype(np.float64)
        return self.tag_detector.detect(arr)

    def _advance_two_frame(self, camera_from_wall, projector_from_camera, wall_points_px) -> str:
        """Warp the two-frame canvas into this frame; returns an error message or ``""``."""
        if projector_from_camera is None:
            return "two-frame fusion needs projector_from_camera"
        if self._pending_seed is not None:
            self.two_frame.seed_from_map(self._pending_seed, projector_from_camera @ camera_from_wall)
            self._pending_seed = None
        elif self._prev_reg is not None:
            prev_cfw, prev_pfc, prev_pts = self._prev_reg
            camera_now_from_camera_prev = None
            if wall_points_px and prev_pts:
                try:
                    camera_now_from_camera_prev = interframe_homography(prev_pts, wall_points_px)
                except GeometryError:
                    camera_now_from_camera_prev = None
            if camera_now_from_camera_prev is None:
                camera_now_from_camera_prev = camera_from_wall @ np.linalg.inv(prev_cfw)
            projector_now_from_projector_prev = (
                projector_from_camera @ camera_now_from_camera_prev @ np.linalg.inv(prev_pfc)
            )
            self.two_frame.advance(projector_now_from_projector_prev)
        self._prev_reg = (
            camera_from_wall,
            projector_from_camera,
            dict(wall_points_px) if wall_points_px else None,
        )
        return ""

    # -- results --------------------------------------------------------------------------

    def fused_map(self) -> WallMap:
        """The fused map in wall coordinates (for two-frame fusion: resampled from its canvas)."""
        if self.two_frame is None:
            return self.map
        if self._last_projector_from_wall is None:
            return WallMap(self.map.geometry, self.rule)
        return self.two_frame.to_wall_map(self.map.geometry, np.linalg.inv(self._last_projector_from_wall))

    def _detect(self, incremental: bool = False) -> None:
        # live: only what the last scans changed is recomputed; results: a full pass
        if self.channels is None:
            self._detections = []
        elif incremental and self.two_frame is None:
            self._detections = self.channels.detect_live(self.map)
        else:
            self._detections = self.channels.detect_full(self.fused_map())
        self._detections_at = self.n_fused if not incremental else -1

    def detections(self) -> list[Detection]:
        """The detections of the whole map by a full detection pass (what logs, saves and the
        model get; the live ones of :meth:`process` come from incremental passes, and agree with
        them up to the noise estimate's refresh)."""
        if self._detections_at != self.n_fused:
            self._detect()
        return list(self._detections)

    def _scanned(self, points_mm: np.ndarray) -> np.ndarray:
        m = self.fused_map()
        px = points_mm @ m.geometry.map_from_wall[:2, :2].T + m.geometry.map_from_wall[:2, 2]
        ij = np.round(px).astype(int)
        h, w = m.geometry.shape
        ok = (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        out = np.zeros(len(points_mm), bool)
        wgt = m.accumulators[..., 1]
        out[ok] = wgt[ij[ok, 1], ij[ok, 0]] > self.detect_params.min_weight
        return out

    def comparisons(self) -> list[Comparison]:
        """Detections against the as-designed elements (see :func:`~mpar_addon.rf.design.compare_with_design`)."""
        return compare_with_design(self.detections(), self.designed, self._scanned)

    def scan_time_utc(self) -> str | None:
        return _iso_utc(self.started_utc, self.last_timestamp_s)

    def overlay(
        self,
        show_map: bool = True,
        label_height_mm: float = 22.0,
        map_gain: float = 0.75,
        live: bool = False,
    ) -> Overlay:
        """The scan as wall content: the fused map (a Raster over its observed part, dimmed by
        ``map_gain``), the detections coloured by their agreement with the design (green agrees,
        orange offset, red unexpected; with a dark edge, so that they stand out on the map) with
        depth and confidence labels, and the designed elements dashed (cyan, red where missing,
        grey where not scanned).

        ``live``: for every frame of a live scan -- the live detections of the last
        :meth:`process` (no full detection pass), and the same overlay again while nothing new
        was fused."""
        key = (self.n_fused, bool(show_map), float(label_height_mm), float(map_gain))
        if live and self._live_overlay is not None and self._live_overlay[0] == key:
            return self._live_overlay[1]
        prims: list = []
        m = self.fused_map()
        bbox = m.observed_bbox()
        if show_map and bbox is not None:
            x0, y0, x1, y1 = bbox
            if live and self.two_frame is None:
                img = self._live_map_image(bbox, float(map_gain))
            else:
                img = m.to_bgr(bbox=bbox)
                if map_gain != 1.0:
                    img = cv2.convertScaleAbs(img, alpha=float(map_gain))
            g = m.geometry
            s = g.mm_per_px
            rect = (
                g.rect_mm[0] + x0 * s,
                g.rect_mm[3] - y1 * s,
                g.rect_mm[0] + x1 * s,
                g.rect_mm[3] - y0 * s,
            )
            prims.append(Raster(img, rect, "rf_map"))
        if live:  # the live detections change only when detection ran
            if self._live_comps is None or self._live_comps[0] is not self._detections:
                comps = compare_with_design(list(self._detections), self.designed, self._scanned)
                self._live_comps = (self._detections, comps)
            comps = self._live_comps[1]
        else:
            comps = self.comparisons()
        for c in comps:
            if c.element is not None and c.element.kind == "line":
                color = {"missing": _RED, "not_scanned": _GREY}.get(c.status, _CYAN)
                prims.append(Polyline(c.element.points_2d, color, 3.0, dashed=True, layer="rf_design"))
        for c in comps:
            d = c.detection
            if d is None:
                continue
            color = _STATUS_COLOR.get(c.status, _WHITE) if self.designed else _GREEN
            label = (
                f"{d.id} {d.depth_mm:.0f} mm {d.confidence:.0%}"
                if math.isfinite(d.depth_mm)
                else f"{d.id} {d.confidence:.0%}"
            )
            if d.kind == "line":
                prims.append(Polyline(d.points_mm, _BLACK, 14.0, layer="rf_detections"))  # unlit edge
                prims.append(Polyline(d.points_mm, color, 6.0, layer="rf_detections"))
                nrm = np.array([-d.direction[1], d.direction[0]])
                anchor = d.center_mm + nrm * 18.0
            else:
                a = np.linspace(0, 2 * np.pi, 24, endpoint=False)
                circle = d.points_mm[0] + 18.0 * np.stack([np.cos(a), np.sin(a)], axis=1)
                prims.append(Polyline(circle, _BLACK, 10.0, closed=True, layer="rf_detections"))
                prims.append(Polyline(circle, color, 4.0, closed=True, layer="rf_detections"))
                anchor = d.points_mm[0] + np.array([24.0, 24.0])
            if c.status in ("offset", "unexpected") and self.designed:
                label += " !" if c.status == "offset" else " ?"
            prims.append(Text(label, anchor, label_height_mm, color, "rf_detections"))
        out = Overlay(prims, "rf_scan")
        if live:
            self._live_overlay = (key, out)
        return out

    def _live_map_image(self, bbox: tuple[int, int, int, int], gain: float) -> np.ndarray:
        """The map's false-colour image over ``bbox`` for the live overlay, updated where the
        scans since the last call wrote (their ROIs), with a colour scale refreshed every
        ``live_rescale_every`` fused frames (then the whole image is recoloured)."""
        g = self.map.geometry
        key = (gain,)
        stale = (
            self._live_img is None
            or self._live_img[0] != key
            or self.n_fused - self._live_img[2] >= self.live_rescale_every
        )
        if stale:
            vmin, vmax = self.map.color_scale()
            img = np.zeros((*g.shape, 3), np.uint8)
            x0, y0, x1, y1 = bbox
            img[y0:y1, x0:x1] = cv2.convertScaleAbs(self.map.to_bgr(vmax, bbox, vmin), alpha=gain)
            self._live_img = (key, img, self.n_fused, (vmin, vmax))
        elif self._live_changed is not None:
            img, (vmin, vmax) = self._live_img[1], self._live_img[3]
            x0, y0, x1, y1 = self._live_changed
            img[y0:y1, x0:x1] = cv2.convertScaleAbs(
                self.map.to_bgr(vmax, self._live_changed, vmin), alpha=gain
            )
        self._live_changed = None
        x0, y0, x1, y1 = bbox
        return self._live_img[1][y0:y1, x0:x1].copy()

    # -- persistence ----------------------------------------------------------------------

    def _extra(self) -> dict:
        return {
            "scanner": self.spec.to_dict(),
            "fusion": self.fusion,
            "pose_method": self.pose_method,
            "started_utc": self.started_utc,
            "n_fused": self.n_fused,
            "skipped": dict(sorted(self.skipped.items())),
            "detections": [d.to_dict() for d in self.detections()],
        }

    def save(self, path: str | Path) -> Path:
        """Save the fused map, its depth bands and the scan state atomically into one ``.npz``
        (reload: :meth:`load`)."""
        bands = {} if self.channels is None else {f"band{b}": m for b, m in enumerate(self.channels.bands)}
        extra = self._extra()
        extra["depth_bands"] = self.depth_bands
        return self.fused_map().save(path, extra, bands)

    @classmethod
    def load(
        cls, path: str | Path, camera: Intrinsics, layout: TagLayout | None = None, **kw
    ) -> ScanPipeline:
        """Continue a saved scan.  The map's extent, resolution, rule and the scanner come from the
        file (pass ``spec=`` to override the scanner); other arguments as for the constructor."""
        wall_map, extra, bands = WallMap.load_all(path)
        try:
            spec = kw.pop("spec", None) or ScannerSpec.from_dict(extra.get("scanner") or {})
        except ConfigError as e:
            raise ScanError(f"saved map {path}: {e}") from None
        kw.setdefault("started_utc", extra.get("started_utc"))
        kw.setdefault("pose_method", extra.get("pose_method", "on_wall"))
        for k in ("map_rect_mm", "mm_per_px", "rule"):
            if k in kw:
                raise ConfigError(f"{k} comes from the saved map and cannot be changed on load")
        p = cls(
            camera,
            spec,
            layout,
            map_rect_mm=wall_map.geometry.rect_mm,
            mm_per_px=wall_map.geometry.mm_per_px,
            rule=wall_map.rule,
            **kw,
        )
        p.map = wall_map
        k = extra.get("depth_bands")
        if k is not None and p.two_frame is None:
            if not isinstance(k, int) or k < 0 or sorted(bands) != sorted(f"band{b}" for b in range(k)):
                raise ScanError(
                    f"saved map {path} is corrupt: {len(bands)} depth band maps for depth_bands={k!r}"
                )
            p.depth_bands = k
            p.channels = DetectionChannels(p.spec, wall_map.geometry, p.rule, p.detect_params, k)
            for b, m in enumerate(p.channels.bands):
                if bands[f"band{b}"].geometry != m.geometry:
                    raise ScanError(f"saved map {path} is corrupt: depth band {b} has another grid")
                p.channels.bands[b] = bands[f"band{b}"]
        if p.two_frame is not None:
            p._pending_seed = wall_map
        p.n_fused = int(extra.get("n_fused", wall_map.n_frames))
        p.skipped = Counter({str(k): int(v) for k, v in (extra.get("skipped") or {}).items()})
        p.last_timestamp_s = None  # a new run has a new clock
        return p

    # -- logs and the model ---------------------------------------------------------------

    def log_dict(self, map_image: str | None = None) -> dict:
        """The scan log (JSON-able): sensor, frames, map, detections, comparisons."""
        comps = self.comparisons()
        status = {c.detection.id: c for c in comps if c.detection is not None}
        dets = []
        for d in self.detections():
            row = d.to_dict()
            c = status.get(d.id)
            row["status"] = c.status if c else None
            row["element"] = c.element.name if c and c.element else None
            dets.append(row)
        g = self.map.geometry
        return {
            "format": LOG_FORMAT,
            "version": 1,
            "sensor": self.spec.name,
            "scanner": self.spec.to_dict(),
            "started_utc": self.started_utc,
            "scan_time_utc": self.scan_time_utc(),
            "last_timestamp_s": self.last_timestamp_s,
            "frames": {"fused": self.n_fused, "skipped": dict(sorted(self.skipped.items()))},
            "map": {
                "rect_mm": list(g.rect_mm),
                "mm_per_px": g.mm_per_px,
                "rule": self.rule,
                "fusion": self.fusion,
                "pose_method": self.pose_method,
                "image": map_image,
            },
            "detection_channels": band_summary(self.channels) if self.channels is not None else [],
            "beam_scale_estimate": None if self.channels is None else round(self.channels.beam_scale, 3),
            "pose": {
                "frames_by_source": dict(sorted(self.pose_sources.items())),
                "tracker_sigma_mm_median": (
                    round(float(np.median(self._pose_sigmas)), 3) if self._pose_sigmas else None
                ),
            },
            "detections": dets,
            "comparisons": [c.to_dict() for c in comps],
        }

    def write_log(self, path: str | Path, map_image: str | None = None) -> Path:
        """Write the scan log as JSON (``.json``) or one row per detection as CSV (``.csv``)."""
        path = Path(path)
        log = self.log_dict(map_image)
        if path.suffix.lower() == ".json":
            return atomic_write_json(path, log)
        if path.suffix.lower() != ".csv":
            raise ConfigError(f"scan log {path} must end in .json or .csv")
        return atomic_write_text(path, log_csv_text(log))

    def summary(self) -> list[str]:
        """Human-readable lines: frames, then one line per detection with its design status."""
        skipped = ", ".join(f"{k} {v}" for k, v in sorted(self.skipped.items())) or "none"
        out = [
            f"RF scan ({self.spec.name}, {self.fusion} fusion, rule {self.rule}): {self.n_fused} frames fused, skipped: {skipped}"
        ]
        comps = {c.detection.id: c for c in self.comparisons() if c.detection is not None}
        for d in self.detections():
            c = comps.get(d.id)
            where = f"from ({d.points_mm[0, 0]:.0f}, {d.points_mm[0, 1]:.0f}) to ({d.points_mm[-1, 0]:.0f}, {d.points_mm[-1, 1]:.0f}) mm"
            if d.kind == "point":
                where = f"at ({d.points_mm[0, 0]:.0f}, {d.points_mm[0, 1]:.0f}) mm"
            depth = (
                f"depth {d.depth_mm:.0f} mm ({d.depth_source})"
                if math.isfinite(d.depth_mm)
                else "depth unknown"
            )
            status = ""
            if c is not None and self.designed:
                status = f"; {c.status}" + (f" {c.element.name}" if c.element else "")
                if math.isfinite(c.offset_mm):
                    status += f" ({c.offset_mm:.0f} mm off)"
            shape = f"line {where}, angle {d.angle_deg:.1f} deg" if d.kind == "line" else f"point {where}"
            out.append(f"  {d.id} {shape}, {depth}, confidence {d.confidence:.2f}{status}")
        for c in self.comparisons():
            if c.detection is None and c.status == "missing":
                out.append(f"  missing: {c.element.name} (designed, scanned, not found)")
        return out

    def save_map_image(self, path: str | Path) -> Path:
        """The fused map as a false-colour PNG (observed part black-framed), written atomically."""
        return atomic_write_image(path, self.fused_map().to_bgr())

    def bim_save(
        self,
        ifc_in: str | Path,
        ifc_out: str | Path,
        wall_frame: WallFrame,
        map_image: str | Path | None = None,
        log_path: str | Path | None = None,
        system: str | None = None,
    ) -> list[dict]:
        """Write the detected pipes into the IFC model with the write-back (:mod:`mpar_addon.bim.writeback`).

        Saves the fused map PNG the model will refer to first (default: beside ``ifc_out``,
        ``<stem>_rfmap.png``), then the model, atomically (a failure leaves ``ifc_out`` as it
        was), then the log if asked.  Each line detection becomes the write-back's pipe element (``IfcPipeSegment``, or
        ``IfcFlowSegment`` in IFC2X3) with its ``MPAR_Detection`` property set (scan time,
        confidence, sensor), plus ``MPAR_RFScan``: the map image's path relative to the model,
        depth and its source, status against the design, signal-to-noise, detection id.  Point
        targets go to the log only (the write-back writes pipes).  ``wall_frame`` places wall mm
        in the model's world; ``system`` (name or GlobalId) joins an existing system.

        Returns the records of :func:`detections_to_records`, each with the new ``"global_id"``
        (``None`` for a point target).
        """
        from ..bim import writeback as wb
        from ..bim.model import open_ifc

        ifc_out = Path(ifc_out)
        map_path = (
            Path(map_image) if map_image is not None else ifc_out.with_name(ifc_out.stem + "_rfmap.png")
        )
        try:
            map_ref = map_path.resolve().relative_to(ifc_out.resolve().parent).as_posix()
        except ValueError:
            map_ref = str(map_path.resolve())
        scan_time = self.scan_time_utc()
        records = detections_to_records(
            self.comparisons(), wall_frame, self.spec.name, scan_time, map_ref, self.last_timestamp_s
        )
        f = open_ifc(ifc_in)
        if scan_time is not None:  # the write-back takes YYYY-MM-DDThh:mm:ss
            scan_time = scan_time.replace("Z", "")[:19]
        for rec in records:
            rec["global_id"] = None
            if rec["kind"] != "line":
                continue
            axis = np.asarray(rec["axis_world_m"], np.float64)
            pset = rec["psets"]["MPAR_RFScan"]
            element = wb.add_detected_pipe(
                f,
                wb.Detection(
                    tuple(axis[0]), tuple(axis[-1]), 2000.0 * rec["radius_m"], float(pset["Confidence"]),
                    source=self.spec.name, time=scan_time, name=rec["name"], system=system,
                ),
            )  # fmt: skip
            # time, confidence and sensor are in the write-back's MPAR_Detection already
            extra = {k: v for k, v in pset.items() if k not in ("ScanTime", "Confidence", "Sensor")}
            add_simple_pset(f, element, "MPAR_RFScan", extra)
            rec["global_id"] = element.GlobalId
        self.save_map_image(map_path)
        wb.save_ifc_atomic(f, ifc_out)
        if log_path is not None:
            self.write_log(log_path, map_ref)
        return records


def replay(recording, pipeline: ScanPipeline | None = None, **pipeline_kw) -> ScanPipeline:
    """Feed a :class:`~mpar_addon.rf.recording.Recording` through a pipeline (made from the
    recording's camera and scanner when not given) and return it.

    Uses each camera frame's recorded tag corners and registration; a frame with only an image
    (no registration) is skipped as ``no_registration`` -- replay such recordings through the
    session, which registers the camera frames, and pass its ``camera_from_wall`` to
    :meth:`ScanPipeline.process`.
    """
    if pipeline is None:
        if recording.camera is None:
            raise ScanError(f"recording {recording.path} has no camera intrinsics: pass a pipeline")
        pipeline_kw.setdefault("started_utc", recording.started_utc)
        meta = recording.meta or {}
        if "layout" not in pipeline_kw and "map_rect_mm" not in pipeline_kw:
            # where the map lies: the wall's layout or the map rectangle, when the recorder wrote them
            if isinstance(meta.get("layout"), dict):
                try:
                    pipeline_kw["layout"] = TagLayout.from_dict(meta["layout"])
                except ConfigError as e:
                    raise ScanError(f"recording {recording.path}: its layout is malformed ({e})") from None
            elif meta.get("map_rect_mm") is not None:
                pipeline_kw["map_rect_mm"] = tuple(float(v) for v in meta["map_rect_mm"])
            else:
                raise ScanError(
                    f"recording {recording.path} names neither the wall's tag layout nor a map "
                    "rectangle (meta 'layout' / 'map_rect_mm'): pass layout= or map_rect_mm="
                )
        pipeline = ScanPipeline(recording.camera, recording.spec, **pipeline_kw)
    for sf, cam in recording.pairs():
        if cam is None:
            pipeline.process(None, sf, None, None)
            continue
        tag = cam.scanner_tag_px
        if tag is None and cam.tag_seen and cam.image_path is not None:
            tag = cam.load_image()
        pipeline.process(tag, sf, None, cam.camera_from_wall, cam.projector_from_camera, cam.wall_points_px)
    return pipeline


def run_simulated_scan(n_frames: int = 300, seed: int = 0, **pipeline_kw) -> tuple[ScanPipeline, object]:
    """The simulated sweep of :class:`mpar_addon.rf.sim_sweep.SweepSimulator` through a pipeline.

    The scanner's tag is found in each rendered camera frame by the pipeline itself.  Returns
    ``(pipeline, simulator)`` (the simulator holds the truth: ``pipes``, ``targets``).
    """
    from .sim_sweep import SweepSimulator

    sim = SweepSimulator(n_frames=n_frames, seed=seed)
    pipeline_kw.setdefault("started_utc", "2024-01-01T00:00:00Z")
    p = ScanPipeline(sim.rig.camera, sim.spec, sim.layout, **pipeline_kw)
    for f in sim.frames(render=True):
        p.process(
            f.camera_gray,
            f.sensor,
            f.timestamp_s,
            f.camera_from_wall,
            f.projector_from_camera,
            f.wall_points_px,
        )
    return p, sim


def _union(a, b):
    """Union of two ``(x0, y0, x1, y1)`` boxes, either may be ``None``."""
    if a is None or b is None:
        return b if a is None else a
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


def load_log(path: str | Path) -> dict:
    """Read a JSON scan log (for comparisons between runs)."""
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except (OSError, json.JSONDecodeError) as e:
        raise ScanError(f"scan log {path} cannot be read: {e}") from None
