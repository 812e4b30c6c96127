"""The session's calibrated mode: the projector's pose from the camera's alone, markers as a check.

With a :class:`~mpar_addon.projector_calibration.ProjectorCalibration` (loaded with the scene, or
converged from ordinary use by :mod:`mpar_addon.selfcal`), each frame's projector homography is::

    projector_from_wall = K_p [r1 r2 t] of (projector_from_camera3d @ camera_from_wall3d)

from the printed tags alone: no projected marker is needed, the picture carries only content,
and under occlusion only the tags in view matter (nothing is extrapolated from one side of the
picture).  The session setting ``markers`` says what the projected markers are then for:

* ``"on"``: shown in every frame as without a calibration (the chain of equation 2 is used;
  self-calibration, when on, only reports).
* ``"check"``: shown for one frame every ``marker_check_every`` frames, at most
  ``marker_check_tiles`` of them, only where the frame shows no content; the camera's
  measurement of them is compared on the wall (mm) with where the calibration puts their light.
  A disagreement beyond ``marker_check_mm`` in two checks in a row (or three times it in one)
  means the rig changed (bumped, zoom turned): the session goes back to markers in every frame
  (marker mode) and, with ``self_calibrate``, collects views afresh until it has converged again.
* ``"off"``: never shown once calibrated (nothing detects a bump).
* ``"auto"`` (the default): ``"check"`` when calibrated, markers in every frame otherwise.

Before a calibration exists the session is in marker mode whatever the setting: the markers are
what self-calibration learns from.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from .errors import GeometryError
from .geometry import apply_homography, normalize_homography
from .projector_calibration import ProjectorCalibration
from .registration import PlaneFit
from .rig import Intrinsics, invert_rigid, pose_from_homography
from .selfcal import SelfCalibrator, SelfCalResult, view_from_observations

__all__ = ["CalibratedMode", "picture_uncertainty_mm"]

#: a calibrated frame whose camera pose leaves the picture's corners uncertain on the wall by
#: more than this (mm, one sigma) is not shown (few tags in one corner of the view: the pose
#: would be extrapolated over the picture); marker mode has its coverage gate for the same reason
MAX_PICTURE_SIGMA_MM = 1.0
#: the tag corners' noise per axis assumed at least (px): the edge refinement's on a good frame
MIN_CORNER_SIGMA_PX = 0.05


def picture_uncertainty_mm(
    camera: Intrinsics,
    camera_from_wall3d: np.ndarray,
    tags_wall_mm: np.ndarray,
    sigma_px: float,
    calibration: ProjectorCalibration,
) -> float:
    """One-sigma uncertainty (mm, the largest over the picture's corners and centre) of where the
    projector's picture lands on the wall, from the camera pose's fit to ``tags_wall_mm``
    ``(N, 2)`` corners with ``sigma_px`` of corner noise (first-order propagation)."""
    k = camera.K
    r0, _ = cv2.Rodrigues(camera_from_wall3d[:3, :3])
    t0 = camera_from_wall3d[:3, 3]
    x = np.hstack([tags_wall_mm, np.zeros((len(tags_wall_mm), 1))])
    w, h = calibration.projector.size
    picture = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1], [(w - 1) / 2, (h - 1) / 2]], float)

    def observe(params):
        rot = cv2.Rodrigues(params[:3].reshape(3, 1))[0]
        m = np.eye(4)
        m[:3, :3], m[:3, 3] = rot, params[3:]
        c = x @ rot.T + params[3:]
        px = (c[:, :2] / c[:, 2:]) * [k[0, 0], k[1, 1]] + [k[0, 2], k[1, 2]]
        wall = apply_homography(np.linalg.inv(calibration.projector_from_wall(m)), picture)
        return px.reshape(-1), wall.reshape(-1)

    p0 = np.concatenate([r0.reshape(3), t0])
    steps = np.array([1e-5] * 3 + [1e-2] * 3)
    jp, jw = [], []
    for i in range(6):
        d = np.zeros(6)
        d[i] = steps[i]
        a, wa = observe(p0 + d)
        b, wb = observe(p0 - d)
        jp.append((a - b) / (2 * steps[i]))
        jw.append((wa - wb) / (2 * steps[i]))
    jp, jw = np.array(jp).T, np.array(jw).T
    try:
        cov = sigma_px**2 * np.linalg.inv(jp.T @ jp)
    except np.linalg.LinAlgError:
        return float("inf")
    var = np.einsum("ij,jk,ik->i", jw, cov, jw).reshape(-1, 2).sum(axis=1)
    return float(np.sqrt(max(var.max(), 0.0)))


class CalibratedMode:
    """The calibration state of one session (see the module docstring).

    Args:
        camera: the camera's intrinsics (``None``: no calibrated mode is possible).
        projector_size: ``(width, height)``.
        calibration: a calibration to start from (already checked against this camera).
        config: the session's :class:`~mpar_addon.session_config.SessionConfig`.
    """

    def __init__(
        self,
        camera: Intrinsics | None,
        projector_size: tuple[int, int],
        calibration: ProjectorCalibration | None,
        config,
    ):
        self.camera = camera
        self.projector_size = projector_size
        self.config = config
        self.calibration = calibration
        setting = config.markers
        self.setting = ("check" if calibration is not None else "on") if setting == "auto" else setting
        self.selfcal = (
            SelfCalibrator(camera, projector_size) if camera is not None and config.self_calibrate else None
        )
        self.last_result: SelfCalResult | None = None
        self.status = "calibrated (loaded)" if calibration is not None else ""
        self._last_solve_t = -math.inf
        self._frame = 0
        self._last_check_frame = -(10**9)
        self._last_check_t = -math.inf
        #: set by the session each frame: the display latency is known (measuring it needs the
        #: markers, and the prediction to display time needs it, so calibrated mode waits for it)
        self.latency_ready = config.display_latency_s is not None
        self._check_fails = 0
        self.last_check_mm: float | None = None
        self.events: list[tuple[float, str]] = []  # (time, what happened): bump, recovered, ...
        self._note = ""  # why the markers came back, kept in the status until calibrated again
        self.max_picture_sigma_mm = MAX_PICTURE_SIGMA_MM
        self.last_picture_sigma_mm: float | None = None

    # -- mode -----------------------------------------------------------------------------------

    @property
    def active(self) -> bool:
        """Whether the pose comes from the calibration (no markers needed)."""
        return self.calibration is not None and self.setting in ("check", "off") and self.latency_ready

    def wants_markers(self) -> bool:
        """Whether this frame's projector picture carries markers (all of them: marker mode)."""
        return not self.active

    def check_frame(self) -> bool:
        """Whether this frame shows the check markers (calibrated ``"check"`` mode)."""
        return (
            self.active
            and self.setting == "check"
            and self._frame - self._last_check_frame >= self.config.marker_check_every
        )

    def next_frame(self, checked: bool, t_s: float) -> None:
        self._frame += 1
        if checked:
            self._last_check_frame = self._frame
            self._last_check_t = t_s

    def expect_markers(self, t_s: float, latency_s: float | None) -> bool:
        """Whether the camera frame at ``t_s`` may show the last check's markers (then it is
        detected in full: tracking in calibrated mode follows the tags only)."""
        if not self.active or self.setting != "check":
            return False
        dt = t_s - self._last_check_t
        return 0.0 < dt <= (latency_s or 0.1) + 0.07

    # -- marker mode: learning ----------------------------------------------------------------

    def observe(self, fcw: PlaneFit, fcp: PlaneFit, t_s: float) -> None:
        """A fresh marker-mode frame: offer it to self-calibration, solve now and then, and go
        calibrated once converged (when the setting allows)."""
        sc = self.selfcal
        if sc is None or fcp.src_points is None or fcp.dst_points is None:
            return
        try:
            sc.add(view_from_observations(self.camera, fcw.dst_from_src, fcp.src_points, fcp.dst_points, t_s))
        except (GeometryError, ValueError, np.linalg.LinAlgError):
            return
        enough = len(sc.views) >= sc.config.min_views
        if enough and sc.added_since_solve and t_s - self._last_solve_t >= self.config.self_calibrate_every_s:
            self._last_solve_t = t_s
            res = sc.solve()
            self.last_result = res
            if res.converged and res.calibration is not None:
                self.calibration = res.calibration
                self.status = "calibrated: " + res.message()
                self._note = ""
                self.events.append((t_s, "calibrated"))
                if self.config.markers == "auto":
                    self.setting = "check"
            else:
                self.status = self._note + res.message()
        elif not enough:
            missing = f"; {'; '.join(self.last_result.missing)}" if self.last_result else ""
            self.status = f"{self._note}projector not calibrated yet: {len(sc.views)} of {sc.config.min_views} views{missing}"

    # -- calibrated mode ------------------------------------------------------------------------

    def estimate(self, fcw: PlaneFit, markers, dets) -> tuple[PlaneFit, np.ndarray]:
        """``(camera_from_projector fit, projector_from_wall)`` from the camera pose alone; runs
        the marker check when check markers are in ``dets``.  Raises ``GeometryError``."""
        cal = self.calibration
        camera_from_wall3d = pose_from_homography(self.camera, fcw.dst_from_src)
        if fcw.src_points is not None:
            sigma = max(MIN_CORNER_SIGMA_PX, float(fcw.rms_px) / math.sqrt(2.0))  # rms_px is 2D
            mm = picture_uncertainty_mm(self.camera, camera_from_wall3d, fcw.src_points, sigma, cal)
            self.last_picture_sigma_mm = mm
            if not mm <= self.max_picture_sigma_mm:
                raise GeometryError(
                    f"the tags in view ({fcw.count}) leave the picture uncertain by {mm:.2f} mm on the wall"
                )
        projector_from_wall = cal.projector_from_wall(camera_from_wall3d)
        camera_from_projector = normalize_homography(fcw.dst_from_src @ np.linalg.inv(projector_from_wall))
        if self.setting == "check":
            self._check(markers, dets, fcw.dst_from_src, projector_from_wall)
        return PlaneFit(camera_from_projector, 0.0, []), projector_from_wall

    def _check(self, markers, dets, camera_from_wall, projector_from_wall) -> None:
        try:
            fcp = markers.estimate_camera_from_projector(dets, self.config.reject_px)
        except GeometryError:
            return  # no check marker in this frame
        if fcp.count < 2 or fcp.src_points is None:
            return
        seen = apply_homography(np.linalg.inv(camera_from_wall), fcp.dst_points)  # where their light is
        meant = apply_homography(np.linalg.inv(projector_from_wall), fcp.src_points)  # where it should be
        err = float(np.median(np.linalg.norm(seen - meant, axis=1)))
        self.last_check_mm = err
        limit = self.config.marker_check_mm
        if err <= limit:
            self._check_fails = 0
            return
        self._check_fails += 1
        if self._check_fails >= 2 or err > 3 * limit:
            self._recalibrate(err)

    def _recalibrate(self, err_mm: float) -> None:
        """The check failed: back to marker mode; collect afresh (the old views are of the old rig)."""
        self.events.append((float(self._frame), f"check failed by {err_mm:.1f} mm"))
        self._note = f"calibration check failed by {err_mm:.1f} mm on the wall (bumped?): markers back on"
        self.calibration = None
        self._check_fails = 0
        if self.selfcal is not None:
            self.selfcal.clear()
            self._note += ", recalibrating"
        self.status = self._note
        self._note += "; "
        self.last_result = None

    def predicted(self, wall3d_from_camera3d: np.ndarray) -> np.ndarray:
        """``projector_from_wall`` for a predicted camera pose (4x4 ``wall3d_from_camera3d``)."""
        return self.calibration.projector_from_wall(invert_rigid(wall3d_from_camera3d))

    def check_tiles(self, markers, canvas: np.ndarray) -> set[int]:
        """Ids of the tiles a check frame shows: up to ``marker_check_tiles``, clear of content
        (the canvas is black there), spread over the picture's corners first."""
        h, w = canvas.shape[:2]
        flat = canvas.reshape(h, w * 3)
        clear = []
        for t, (x0, y0, x1, y1) in zip(markers.tiles, markers.tile_boxes(), strict=True):
            if x1 > x0 and y1 > y0 and not cv2.hasNonZero(flat[y0:y1, 3 * x0 : 3 * x1]):
                clear.append(t)
        if not clear:
            return set()
        n = self.config.marker_check_tiles
        corners = np.array([[0, 0], [w, 0], [w, h], [0, h]], float)
        centres = np.array([[t.x0 + t.size_px / 2, t.y0 + t.size_px / 2] for t in clear])
        chosen: list[int] = []
        for c in corners:  # the tile nearest each picture corner, then the rest by spread
            i = int(np.argmin(np.linalg.norm(centres - c, axis=1)))
            if i not in chosen:
                chosen.append(i)
        return {clear[i].id for i in chosen[:n]}
