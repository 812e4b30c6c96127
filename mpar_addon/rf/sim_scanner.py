"""A simulated RF scanner: RF images of hidden pipes and targets, a raster sweep, the camera's view of it.

Frames are :class:`mpar_addon.rf.sensor.SensorFrame` (``(H, W)`` float32 amplitude, optional
``(H, W)`` depth in mm, a timestamp in seconds).  Geometry follows :mod:`mpar_addon.rf.sensor`:
the sensed image's column ``i`` is sensor x, row 0 is sensor y max; hidden elements are given in
the wall's 3D frame (mm, z out of the wall, so hidden things have z < 0 and ``depth = -z``).

:class:`SimulatedScanner` computes RF images from hidden pipes (3D centreline polylines with a
radius, e.g. from a list with :func:`pipes_from_list`) and point targets: response falling off
with depth, a beam that widens with depth, blur, per-frame noise and gain jitter, impulse spikes
and a static low-frequency wall clutter.  :func:`raster_sweep` moves it over a rectangle like a
person sweeping a wall; :func:`render_scanner_view` draws the camera's view of the scanner's back
tag for the pose chain.  The whole sweep on the simulated rig is :mod:`mpar_addon.rf.sim_sweep`.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from ..errors import ConfigError
from ..geometry import apply_homography
from ..rig import Intrinsics, plane_homography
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
]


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

    A target's echo comes from its near surface: at depth ``D`` = centre depth - radius, which the
    depth channel reports.  For a thin target at depth ``D`` the amplitude is ``reflectivity * exp(-D / attenuation_mm)``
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
        """Noise-free target response and dominant depth (of the near surface) at wall points
        ``(N, 2)`` -> ``(N,)``, ``(N,)``."""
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
                d = np.maximum(-closest[:, 2] - pipe.radius_mm, 0.5)  # the echo of its near surface
                r = self._amplitude(d, pipe.radius_mm, pipe.reflectivity) * np.exp(
                    -0.5 * (d_lat / self._sigma(d, pipe.radius_mm)) ** 2
                )
                total += r
                upd = r > best
                best[upd], depth[upd] = r[upd], d[upd]
        for tgt in self.targets:
            d = max(-tgt.center_mm[2] - tgt.radius_mm, 0.5)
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
