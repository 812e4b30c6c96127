"""A whole simulated RF sweep on the simulated rig: the scanner moving over the wall, the projector moving.

:class:`SweepSimulator` puts the :class:`~mpar_addon.rf.sim_scanner.SimulatedScanner` on the
simulated rig of :mod:`mpar_addon.sim.rig` (the projector moving, the session's estimates from
noisy measurements); :class:`LiveSweepSource` is the same sweep as a camera frame source for the
projection session, the scanner rendered into the frames and lit by the projector
(:func:`render_scanner_on_rig`); :func:`simulate_recording` writes such a sweep as a recording
(:mod:`mpar_addon.rf.recording`).  Both sweeps take one :class:`SweepParams`.  Wall mm, frames as
in :mod:`mpar_addon.rf.sim_scanner`.
"""

from __future__ import annotations

import math
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from ..errors import ConfigError
from ..geometry import apply_homography
from ..rig import plane_homography
from ..sim.rig import SimSource
from ..tags import tag_image
from .recording import RecordingWriter
from .sensor import ScannerSpec, SensorFrame, sensor3d_from_tag3d
from .sim_scanner import (
    HiddenPipe,
    HiddenTarget,
    SimulatedScanner,
    raster_sweep,
    render_scanner_view,
    wall3d_from_sensor3d_rigid,
)

__all__ = [
    "SweepParams",
    "default_scene",
    "DEFAULT_SWEEP_RECT",
    "SimFrame",
    "SweepSimulator",
    "default_design",
    "render_scanner_on_rig",
    "LiveSweepSource",
    "simulate_recording",
]


def default_scene() -> tuple[list[HiddenPipe], list[HiddenTarget]]:
    """Three pipes at different depths (22, 48, 78 mm) and one anchor behind the middle of the
    simulator's default wall (:func:`mpar_addon.sim.rig.default_layout`)."""
    pipes = [
        HiddenPipe(np.array([[1350.0, 1120.0, -22.0], [2250.0, 1100.0, -22.0]]), 8.0, "water 16 mm", 1.0),
        HiddenPipe(np.array([[1660.0, 640.0, -48.0], [1672.0, 1360.0, -48.0]]), 12.0, "heating 24 mm", 1.0),
        HiddenPipe(np.array([[1850.0, 640.0, -78.0], [2080.0, 1360.0, -78.0]]), 20.0, "drain 40 mm", 0.8),
    ]
    targets = [HiddenTarget(np.array([1540.0, 860.0, -30.0]), 14.0, "anchor", 1.0)]
    return pipes, targets


DEFAULT_SWEEP_RECT = (1450.0, 750.0, 2150.0, 1250.0)


@dataclass(frozen=True)
class SweepParams:
    """What a simulated sweep is: its length, its randomness, the scanner, the wall and the rig.

    Attributes:
        n_frames: camera frames of the sweep (one RF frame each).
        seed: random seed of the trajectory, the sweep, the noise and the scanner.
        spec: the scanner (default: a simulated Walabot, :class:`~mpar_addon.rf.sensor.ScannerSpec`).
        pipes, targets: the hidden elements (wall mm); both ``None``: :func:`default_scene`.
        sweep_rect: ``(x0, y0, x1, y1)`` wall mm the scanner sweeps (:func:`raster_sweep`).
        pass_spacing_mm: distance between the sweep's passes.
        layout: the wall's tags (default :func:`mpar_addon.sim.rig.default_layout`).
        rig: the :class:`~mpar_addon.rig.RigModel` (default ``RigModel.default()``).
        corner_sigma_px, marker_sigma_px: measurement noise of the wall tags' corners and of the
            projected markers the session-like estimates are made from (camera px).
        fps: frames per second of the virtual clock.
        scanner_kw: keyword arguments of :class:`~mpar_addon.rf.sim_scanner.SimulatedScanner`.
    """

    n_frames: int = 300
    seed: int = 0
    spec: ScannerSpec | None = None
    pipes: Sequence[HiddenPipe] | None = None
    targets: Sequence[HiddenTarget] | None = None
    sweep_rect: tuple[float, float, float, float] = DEFAULT_SWEEP_RECT
    pass_spacing_mm: float = 85.0
    layout: object = None
    rig: object = None
    corner_sigma_px: float = 0.1
    marker_sigma_px: float = 0.15
    fps: float = 30.0
    scanner_kw: dict | None = None


def _sweep_params(params: SweepParams | None, overrides: dict) -> SweepParams:
    """``params`` (default ``SweepParams()``) with the fields named in ``overrides`` replaced."""
    if params is None:
        params = SweepParams()
    elif not isinstance(params, SweepParams):
        raise TypeError(f"params must be a SweepParams, got {type(params).__name__}")
    return replace(params, **overrides) if overrides else params


@dataclass
class SimFrame:
    """One frame of a simulated sweep: what the session and the scanner would deliver, and the truth.

    ``camera_gray`` (1280 x 720 uint8, the scanner's back over a grey wall) is rendered only when
    asked; ``wall_points_px`` are the wall tags' corners with measurement noise;
    ``camera_from_wall`` / ``projector_from_camera`` are estimated from noisy measurements like
    the session's; ``truth`` is :class:`mpar_addon.sim.rig.SimTruth`; ``wall_from_sensor`` the
    scanner's true placement (3x3 rigid, mm).
    """

    index: int
    timestamp_s: float
    camera_gray: np.ndarray | None
    scanner_corners_true: np.ndarray
    wall_points_px: dict[int, np.ndarray]
    camera_from_wall: np.ndarray
    projector_from_camera: np.ndarray
    sensor: SensorFrame
    truth: object
    wall_from_sensor: np.ndarray


class SweepSimulator:
    """A simulated scan: the projector moving along :func:`mpar_addon.sim.rig.trajectory` while the
    scanner sweeps ``sweep_rect`` (:func:`raster_sweep`) over the hidden elements.

    The session's estimates are simulated from noisy measurements, not taken from the truth:
    wall-tag corners with ``corner_sigma_px`` noise -> the pose-constrained
    :func:`mpar_addon.registration.estimate_camera_from_wall`; 12 projected-marker points with
    ``marker_sigma_px`` noise -> ``camera_from_projector`` by DLT.  (Rendering whole wall frames
    with :class:`mpar_addon.sim.rig.SimRig` takes about a second each; its ground truth is used.)

    Args:
        params: the sweep (default ``SweepParams()``).
        overrides: fields of :class:`SweepParams` to replace in ``params``
            (``SweepSimulator(n_frames=70, seed=3)``).
    """

    def __init__(self, params: SweepParams | None = None, /, **overrides):
        from ..rig import RigModel
        from ..sim.rig import SimRig, default_layout, trajectory

        self.params = p = _sweep_params(params, overrides)
        self.n_frames = int(p.n_frames)
        self.layout = p.layout or default_layout()
        self.rig = p.rig or RigModel.default()
        self.spec = p.spec or ScannerSpec(name="walabot (simulated)")
        pipes, targets = (
            (p.pipes, p.targets) if p.pipes is not None or p.targets is not None else default_scene()
        )
        self.pipes, self.targets = list(pipes or []), list(targets or [])
        seed = p.seed
        self.scanner = SimulatedScanner(
            self.spec, self.pipes, self.targets, seed=seed, **(p.scanner_kw or {})
        )
        self.simrig = SimRig(self.layout, self.rig)
        self.poses = trajectory(self.n_frames, self.layout, seed=seed)
        self.wall_from_sensor, self.times = raster_sweep(
            p.sweep_rect, self.n_frames, p.pass_spacing_mm, fps=p.fps, seed=seed + 1
        )
        self.sweep_rect = p.sweep_rect
        self.corner_sigma_px, self.marker_sigma_px = float(p.corner_sigma_px), float(p.marker_sigma_px)
        self._rng = np.random.default_rng(seed + 101)
        self._rng_cam = np.random.default_rng(seed + 202)
        w, h = self.rig.projector.size
        gx, gy = np.meshgrid(np.linspace(0.1 * w, 0.9 * w, 4), np.linspace(0.1 * h, 0.9 * h, 3))
        self._marker_px = np.stack([gx.ravel(), gy.ravel()], axis=1)

    def frame(self, k: int, render: bool = True) -> SimFrame:
        """Frame ``k`` (call in increasing order: the noise generators advance)."""
        from ..geometry import estimate_homography
        from ..registration import Detections, estimate_camera_from_wall
        from ..rig import invert_rigid
        from .sensor import tag_object_points

        truth = self.simrig.truth(self.poses[k])
        camera3d_from_sensor3d = invert_rigid(truth.wall3d_from_camera3d) @ wall3d_from_sensor3d_rigid(
            self.wall_from_sensor[k]
        )
        gray = (
            render_scanner_view(self.rig.camera, camera3d_from_sensor3d, self.spec, self._rng_cam)
            if render
            else None
        )
        corners_true = apply_homography(
            plane_homography(self.rig.camera, camera3d_from_sensor3d @ sensor3d_from_tag3d(self.spec)),
            tag_object_points(self.spec.tag_size_mm)[:, :2],
        )
        cw, ch = self.rig.camera.size
        wall_pts = {}
        for t in self.layout.tags:
            c = apply_homography(truth.camera_from_wall, t.corners_mm())
            if (
                np.all(np.isfinite(c))
                and np.all(c > 2)
                and np.all(c[:, 0] < cw - 3)
                and np.all(c[:, 1] < ch - 3)
            ):
                wall_pts[t.id] = c + self._rng.normal(0, self.corner_sigma_px, c.shape)
        ids = sorted(wall_pts)
        dets = Detections(
            np.array(ids, int), np.stack([wall_pts[i] for i in ids]) if ids else np.zeros((0, 4, 2))
        )
        camera_from_wall = estimate_camera_from_wall(self.layout, dets, self.rig.camera).dst_from_src
        cam = apply_homography(truth.camera_from_projector, self._marker_px)
        cam = cam + self._rng.normal(0, self.marker_sigma_px, cam.shape)
        projector_from_camera = estimate_homography(cam, self._marker_px)
        sensor = self.scanner.sense(self.wall_from_sensor[k], float(self.times[k]))
        return SimFrame(
            k, float(self.times[k]), gray, corners_true, wall_pts, camera_from_wall, projector_from_camera, sensor, truth,
            self.wall_from_sensor[k],
        )  # fmt: skip

    def frames(self, render: bool = True) -> Iterator[SimFrame]:
        for k in range(self.n_frames):
            yield self.frame(k, render)


def default_design() -> list:
    """The as-designed model of the wall of :func:`default_scene`
    (:class:`~mpar_addon.rf.design.DesignedElement`), with two deliberate disagreements: the
    heating pipe was built 45 mm right of its design, the conduit not at all."""
    from .design import DesignedElement

    return [
        DesignedElement("water 16 mm", np.array([[1350.0, 1120.0, -22.0], [2250.0, 1100.0, -22.0]]), guid="design-water"),
        DesignedElement("heating 24 mm", np.array([[1615.0, 640.0, -48.0], [1627.0, 1360.0, -48.0]]), guid="design-heating"),
        DesignedElement("drain 40 mm", np.array([[1850.0, 640.0, -78.0], [2080.0, 1360.0, -78.0]]), guid="design-drain"),
        DesignedElement("conduit 20 mm", np.array([[1480.0, 1000.0, -30.0], [2120.0, 1000.0, -30.0]]), guid="design-conduit"),
    ]  # fmt: skip


# ---------------------------------------------------------------------------------------------
# The scanner on the simulated rig, lit by the projector (the live path's source)


def render_scanner_on_rig(
    frame_bgr: np.ndarray,
    simrig,
    truth,
    wall_from_sensor: np.ndarray,
    spec: ScannerSpec,
    projector_frame: np.ndarray | None = None,
    rng: np.random.Generator | None = None,
    cover_tag: bool = False,
) -> np.ndarray:
    """Add the scanner, pressed on the wall, to a camera frame of :class:`mpar_addon.sim.rig.SimRig`.

    The scanner's back face (``spec.body_mm``, dark plastic, with the tag and its one-cell white
    margin) lies ``thickness_mm`` in front of the wall, placed by ``wall_from_sensor`` (3x3
    rigid, mm).  It is rendered like the rig renders the wall: in linear light, lit by the
    rig's ambient light plus ``projector_frame`` (8-bit BGR, what the projector shows; it reaches
    the back face at the projector's pixels for that plane, so content drawn over the scanner
    lights its tag), cells sampled at the rig's supersampling, area-averaged, blurred, then
    composed over the frame, gamma-encoded and given the rig's sensor noise.  The scanner hides
    the wall behind it (tags included).  ``cover_tag``: a hand over the tag (dark, no code).

    Args:
        frame_bgr: ``(H, W, 3)`` uint8 camera frame of ``simrig.render`` at the same pose.
        simrig: the :class:`~mpar_addon.sim.rig.SimRig` (rig, lighting, blur, gamma, noise).
        truth: :class:`~mpar_addon.sim.rig.SimTruth` of the pose.

    Returns:
        a new ``(H, W, 3)`` uint8 frame.
    """
    from ..rig import invert_rigid, rigid

    cam, proj = simrig.rig.camera, simrig.rig.projector
    h, w = frame_bgr.shape[:2]
    if frame_bgr.shape != (cam.height, cam.width, 3) or frame_bgr.dtype != np.uint8:
        raise ConfigError(f"camera frame must be ({cam.height}, {cam.width}, 3) uint8, got {frame_bgr.shape}")
    out = frame_bgr.copy()
    wall3d_from_back3d = wall3d_from_sensor3d_rigid(np.asarray(wall_from_sensor, np.float64)) @ rigid(
        np.eye(3), [0.0, 0.0, spec.thickness_mm]
    )
    camera_from_back = plane_homography(cam, invert_rigid(truth.wall3d_from_camera3d) @ wall3d_from_back3d)
    projector_from_back = plane_homography(
        proj, invert_rigid(truth.wall3d_from_projector3d) @ wall3d_from_back3d
    )
    bw, bh = spec.body_mm
    body = np.array([[-bw / 2, bh / 2], [bw / 2, bh / 2], [bw / 2, -bh / 2], [-bw / 2, -bh / 2]])
    body_px = apply_homography(camera_from_back, body)
    if not np.all(np.isfinite(body_px)):
        return out
    pad = int(math.ceil(3 * simrig.blur_px)) + 2
    x0, y0 = (max(0, int(math.floor(v)) - pad) for v in body_px.min(axis=0))
    x1 = min(w, int(math.ceil(body_px[:, 0].max())) + pad + 1)
    y1 = min(h, int(math.ceil(body_px[:, 1].max())) + pad + 1)
    if x1 <= x0 or y1 <= y0:
        return out
    s = simrig.supersample
    roihi_from_camera = np.array(
        [[s, 0, (s - 1) / 2.0 - s * x0], [0, s, (s - 1) / 2.0 - s * y0], [0, 0, 1.0]]
    )
    roihi_from_back = roihi_from_camera @ camera_from_back
    size_hi = ((x1 - x0) * s, (y1 - y0) * s)
    alpha = np.zeros(size_hi[::-1], np.uint8)
    fixed = np.round(apply_homography(roihi_from_back, body) * 16).astype(np.int32).reshape(-1, 1, 2)
    cv2.fillPoly(alpha, [fixed], 255, cv2.LINE_8, 4)
    albedo = np.full(size_hi[::-1], 0.03, np.float32)  # dark plastic
    if not cover_tag:
        # tag cells with a one-cell white margin: pixel i of the 10 x 10 image spans
        # x in [(i - 5), (i - 4)] cells of tag_size / 8 (tag frame: x right, y up)
        c = spec.tag_size_mm / 8.0
        a = math.radians(spec.tag_rotation_deg)
        ca, sa = math.cos(a), math.sin(a)
        back_from_tag = np.array(
            [[ca, -sa, spec.tag_center_mm[0]], [sa, ca, spec.tag_center_mm[1]], [0, 0, 1.0]]
        )
        tag_from_cells = np.array([[c, 0.0, (0.5 - 5.0) * c], [0.0, -c, (5.0 - 0.5) * c], [0, 0, 1.0]])
        cells = np.where(tag_image(spec.tag_id, 1, 1) > 127, 0.8, 0.04).astype(np.float32)
        cv2.warpPerspective(
            cells, roihi_from_back @ back_from_tag @ tag_from_cells, size_hi, dst=albedo,
            flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_TRANSPARENT,
        )  # fmt: skip
    pf = projector_frame
    if pf is None:
        light = np.zeros((*size_hi[::-1], 3), np.float32)
    else:
        if pf.shape != (proj.height, proj.width, 3) or pf.dtype != np.uint8:
            raise ConfigError(
                f"projector frame must be ({proj.height}, {proj.width}, 3) uint8, got {pf.shape}"
            )
        lit = cv2.warpPerspective(
            pf, roihi_from_back @ np.linalg.inv(projector_from_back), size_hi,
            flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_CONSTANT, borderValue=0,
        )  # fmt: skip
        light = _PROJECTOR_LINEAR[lit]
    a_hi = alpha.astype(np.float32) * np.float32(1 / 255)
    radiance = (np.float32(simrig.ambient) + np.float32(simrig.projector_gain) * light) * (albedo * a_hi)[
        ..., None
    ]
    roi_size = (x1 - x0, y1 - y0)
    radiance = cv2.resize(radiance, roi_size, interpolation=cv2.INTER_AREA)
    a_lo = cv2.resize(a_hi, roi_size, interpolation=cv2.INTER_AREA)
    if simrig.blur_px > 0:
        radiance = cv2.GaussianBlur(radiance, (0, 0), simrig.blur_px)
        a_lo = cv2.GaussianBlur(a_lo, (0, 0), simrig.blur_px)
    a_lo = a_lo[..., None]
    g = float(simrig.gamma)
    wall_lin = np.power(out[y0:y1, x0:x1].astype(np.float32) * np.float32(1 / 255), g)
    composed = wall_lin * (1.0 - a_lo) + radiance
    enc = np.power(np.clip(composed, 0.0, 1.0), 1.0 / g) * 255.0
    if simrig.noise_sigma > 0:
        rng = rng if rng is not None else np.random.default_rng()
        # the wall part keeps the noise it has; the scanner's part gets its own
        enc = enc + rng.standard_normal(enc.shape).astype(np.float32) * np.float32(simrig.noise_sigma) * a_lo
    out[y0:y1, x0:x1] = np.clip(np.rint(enc), 0, 255).astype(np.uint8)
    return out


_PROJECTOR_LINEAR = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)  # as SimRig's projector


class LiveSweepSource(SimSource):
    """The simulated rig with a scanner sweeping the wall, as a camera frame source for the session.

    Each :meth:`read` renders the camera frame at the rig's next pose (the projector moving along
    :func:`mpar_addon.sim.rig.trajectory`) showing the wall lit by the last projector frame
    (:meth:`observe_output`, the closed loop: each camera frame sees the previous projector
    frame) and the scanner pressed on the wall at its next place of :func:`raster_sweep`
    (:func:`render_scanner_on_rig`); the scanner's RF frame sensed there is
    :meth:`sensor_frame`.  Timestamps are on a virtual clock (``frame / fps``), shared by the
    camera and sensor frames.  ``truth()`` and ``wall_from_sensor_true()`` are the ground truth of
    the frame last returned.  A :class:`mpar_addon.sim.rig.SimSource` (its interface, its loop) whose
    frames also show the scanner.

    Args:
        params, overrides: the sweep, as :class:`SweepSimulator`.
        sim_options: keyword arguments of :class:`mpar_addon.sim.rig.SimRig` (noise, blur, supersample...).
        covered_frames: frame indices in which a hand covers the scanner's tag.
    """

    virtual_clock = True

    def __init__(
        self,
        params: SweepParams | None = None,
        /,
        *,
        sim_options: dict | None = None,
        covered_frames: Sequence[int] = (),
        **overrides,
    ):
        p = _sweep_params(params, overrides)
        if int(p.n_frames) < 2:
            raise ConfigError(f"a sweep needs at least 2 frames, got {p.n_frames}")
        self.sweep = SweepSimulator(p)
        sw = self.sweep
        super().__init__(
            layout=sw.layout, rig=sw.rig, seed=p.seed, fps=p.fps, poses=sw.poses, sim_options=sim_options
        )
        self.spec, self.pipes, self.targets = sw.spec, sw.pipes, sw.targets
        self.rig = self.sim.rig
        self.covered_frames = {int(k) for k in covered_frames}
        self._rng = np.random.default_rng(p.seed + 303)
        self._sensor: SensorFrame | None = None

    @property
    def index(self) -> int:
        """Index of the frame last returned (-1 before the first)."""
        return self._k - 1

    def wall_from_sensor_true(self) -> np.ndarray | None:
        return None if self._k == 0 else self.sweep.wall_from_sensor[self._k - 1]

    def sensor_frame(self, timestamp_s: float | None = None) -> SensorFrame | None:
        """The RF frame sensed with the camera frame last returned (``timestamp_s`` is ignored:
        the simulated scanner and camera are triggered together)."""
        return self._sensor

    def _render(self, k: int, pose: np.ndarray, truth) -> np.ndarray:
        image = self.sim.render(pose, self._output)
        image = render_scanner_on_rig(
            image, self.sim, truth, self.sweep.wall_from_sensor[k], self.spec, self._output, self._rng,
            cover_tag=k in self.covered_frames,
        )  # fmt: skip
        self._sensor = self.sweep.scanner.sense(self.sweep.wall_from_sensor[k], k / self.fps)
        return image


def simulate_recording(
    path: str | Path,
    n_frames: int = 300,
    seed: int = 0,
    save_images: bool = False,
    **kw,
) -> Path:
    """Write a simulated sweep as a recording (``kw``: fields of :class:`SweepParams`).

    Per camera frame it stores the scanner tag's corners as found by
    :class:`~mpar_addon.rf.sensor.ScannerTagDetector` in the rendered frame (and the frame itself
    with ``save_images``, ~150 KB each), the session-like registration and the wall tags'
    corners; per sensor frame the true placement as ``truth["wall_from_sensor"]``.
    """
    from .sensor import ScannerTagDetector

    sim = SweepSimulator(n_frames=n_frames, seed=seed, **kw)
    det = ScannerTagDetector(sim.spec.tag_id)
    with RecordingWriter(path, sim.spec, sim.rig.camera, "2024-01-01T00:00:00Z", save_images) as rec:
        for f in sim.frames(render=True):
            corners = det.detect(f.camera_gray)
            rec.add_camera(
                f.timestamp_s, f.camera_gray if save_images else None, corners, corners is not None,
                f.camera_from_wall, f.projector_from_camera, f.wall_points_px,
            )  # fmt: skip
            rec.add_sensor(f.sensor, wall_from_sensor=f.wall_from_sensor)
        rec.meta = {
            "simulated": True,
            "seed": seed,
            "pipes": [
                {"name": p.name, "points_mm": p.points_mm.tolist(), "radius_mm": p.radius_mm}
                for p in sim.pipes
            ],
            "targets": [
                {"name": t.name, "center_mm": t.center_mm.tolist(), "radius_mm": t.radius_mm}
                for t in sim.targets
            ],
            "layout": sim.layout.to_dict(),
            "sweep_rect_mm": list(sim.sweep_rect),
        }
    return Path(path)
