"""Where RF sensor frames come from: a simulated scanner, recorded sweeps, a live Walabot.

Frames are :class:`mpar_addon.rf.sensor.SensorFrame` (``(H, W)`` float32 amplitude, optional
``(H, W)`` depth in mm, a timestamp in seconds).  Geometry follows :mod:`mpar_addon.rf.sensor`:
the sensed image's column ``i`` is sensor x, row 0 is sensor y max; hidden elements are given in
the wall's 3D frame (mm, z out of the wall, so hidden things have z < 0 and ``depth = -z``).

* :class:`SimulatedScanner` computes RF images from hidden pipes (3D centreline polylines with a
  radius -- from a list, or later from the IFC loader's meshes) and point targets: response
  falling off with depth, a beam that widens with depth, blur, per-frame noise and gain jitter,
  impulse spikes and a static low-frequency wall clutter.  :func:`raster_sweep` moves it over a
  rectangle like a person sweeping a wall; :func:`render_scanner_view` draws the camera's view of
  the scanner's back tag for the pose chain.  :class:`SweepSimulator` puts it all on the
  simulated rig of :mod:`mpar_addon.sim.rig` (the projector moving, the session's estimates from noisy
  measurements); :func:`simulate_recording` writes such a sweep as a recording.
* A recording (:func:`write_recording`, :class:`RecordingWriter`, :func:`load_recording`) is a
  directory holding ``recording.json`` (metadata, camera frame list), ``sensor.npz`` (timestamped
  sensor frames) and optional ``camera/NNNNNN.png`` frames.  ``recording.json`` is written last
  and atomically: a directory without it is an incomplete recording and is refused.
* :class:`SensorSource` is the live interface; :class:`WalabotAdapter` implements it with the
  Walabot SDK's Python module ``WalabotAPI``, imported only when the adapter is opened.
"""

from __future__ import annotations

import importlib
import json
import math
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import ConfigError, MparError, ScanError
from ..fileio import atomic_write, atomic_write_image, atomic_write_json
from ..geometry import apply_homography
from ..rig import Intrinsics, plane_homography
from ..sim.rig import SimSource
from ..tags import tag_image
from .sensor import ScannerSpec, SensorFrame, sensor3d_from_tag3d, sensor_from_image

__all__ = [
    "HiddenPipe",
    "HiddenTarget",
    "SimulatedScanner",
    "raster_sweep",
    "wall3d_from_sensor3d_rigid",
    "render_scanner_view",
    "pipes_from_list",
    "default_scene",
    "SimFrame",
    "SweepSimulator",
    "default_design",
    "render_scanner_on_rig",
    "LiveSweepSource",
    "simulate_recording",
    "CameraRecord",
    "Recording",
    "RecordingWriter",
    "write_recording",
    "load_recording",
    "SensorSource",
    "WalabotAdapter",
]

RECORDING_FORMAT = "mpar-rf-recording"
RECORDING_VERSION = 1


# ---------------------------------------------------------------------------------------------
# Simulated scanner


@dataclass(frozen=True)
class HiddenPipe:
    """A pipe or conduit: centreline ``points_mm`` ``(N, 3)`` wall mm (z < 0 behind the face)."""

    points_mm: np.ndarray
    radius_mm: float
    name: str = ""
    reflectivity: float = 1.0

    def __post_init__(self):
        p = np.asarray(self.points_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] != 3 or p.shape[0] < 2 or not np.all(np.isfinite(p)):
            raise ConfigError(f"pipe {self.name!r}: points_mm must be finite (N >= 2, 3), got {p.shape}")
        if not self.radius_mm > 0:
            raise ConfigError(f"pipe {self.name!r}: radius_mm must be > 0")
        object.__setattr__(self, "points_mm", p)

    def centreline_2d(self) -> np.ndarray:
        """``(N, 2)``: the centreline projected on the wall face."""
        return self.points_mm[:, :2].copy()

    def mean_depth_mm(self) -> float:
        return float(-self.points_mm[:, 2].mean())


@dataclass(frozen=True)
class HiddenTarget:
    """A compact reflector (junction box, anchor, rebar tie) at ``center_mm`` (3,) wall mm."""

    center_mm: np.ndarray
    radius_mm: float = 10.0
    name: str = ""
    reflectivity: float = 1.0

    def __post_init__(self):
        c = np.asarray(self.center_mm, dtype=np.float64).reshape(-1)
        if c.shape != (3,) or not np.all(np.isfinite(c)):
            raise ConfigError(f"target {self.name!r}: center_mm must be a finite 3-vector")
        object.__setattr__(self, "center_mm", c)


def pipes_from_list(items: Sequence[dict]) -> list[HiddenPipe]:
    """``[{"points_mm": [[x, y, z], ...], "radius_mm": r, "name": ...}, ...]`` -> pipes."""
    out = []
    for i, d in enumerate(items):
        try:
            out.append(
                HiddenPipe(
                    np.asarray(d["points_mm"], dtype=np.float64),
                    float(d["radius_mm"]),
                    str(d.get("name", f"pipe{i}")),
                    float(d.get("reflectivity", 1.0)),
                )
            )
        except KeyError as e:
            raise ConfigError(f"pipe {i}: missing field {e.args[0]!r}") from None
        except (TypeError, ValueError) as e:
            raise ConfigError(f"pipe {i}: {e}") from None
    return out


class SimulatedScanner:
    """An RF image model of hidden elements under the scanner's arena.

    For a thin target at depth ``D`` the amplitude is ``reflectivity * exp(-D / attenuation_mm)``
    times a size factor, spread laterally as a Gaussian of ``spec.beam_sigma0_mm +
    spec.beam_sigma_per_mm * D`` (widened by the pipe's radius).  Responses add; the depth channel
    reports the depth of the strongest contributor.  Then come the static wall clutter (a sum of
    random low-frequency waves fixed in wall coordinates, so it is the same at every pass, like
    real inhomogeneity), blur, gain jitter, Gaussian noise and rare spikes.

    Args:
        spec: the scanner.
        pipes, targets: hidden elements (wall mm).
        attenuation_mm: depth for a 1/e amplitude fall-off.
        noise_sigma: per-pixel Gaussian noise (amplitude units; an unattenuated pipe peaks ~1).
        clutter: amplitude of the static clutter field; ``baseline`` its mean level.
        blur_px: Gaussian blur of the sensed image in image px.
        gain_jitter: relative per-frame gain noise.
        spike_rate, spike_amp: probability per pixel and amplitude of impulse noise.
        depth_noise_mm: noise on the depth channel.
        seed: random seed (per-frame noise and the clutter field).
    """

    def __init__(
        self,
        spec: ScannerSpec,
        pipes: Sequence[HiddenPipe] = (),
        targets: Sequence[HiddenTarget] = (),
        attenuation_mm: float = 70.0,
        noise_sigma: float = 0.05,
        clutter: float = 0.06,
        baseline: float = 0.12,
        blur_px: float = 0.6,
        gain_jitter: float = 0.05,
        spike_rate: float = 0.002,
        spike_amp: float = 0.8,
        depth_noise_mm: float = 4.0,
        seed: int = 0,
    ):
        self.spec = spec
        self.pipes = list(pipes)
        self.targets = list(targets)
        self.attenuation_mm = float(attenuation_mm)
        self.noise_sigma = float(noise_sigma)
        self.clutter = float(clutter)
        self.baseline = float(baseline)
        self.blur_px = float(blur_px)
        self.gain_jitter = float(gain_jitter)
        self.spike_rate = float(spike_rate)
        self.spike_amp = float(spike_amp)
        self.depth_noise_mm = float(depth_noise_mm)
        self.rng = np.random.default_rng(seed)
        crng = np.random.default_rng(seed + 7919)
        k = 6
        wavelength = crng.uniform(150.0, 600.0, k)
        angle = crng.uniform(0, math.pi, k)
        self._clutter_f = np.stack([np.cos(angle), np.sin(angle)], axis=1) / wavelength[:, None]
        self._clutter_phase = crng.uniform(0, 2 * math.pi, k)
        self._clutter_amp = crng.uniform(0.5, 1.0, k) / math.sqrt(k / 2)
        w, h = spec.image_size
        jj, ii = np.mgrid[0:h, 0:w]
        self._pix = np.stack([ii.ravel(), jj.ravel()], axis=1).astype(np.float64)

    def _sigma(self, depth_mm: np.ndarray, radius_mm: float) -> np.ndarray:
        s = self.spec.beam_sigma0_mm + self.spec.beam_sigma_per_mm * depth_mm
        return np.sqrt(s**2 + (0.5 * radius_mm) ** 2)

    def _amplitude(self, depth_mm: np.ndarray, radius_mm: float, reflectivity: float) -> np.ndarray:
        size = math.sqrt(min(radius_mm, 25.0) / 10.0)
        return reflectivity * size * np.exp(-np.maximum(depth_mm, 0.0) / self.attenuation_mm)

    def clutter_field(self, points_mm: np.ndarray) -> np.ndarray:
        """The static clutter at wall points ``(N, 2)`` mm -> ``(N,)``."""
        phase = 2 * math.pi * points_mm @ self._clutter_f.T + self._clutter_phase
        return self.baseline + self.clutter * (np.cos(phase) @ self._clutter_amp)

    def response(self, wall_points_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Noise-free target response and dominant depth at wall points ``(N, 2)`` -> ``(N,)``, ``(N,)``."""
        n = len(wall_points_mm)
        total = np.zeros(n)
        best = np.zeros(n)
        depth = np.full(n, np.nan)
        for pipe in self.pipes:
            pts = pipe.points_mm
            for a, b in zip(pts[:-1], pts[1:], strict=True):
                ab = b[:2] - a[:2]
                l2 = float(ab @ ab)
                t = np.zeros(n) if l2 == 0 else np.clip(((wall_points_mm - a[:2]) @ ab) / l2, 0.0, 1.0)
                closest = a + t[:, None] * (b - a)
                d_lat = np.linalg.norm(wall_points_mm - closest[:, :2], axis=1)
                d = -closest[:, 2]
                r = self._amplitude(d, pipe.radius_mm, pipe.reflectivity) * np.exp(
                    -0.5 * (d_lat / self._sigma(d, pipe.radius_mm)) ** 2
                )
                total += r
                upd = r > best
                best[upd], depth[upd] = r[upd], d[upd]
        for tgt in self.targets:
            d = -tgt.center_mm[2]
            dist = np.linalg.norm(wall_points_mm - tgt.center_mm[:2], axis=1)
            amp = self._amplitude(np.array(d), tgt.radius_mm, tgt.reflectivity)
            r = amp * np.exp(-0.5 * (dist / self._sigma(np.array(d), tgt.radius_mm)) ** 2)
            total += r
            upd = r > best
            best[upd], depth[upd] = r[upd], d
        return total, depth

    def sense(self, wall_from_sensor: np.ndarray, timestamp_s: float = 0.0) -> SensorFrame:
        """One sensed frame with the sensor placed on the wall by ``wall_from_sensor`` (3x3 rigid, mm)."""
        wall_from_image = np.asarray(wall_from_sensor, dtype=np.float64) @ sensor_from_image(self.spec)
        wall_pts = apply_homography(wall_from_image, self._pix)
        resp, dom_depth = self.response(wall_pts)
        h, w = self.spec.shape
        img = (resp + self.clutter_field(wall_pts)).reshape(h, w)
        if self.blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), self.blur_px)
        img = img * (1.0 + self.gain_jitter * self.rng.standard_normal())
        img = img + self.noise_sigma * self.rng.standard_normal((h, w))
        spikes = self.rng.random((h, w)) < self.spike_rate
        img[spikes] += self.spike_amp * self.rng.random(int(spikes.sum()))
        img = np.maximum(img, 0.0).astype(np.float32)
        lo, hi = self.spec.depth_range_mm
        weak = ~(resp > 3 * self.noise_sigma) | ~np.isfinite(dom_depth)
        depth = np.where(weak, self.rng.uniform(lo, hi, resp.shape), dom_depth)
        depth = depth + self.depth_noise_mm * self.rng.standard_normal(resp.shape)
        depth = np.clip(depth, lo, hi).reshape(h, w).astype(np.float32)
        return SensorFrame(img, float(timestamp_s), depth, 1.0)


def raster_sweep(
    rect_mm: tuple[float, float, float, float],
    n_frames: int,
    pass_spacing_mm: float = 80.0,
    wobble_deg: float = 4.0,
    jitter_mm: float = 1.5,
    fps: float = 30.0,
    seed: int = 0,
) -> tuple[np.ndarray, np.ndarray]:
    """A boustrophedon sweep of the sensor centre over ``rect_mm`` = ``[x0, y0, x1, y1]`` wall mm.

    Passes run along x, ``pass_spacing_mm`` apart in y, at constant speed over ``n_frames``; the
    scanner turns a few degrees (a slow random walk of ``wobble_deg`` rms) and the hand jitters.

    Returns:
        ``(wall_from_sensor (n, 3, 3) rigid, timestamps_s (n,))``.
    """
    if n_frames < 2:
        raise ConfigError(f"a sweep needs at least 2 frames, got {n_frames}")
    x0, y0, x1, y1 = (float(v) for v in rect_mm)
    n_pass = max(1, int(math.floor((y1 - y0) / pass_spacing_mm)) + 1)
    ys = np.linspace(y1, y0, n_pass)
    way = []
    for k, y in enumerate(ys):
        xa, xb = (x0, x1) if k % 2 == 0 else (x1, x0)
        way += [(xa, y), (xb, y)]
    way = np.array(way)
    seg = np.linalg.norm(np.diff(way, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = np.linspace(0.0, s[-1], n_frames)
    path = np.stack([np.interp(q, s, way[:, 0]), np.interp(q, s, way[:, 1])], axis=1)
    rng = np.random.default_rng(seed)
    walk = np.cumsum(rng.standard_normal(n_frames)) * 0.3
    walk = walk - np.linspace(walk[0], walk[-1], n_frames)
    ang = np.radians(wobble_deg * walk / max(1e-9, walk.std()))
    path = path + jitter_mm * rng.standard_normal(path.shape)
    out = np.zeros((n_frames, 3, 3))
    out[:, 0, 0] = np.cos(ang)
    out[:, 0, 1] = -np.sin(ang)
    out[:, 1, 0] = np.sin(ang)
    out[:, 1, 1] = np.cos(ang)
    out[:, :2, 2] = path
    out[:, 2, 2] = 1.0
    return out, np.arange(n_frames) / fps


def wall3d_from_sensor3d_rigid(wall_from_sensor: np.ndarray) -> np.ndarray:
    """4x4: a 2D rigid ``wall_from_sensor`` (sensing plane on the wall) lifted to 3D."""
    m = np.eye(4)
    m[:2, :2] = wall_from_sensor[:2, :2]
    m[:2, 3] = wall_from_sensor[:2, 2]
    return m


def render_scanner_view(
    intrinsics: Intrinsics,
    camera3d_from_sensor3d: np.ndarray,
    spec: ScannerSpec,
    rng: np.random.Generator | None = None,
    background: np.ndarray | int = 165,
    noise_sigma: float = 2.0,
    blur_px: float = 0.7,
    gamma: float = 2.2,
) -> np.ndarray:
    """The camera's grey ``(H, W)`` uint8 view of the scanner's back (body + tag) over ``background``.

    ``background`` is a grey level or an ``(H, W)`` uint8 image (e.g. a frame of
    :class:`mpar_addon.sim.rig.SimRig`).  Like that simulator, the scene is composed in linear light
    (tag paper, ink, dark body), blurred, gamma-encoded (``gamma``) and given Gaussian noise of
    ``noise_sigma`` grey levels; the tag is rendered from its tag36h11 cells with a one-cell white
    margin, warped by the true homography.
    """
    w, h = intrinsics.size
    if isinstance(background, np.ndarray):
        frame = background.copy()
        if frame.shape != (h, w) or frame.dtype != np.uint8:
            raise ConfigError(f"background must be {(h, w)} uint8, got {frame.shape} {frame.dtype}")
    else:
        frame = np.full((h, w), int(background), np.uint8)
    camera3d_from_tag3d = np.asarray(camera3d_from_sensor3d) @ sensor3d_from_tag3d(spec)
    camera_from_tag = plane_homography(intrinsics, camera3d_from_tag3d)
    bw, bh = spec.body_mm
    cx, cy = -spec.tag_center_mm[0], -spec.tag_center_mm[1]  # the body is centred on the sensor
    body = np.array(
        [
            [cx - bw / 2, cy + bh / 2],
            [cx + bw / 2, cy + bh / 2],
            [cx + bw / 2, cy - bh / 2],
            [cx - bw / 2, cy - bh / 2],
        ]
    )
    body_px = apply_homography(camera_from_tag, body)
    if not np.all(np.isfinite(body_px)):
        return frame
    x0, y0 = (max(0, int(v) - 4) for v in np.floor(body_px.min(axis=0)))
    x1, y1 = min(w, int(np.ceil(body_px[:, 0].max())) + 5), min(h, int(np.ceil(body_px[:, 1].max())) + 5)
    if x1 <= x0 or y1 <= y0:
        return frame
    shift = np.array([[1.0, 0, -x0], [0, 1.0, -y0], [0, 0, 1.0]])
    roi = (frame[y0:y1, x0:x1].astype(np.float32) / 255.0) ** gamma  # linear light
    body_mask = np.zeros(roi.shape, np.uint8)
    cv2.fillPoly(
        body_mask,
        [np.round(apply_homography(shift, body_px) * 16).astype(np.int32).reshape(-1, 1, 2)],
        255,
        cv2.LINE_AA,
        4,
    )
    a = body_mask.astype(np.float32) / 255.0
    roi = roi * (1 - a) + 0.03 * a  # dark plastic
    # Tag source about twice the projected resolution, pre-blurred, so the warp does not alias.
    s = spec.tag_size_mm
    ends = apply_homography(camera_from_tag, np.array([[0.0, 0.0], [s / 8, 0.0]]))
    cell_proj = float(np.linalg.norm(ends[1] - ends[0]))
    cell_px = int(np.clip(round(2 * cell_proj), 2, 32))
    quiet = 1
    src = np.where(tag_image(spec.tag_id, cell_px, quiet) > 127, 0.8, 0.04).astype(np.float32)
    src = cv2.GaussianBlur(src, (0, 0), 0.5 * cell_px / max(cell_proj, 1e-3))
    tag_from_src = np.array(
        [
            [s / (8 * cell_px), 0.0, (0.5 / cell_px - quiet - 4.0) * s / 8],
            [0.0, -s / (8 * cell_px), (4.0 + quiet - 0.5 / cell_px) * s / 8],
            [0.0, 0.0, 1.0],
        ]
    )
    cv2.warpPerspective(
        src,
        shift @ camera_from_tag @ tag_from_src,
        (x1 - x0, y1 - y0),
        roi,
        cv2.INTER_LINEAR,
        cv2.BORDER_TRANSPARENT,
    )
    if blur_px > 0:
        roi = cv2.GaussianBlur(roi, (0, 0), blur_px)
    enc = np.power(np.clip(roi, 0.0, 1.0), 1.0 / gamma) * 255.0
    if noise_sigma > 0:
        rng = rng if rng is not None else np.random.default_rng()
        enc = enc + rng.normal(0.0, noise_sigma, enc.shape)
    frame[y0:y1, x0:x1] = np.clip(np.rint(enc), 0, 255).astype(np.uint8)
    return frame


# ---------------------------------------------------------------------------------------------
# A whole simulated sweep on the simulated rig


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
    """

    def __init__(
        self,
        n_frames: int = 300,
        seed: int = 0,
        spec: ScannerSpec | None = None,
        pipes: Sequence[HiddenPipe] | None = None,
        targets: Sequence[HiddenTarget] | None = None,
        sweep_rect: tuple[float, float, float, float] = DEFAULT_SWEEP_RECT,
        pass_spacing_mm: float = 85.0,
        layout=None,
        rig=None,
        corner_sigma_px: float = 0.1,
        marker_sigma_px: float = 0.15,
        fps: float = 30.0,
        scanner_kw: dict | None = None,
    ):
        from ..rig import RigModel
        from ..sim.rig import SimRig, default_layout, trajectory

        self.n_frames = int(n_frames)
        self.layout = layout or default_layout()
        self.rig = rig or RigModel.default()
        self.spec = spec or ScannerSpec(name="walabot (simulated)")
        if pipes is None and targets is None:
            pipes, targets = default_scene()
        self.pipes, self.targets = list(pipes or []), list(targets or [])
        self.scanner = SimulatedScanner(self.spec, self.pipes, self.targets, seed=seed, **(scanner_kw or {}))
        self.simrig = SimRig(self.layout, self.rig)
        self.poses = trajectory(self.n_frames, self.layout, seed=seed)
        self.wall_from_sensor, self.times = raster_sweep(
            sweep_rect, self.n_frames, pass_spacing_mm, fps=fps, seed=seed + 1
        )
        self.sweep_rect = sweep_rect
        self.corner_sigma_px, self.marker_sigma_px = float(corner_sigma_px), float(marker_sigma_px)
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
    (:class:`~mpar_addon.rf.detect.DesignedElement`), with two deliberate disagreements: the
    heating pipe was built 45 mm right of its design, the conduit not at all."""
    from .detect import DesignedElement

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
        n_frames, seed, spec, pipes, targets, sweep_rect, pass_spacing_mm, layout, rig, fps,
            scanner_kw: as :class:`SweepSimulator`.
        sim_options: keyword arguments of :class:`mpar_addon.sim.rig.SimRig` (noise, blur, supersample...).
        covered_frames: frame indices in which a hand covers the scanner's tag.
    """

    virtual_clock = True

    def __init__(
        self,
        n_frames: int = 300,
        seed: int = 0,
        spec: ScannerSpec | None = None,
        pipes: Sequence[HiddenPipe] | None = None,
        targets: Sequence[HiddenTarget] | None = None,
        sweep_rect: tuple[float, float, float, float] = DEFAULT_SWEEP_RECT,
        pass_spacing_mm: float = 85.0,
        layout=None,
        rig=None,
        fps: float = 30.0,
        sim_options: dict | None = None,
        scanner_kw: dict | None = None,
        covered_frames: Sequence[int] = (),
    ):
        if int(n_frames) < 2:
            raise ConfigError(f"a sweep needs at least 2 frames, got {n_frames}")
        self.sweep = SweepSimulator(
            n_frames, seed, spec, pipes, targets, sweep_rect, pass_spacing_mm, layout, rig,
            fps=fps, scanner_kw=scanner_kw,
        )  # fmt: skip
        sw = self.sweep
        super().__init__(
            layout=sw.layout, rig=sw.rig, seed=seed, fps=fps, poses=sw.poses, sim_options=sim_options
        )
        self.spec, self.pipes, self.targets = sw.spec, sw.pipes, sw.targets
        self.rig = self.sim.rig
        self.covered_frames = {int(k) for k in covered_frames}
        self._rng = np.random.default_rng(seed + 303)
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
    """Write a simulated sweep as a recording (see :class:`SweepSimulator` for ``kw``).

    Per camera frame it stores the scanner tag's corners as found by
    :class:`~mpar_addon.rf.sensor.ScannerTagDetector` in the rendered frame (and the frame itself
    with ``save_images``, ~150 KB each), the session-like registration and the wall tags'
    corners; per sensor frame the true placement as ``truth["wall_from_sensor"]``.
    """
    from .sensor import ScannerTagDetector

    sim = SweepSimulator(n_frames, seed, **kw)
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


# ---------------------------------------------------------------------------------------------
# Recordings


@dataclass
class CameraRecord:
    """One recorded camera frame: its time and whatever the recorder had.

    Attributes:
        timestamp_s: camera clock (same time base as the sensor frames), seconds.
        image_path: grey PNG of the frame, if recorded.
        scanner_tag_px: ``(4, 2)`` detected back-tag corners, or ``None`` (not recorded / not seen:
            see ``tag_seen``).
        tag_seen: ``False`` when the recorder looked for the tag and did not find it.
        camera_from_wall, projector_from_camera: the session's 3x3 registration at that frame.
        wall_points_px: ``{tag id: (4, 2) corners}`` of the wall tags (for the paper's inter-frame DLT).
    """

    timestamp_s: float
    image_path: Path | None = None
    scanner_tag_px: np.ndarray | None = None
    tag_seen: bool = True
    camera_from_wall: np.ndarray | None = None
    projector_from_camera: np.ndarray | None = None
    wall_points_px: dict[int, np.ndarray] | None = None

    def load_image(self) -> np.ndarray | None:
        """``(H, W)`` uint8 grey frame, or ``None`` when none was recorded."""
        if self.image_path is None:
            return None
        img = cv2.imread(str(self.image_path), cv2.IMREAD_GRAYSCALE)
        if img is None:
            raise ScanError(f"recording camera frame {self.image_path} cannot be read")
        return img


@dataclass
class Recording:
    """A loaded, validated recording.  ``truth`` holds simulation ground truth when present."""

    path: Path
    spec: ScannerSpec
    sensor_frames: list[SensorFrame]
    camera_frames: list[CameraRecord]
    camera: Intrinsics | None = None
    started_utc: str | None = None
    truth: dict = field(default_factory=dict)
    meta: dict = field(default_factory=dict)

    def pairs(self, max_age_s: float = 0.1) -> Iterator[tuple[SensorFrame, CameraRecord | None]]:
        """Each sensor frame with the latest camera frame at or before it (within ``max_age_s``)."""
        times = np.array([c.timestamp_s for c in self.camera_frames])
        for sf in self.sensor_frames:
            k = int(np.searchsorted(times, sf.timestamp_s + 1e-9, side="right")) - 1
            cam = self.camera_frames[k] if k >= 0 and sf.timestamp_s - times[k] <= max_age_s else None
            yield sf, cam


def _mat_or_none(v, shape, what: str):
    if v is None:
        return None
    try:
        m = np.asarray(v, dtype=np.float64)
    except (TypeError, ValueError):
        raise ScanError(f"{what} is not numeric") from None
    if m.shape != shape or not np.all(np.isfinite(m)):
        raise ScanError(f"{what} must be a finite {shape} array, got shape {m.shape}")
    return m


def _camera_record_to_dict(c: CameraRecord, base: Path) -> dict:
    d: dict = {"t": float(c.timestamp_s)}
    if c.image_path is not None:
        try:
            d["image"] = Path(c.image_path).resolve().relative_to(base.resolve()).as_posix()
        except ValueError:
            raise ScanError(f"camera frame image {c.image_path} is not inside the recording {base}") from None
    if c.scanner_tag_px is not None:
        d["scanner_tag_px"] = np.asarray(c.scanner_tag_px, float).round(4).tolist()
    d["tag_seen"] = bool(c.tag_seen)
    for k in ("camera_from_wall", "projector_from_camera"):
        v = getattr(c, k)
        if v is not None:
            d[k] = np.asarray(v, float).tolist()
    if c.wall_points_px:
        d["wall_points_px"] = {
            str(i): np.asarray(p, float).round(4).tolist() for i, p in c.wall_points_px.items()
        }
    return d


def write_recording(
    path: str | Path,
    spec: ScannerSpec,
    sensor_frames: Sequence[SensorFrame],
    camera_frames: Sequence[CameraRecord] = (),
    camera: Intrinsics | None = None,
    started_utc: str | None = None,
    truth: dict | None = None,
    meta: dict | None = None,
) -> Path:
    """Write a whole recording into directory ``path`` (sensor arrays, then ``recording.json``).

    ``camera_frames[i].image_path`` must already lie inside ``path`` (use :class:`RecordingWriter`
    to save images as they come).  ``truth`` maps names to arrays with one row per sensor frame
    (the simulator stores ``wall_from_sensor`` ``(N, 3, 3)``).
    """
    root = Path(path)
    root.mkdir(parents=True, exist_ok=True)
    if not sensor_frames:
        raise ScanError("a recording needs at least one sensor frame")
    images = np.stack([np.asarray(f.image, np.float32) for f in sensor_frames])
    if images.shape[1:] != spec.shape:
        raise ScanError(f"sensor frames have shape {images.shape[1:]}, the spec says {spec.shape}")
    arrays = {
        "timestamps_s": np.array([f.timestamp_s for f in sensor_frames], np.float64),
        "images": images,
        "confidence": np.array([f.confidence for f in sensor_frames], np.float32),
    }
    if all(f.depth_mm is not None for f in sensor_frames):
        arrays["depth_mm"] = np.stack([np.asarray(f.depth_mm, np.float32) for f in sensor_frames])
    for k, v in (truth or {}).items():
        arrays["truth_" + k] = np.asarray(v)

    def _write_npz(p: Path) -> None:
        with open(p, "wb") as f:
            np.savez_compressed(f, **arrays)

    atomic_write(root / "sensor.npz", _write_npz)
    doc = {
        "format": RECORDING_FORMAT,
        "version": RECORDING_VERSION,
        "started_utc": started_utc,
        "scanner": spec.to_dict(),
        "camera": camera.to_dict() if camera is not None else None,
        "sensor": {"file": "sensor.npz", "count": len(sensor_frames)},
        "camera_frames": [_camera_record_to_dict(c, root) for c in camera_frames],
        "meta": meta or {},
    }
    atomic_write_json(root / "recording.json", doc)
    return root


class RecordingWriter:
    """Record a live sweep: camera frames are written as they come, the index at :meth:`close`.

    Use as a context manager; an exception inside the block leaves no ``recording.json`` (the
    directory is then refused as incomplete, never read as a shorter sweep).
    """

    def __init__(
        self,
        path: str | Path,
        spec: ScannerSpec,
        camera: Intrinsics | None = None,
        started_utc: str | None = None,
        save_images: bool = True,
    ):
        self.root = Path(path)
        self.spec = spec
        self.camera = camera
        self.started_utc = started_utc
        self.save_images = save_images
        self.sensor_frames: list[SensorFrame] = []
        self.camera_frames: list[CameraRecord] = []
        self.truth: dict[str, list] = {}
        self.meta: dict = {}
        self.root.mkdir(parents=True, exist_ok=True)
        (self.root / "recording.json").unlink(missing_ok=True)

    def add_camera(
        self,
        timestamp_s: float,
        image: np.ndarray | None = None,
        scanner_tag_px: np.ndarray | None = None,
        tag_seen: bool = True,
        camera_from_wall: np.ndarray | None = None,
        projector_from_camera: np.ndarray | None = None,
        wall_points_px: dict[int, np.ndarray] | None = None,
    ) -> None:
        img_path = None
        if image is not None and self.save_images:
            img = image if image.ndim == 2 else cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
            img_path = self.root / "camera" / f"{len(self.camera_frames):06d}.png"
            atomic_write_image(img_path, img)
        self.camera_frames.append(
            CameraRecord(
                float(timestamp_s),
                img_path,
                None if scanner_tag_px is None else np.asarray(scanner_tag_px, float),
                tag_seen,
                camera_from_wall,
                projector_from_camera,
                wall_points_px,
            )
        )

    def add_sensor(self, frame: SensorFrame, **truth) -> None:
        """Add a sensor frame; keyword arrays (e.g. ``wall_from_sensor=``) are stored as truth."""
        self.sensor_frames.append(frame)
        for k, v in truth.items():
            self.truth.setdefault(k, []).append(np.asarray(v))

    def close(self, meta: dict | None = None) -> Path:
        truth = {k: np.stack(v) for k, v in self.truth.items() if len(v) == len(self.sensor_frames)}
        return write_recording(
            self.root,
            self.spec,
            self.sensor_frames,
            self.camera_frames,
            self.camera,
            self.started_utc,
            truth,
            meta if meta is not None else self.meta,
        )

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()


def _check_times(times: np.ndarray, what: str, where: Path) -> None:
    bad = np.flatnonzero(~np.isfinite(times))
    if bad.size:
        raise ScanError(f"recording {where}: {what} {int(bad[0])} has no valid timestamp")
    step = np.diff(times)
    back = np.flatnonzero(step <= 0)
    if back.size:
        i = int(back[0]) + 1
        raise ScanError(
            f"recording {where}: {what} {i} timestamp {times[i]:.6f} s is not after "
            f"{what} {i - 1} ({times[i - 1]:.6f} s); timestamps must increase"
        )


def load_recording(path: str | Path) -> Recording:
    """Read and validate a recording directory; raise ``ScanError`` naming the first problem.

    Checks: ``recording.json`` present and of this format/version, a valid scanner spec, sensor
    arrays of matching shapes, timestamps present, finite and strictly increasing (sensor frames
    and camera frames each), camera images present on disk.  NaN inside a sensor image is not a
    load error: the pipeline refuses that frame with a message and fuses the others.
    """
    root = Path(path)
    index = root / "recording.json"
    if not index.is_file():
        raise ScanError(f"{root} is not a complete RF recording (recording.json missing)")
    try:
        doc = json.loads(index.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as e:
        raise ScanError(f"recording {root}: recording.json is not valid JSON ({e})") from None
    if not isinstance(doc, dict) or doc.get("format") != RECORDING_FORMAT:
        raise ScanError(f"recording {root}: not an {RECORDING_FORMAT} file")
    if doc.get("version") != RECORDING_VERSION:
        raise ScanError(f"recording {root}: version {doc.get('version')!r} is not {RECORDING_VERSION}")
    try:
        spec = ScannerSpec.from_dict(doc.get("scanner"))
        camera = Intrinsics.from_dict(doc["camera"]) if doc.get("camera") else None
    except MparError as e:
        raise ScanError(f"recording {root}: {e}") from None
    sensor_file = root / str((doc.get("sensor") or {}).get("file", "sensor.npz"))
    try:
        with np.load(sensor_file, allow_pickle=False) as z:
            arrays = {k: z[k] for k in z.files}
    except FileNotFoundError:
        raise ScanError(f"recording {root}: sensor data {sensor_file.name} missing") from None
    except Exception as e:  # zip / pickle / format errors from numpy
        raise ScanError(f"recording {root}: sensor data {sensor_file.name} is corrupt ({e})") from None
    for k in ("timestamps_s", "images"):
        if k not in arrays:
            raise ScanError(f"recording {root}: sensor data lacks {k!r}")
    times = np.asarray(arrays["timestamps_s"], np.float64)
    images = arrays["images"]
    n = len(times)
    if times.ndim != 1 or images.shape != (n, *spec.shape):
        raise ScanError(
            f"recording {root}: sensor images have shape {images.shape}, expected ({n}, {spec.shape[0]}, {spec.shape[1]})"
        )
    if (doc.get("sensor") or {}).get("count", n) != n:
        raise ScanError(f"recording {root}: index says {doc['sensor']['count']} sensor frames, data has {n}")
    depth = arrays.get("depth_mm")
    if depth is not None and depth.shape != images.shape:
        raise ScanError(f"recording {root}: depth_mm has shape {depth.shape}, images {images.shape}")
    conf = arrays.get("confidence", np.ones(n, np.float32))
    if conf.shape != (n,):
        raise ScanError(f"recording {root}: confidence has shape {conf.shape}, expected ({n},)")
    _check_times(times, "sensor frame", root)
    sensor_frames = [
        SensorFrame(
            images[i].astype(np.float32), float(times[i]), None if depth is None else depth[i], float(conf[i])
        )
        for i in range(n)
    ]
    cams = []
    raw = doc.get("camera_frames", [])
    if not isinstance(raw, list):
        raise ScanError(f"recording {root}: camera_frames must be a list")
    for i, c in enumerate(raw):
        if not isinstance(c, dict) or c.get("t") is None:
            raise ScanError(f"recording {root}: camera frame {i} has no timestamp 't'")
        try:
            t = float(c["t"])
        except (TypeError, ValueError):
            raise ScanError(
                f"recording {root}: camera frame {i} timestamp {c['t']!r} is not a number"
            ) from None
        img_path = None
        if c.get("image"):
            img_path = root / str(c["image"])
            if not img_path.is_file():
                raise ScanError(f"recording {root}: camera frame {i} image {c['image']} missing")
        wall_pts = None
        if c.get("wall_points_px"):
            try:
                wall_pts = {
                    int(k): _mat_or_none(v, (4, 2), f"camera frame {i} wall tag {k}")
                    for k, v in c["wall_points_px"].items()
                }
            except (TypeError, ValueError, AttributeError):
                raise ScanError(f"recording {root}: camera frame {i} wall_points_px is malformed") from None
        cams.append(
            CameraRecord(
                t,
                img_path,
                _mat_or_none(
                    c.get("scanner_tag_px"), (4, 2), f"recording {root}: camera frame {i} scanner_tag_px"
                ),
                bool(c.get("tag_seen", True)),
                _mat_or_none(
                    c.get("camera_from_wall"), (3, 3), f"recording {root}: camera frame {i} camera_from_wall"
                ),
                _mat_or_none(
                    c.get("projector_from_camera"),
                    (3, 3),
                    f"recording {root}: camera frame {i} projector_from_camera",
                ),
                wall_pts,
            )
        )
    if cams:
        _check_times(np.array([c.timestamp_s for c in cams]), "camera frame", root)
    truth = {k[len("truth_") :]: v for k, v in arrays.items() if k.startswith("truth_")}
    return Recording(
        root, spec, sensor_frames, cams, camera, doc.get("started_utc"), truth, doc.get("meta") or {}
    )


# ---------------------------------------------------------------------------------------------
# Live sources


@runtime_checkable
class SensorSource(Protocol):
    """A live RF scanner: ``open()``, then ``read()`` per frame, ``close()`` at the end."""

    spec: ScannerSpec

    def open(self) -> None: ...

    def read(self) -> SensorFrame: ...

    def close(self) -> None: ...


def _import_walabot():
    try:
        return importlib.import_module("WalabotAPI")
    except ModuleNotFoundError:
        raise ScanError("Walabot SDK not installed (WalabotAPI module not found)") from None


class WalabotAdapter:
    """A Walabot in its short-range imaging profile as a :class:`SensorSource`.

    The SDK's ``WalabotAPI`` module is imported by :meth:`open` only, so MPAR imports and runs
    without it.  The arena is set from the spec (cartesian, cm): x and y from ``arena_x_mm`` /
    ``arena_y_mm`` at the spec's pixel spacing, z from ``depth_range_mm``.  Each :meth:`read`
    triggers a scan and takes the 3D raw image (0..255 per voxel): the amplitude image is its
    maximum over depth / 255 and the depth channel the depth of that maximum.

    ``flip_x`` / ``flip_y`` adapt the device's axes to the image convention of
    :mod:`mpar_addon.rf.sensor` (seen from the room: column = x right, row 0 = y max) if a mount
    turns the device.
    """

    def __init__(
        self,
        spec: ScannerSpec | None = None,
        threshold: float = 15.0,
        calibration_timeout_s: float = 30.0,
        flip_x: bool = False,
        flip_y: bool = False,
        clock=time.monotonic,
    ):
        self.spec = spec or ScannerSpec(name="walabot")
        self.threshold = float(threshold)
        self.calibration_timeout_s = float(calibration_timeout_s)
        self.flip_x, self.flip_y = bool(flip_x), bool(flip_y)
        self.clock = clock
        self._wb = None

    def open(self) -> None:
        wb = _import_walabot()
        try:
            wb.Init()
            wb.SetSettingsFolder()
            wb.ConnectAny()
            wb.SetProfile(wb.PROF_SHORT_RANGE_IMAGING)
            dx, dy = self.spec.pixel_mm
            wb.SetArenaX(self.spec.arena_x_mm[0] / 10, self.spec.arena_x_mm[1] / 10, dx / 10)
            wb.SetArenaY(self.spec.arena_y_mm[0] / 10, self.spec.arena_y_mm[1] / 10, dy / 10)
            z0, z1 = self.spec.depth_range_mm
            wb.SetArenaZ(z0 / 10, z1 / 10, max(0.1, (z1 - z0) / 10 / 20))
            wb.SetThreshold(self.threshold)
            wb.SetDynamicImageFilter(wb.FILTER_TYPE_NONE)
            wb.Start()
            wb.StartCalibration()
            t0 = self.clock()
            while wb.GetStatus()[0] == wb.STATUS_CALIBRATING:
                if self.clock() - t0 > self.calibration_timeout_s:
                    raise ScanError(
                        f"Walabot calibration did not finish within {self.calibration_timeout_s:g} s"
                    )
                wb.Trigger()
        except ScanError:
            raise
        except Exception as e:  # the SDK raises ValueError / its own WalabotError
            raise ScanError(f"Walabot could not be started: {e}") from None
        self._wb = wb

    def read(self) -> SensorFrame:
        if self._wb is None:
            raise ScanError("Walabot adapter is not open")
        try:
            self._wb.Trigger()
            t = float(self.clock())
            raster, sx, sy, sz, _power = self._wb.GetRawImage()
        except Exception as e:
            raise ScanError(f"Walabot read failed: {e}") from None
        cube = np.asarray(raster, dtype=np.float32)  # [x][y][z]
        if cube.shape != (sx, sy, sz):
            raise ScanError(f"Walabot raw image has shape {cube.shape}, reported ({sx}, {sy}, {sz})")
        if (sx, sy) != self.spec.image_size:
            raise ScanError(
                f"Walabot raw image is {sx} x {sy}, the scanner spec expects {self.spec.image_size}"
            )
        k = np.argmax(cube, axis=2)
        amp = np.take_along_axis(cube, k[..., None], axis=2)[..., 0] / 255.0
        z0, z1 = self.spec.depth_range_mm
        depth = z0 + k * ((z1 - z0) / max(sz - 1, 1))
        # [x][y] with y increasing -> rows from y max down, columns x.
        amp, depth = amp.T[::-1], depth.T[::-1]
        if self.flip_x:
            amp, depth = amp[:, ::-1], depth[:, ::-1]
        if self.flip_y:
            amp, depth = amp[::-1], depth[::-1]
        return SensorFrame(
            np.ascontiguousarray(amp, np.float32), t, np.ascontiguousarray(depth, np.float32), 1.0
        )

    def close(self) -> None:
        wb, self._wb = self._wb, None
        if wb is not None:
            try:
                wb.Stop()
                wb.Disconnect()
            except Exception:  # closing a device that went away must not mask the first error
                pass

    def __enter__(self) -> WalabotAdapter:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
