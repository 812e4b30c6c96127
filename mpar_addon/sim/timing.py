"""The simulated rig in time: exposure, display latency, and the truth at display time.

Time model (seconds, on the camera frames' clock):

* Camera frame ``j`` has the timestamp ``t_j = t0 + j / fps``, the middle of its exposure; it
  integrates the scene over ``[t_j - exposure/2, t_j + exposure/2]`` (``exposure_samples`` poses,
  averaged in linear light: motion blur).  With ``rolling_shutter_s`` the rows are exposed one
  after the other: row ``r`` is centred on ``t_j + (r / (H - 1) - 0.5) * rolling_shutter_s``.
* The projector frame computed from camera frame ``k`` (:meth:`TimedSimSource.observe_output`)
  is shown from ``t_k + latency + jitter`` (``jitter`` uniform in ``+-jitter_s``, frames kept in
  order) until the next computed frame is shown.  A camera exposure spanning a switch sees both
  frames, each for its share of the exposure.  Markers drawn for frame ``k`` therefore appear in
  the camera ``latency`` later, as on a real rig.
* The truth that matters is the pose at display time: :meth:`TimedSimSource.display_start_s`
  and :meth:`TimedSimSource.truth_at`.

Rendering is :class:`MotionRenderer`, a cheaper variant of :class:`~mpar_addon.sim.rig.SimRig`
(same scene, same photometry and noise; no lens distortion): grey (the session works in grey), one sample per camera
pixel with bilinear texture lookups instead of 3x supersampling, the pixel's area folded into
the blur; one exposure sample costs a few tens of ms instead of several hundred, so a frame of
several samples stays affordable.  A latency shorter than half the exposure cannot be rendered causally (the frame
would be shown during the exposure it was computed from): the camera then sees the frames
computed so far.
"""

from __future__ import annotations

import bisect
import math

import cv2
import numpy as np

from ..rig import RigModel, invert_rigid, plane_homography
from ..tags import TagLayout, tag_cells
from .rig import SimRig, SimTruth, default_layout

_TEX_MM = 1.0  # the wall texture's pixel (mm)
_MARGIN_MM = 300.0  # paper around the tags in the texture


class MotionRenderer:
    """Grey camera frames of the tagged wall lit by the projector (see the module docstring).

    Args:
        layout, rig: the wall and the rig.
        noise_sigma, blur_px, gamma, ambient, projector_gain, paper_albedo, ink_albedo: as
            :class:`~mpar_addon.sim.rig.SimRig`.
        seed: the sensor noise's seed.
    """

    def __init__(
        self,
        layout: TagLayout,
        rig: RigModel | None = None,
        noise_sigma: float = 2.0,
        blur_px: float = 0.7,
        gamma: float = 2.2,
        ambient: float = 0.32,
        projector_gain: float = 0.6,
        paper_albedo: float = 0.85,
        ink_albedo: float = 0.05,
        seed: int = 0,
    ):
        self.layout = layout
        self.rig = rig or RigModel.default()
        self.noise_sigma, self.gamma = float(noise_sigma), float(gamma)
        # a camera pixel integrates its area (a 1-px box, variance 1/12) as well as the lens blur
        self.blur_px = math.sqrt(float(blur_px) ** 2 + 1.0 / 12.0)
        self.ambient, self.projector_gain = float(ambient), float(projector_gain)
        self.paper_albedo = float(paper_albedo)
        self.rng = np.random.default_rng(seed)
        # the whole wall's albedo as one texture, 1 mm a pixel: one warp per exposure sample
        corners = layout.all_corners_mm()
        lo = np.floor(corners.min(axis=0)) - _MARGIN_MM
        hi = np.ceil(corners.max(axis=0)) + _MARGIN_MM
        tw, th = (int(v) for v in (hi - lo) / _TEX_MM)
        tex = np.full((th, tw), paper_albedo, np.float32)
        # texture pixel (i, j) covers wall [lo + i * s, lo + (i + 1) * s): its centre is at + s / 2
        self._wall_from_tex = np.array(
            [[_TEX_MM, 0, lo[0] + _TEX_MM / 2], [0, _TEX_MM, lo[1] + _TEX_MM / 2], [0, 0, 1.0]]
        )
        tex_from_wall = np.linalg.inv(self._wall_from_tex)
        to_cell_centres = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
        for t in layout.tags:
            cells = np.where(tag_cells(t.id) > 127, paper_albedo, ink_albedo).astype(np.float32)
            cv2.warpPerspective(
                cells, tex_from_wall @ t.wall_from_cells() @ to_cell_centres, (tw, th), dst=tex,
                flags=cv2.INTER_NEAREST, borderMode=cv2.BORDER_TRANSPARENT,
            )  # fmt: skip
        self._albedo_tex = tex
        self._lut = ((np.arange(256) / 255.0) ** 2.2).astype(np.float32)
        self._last_frame_id = None
        self._last_light_src = None

    def truth(self, wall3d_from_projector3d: np.ndarray) -> SimTruth:
        return SimRig.truth(self, wall3d_from_projector3d)  # the same geometry (it needs only .rig)

    def _projector_linear(self, projector_frame: np.ndarray | None) -> np.ndarray | None:
        if projector_frame is None:
            return None
        if self._last_frame_id is not None and self._last_frame_id is projector_frame:
            return self._last_light_src
        pw, ph = self.rig.projector.size
        f = projector_frame
        if f.ndim == 3:
            if f.shape != (ph, pw, 3):
                raise ValueError(f"projector_frame must be ({ph}, {pw}, 3) uint8, got {f.shape}")
            f = cv2.cvtColor(f, cv2.COLOR_BGR2GRAY)
        elif f.shape != (ph, pw):
            raise ValueError(f"projector_frame must be ({ph}, {pw}) or ({ph}, {pw}, 3) uint8, got {f.shape}")
        lin = self._lut[f]
        self._last_frame_id, self._last_light_src = projector_frame, lin
        return lin

    def radiance(self, wall3d_from_projector3d: np.ndarray, projector_frame: np.ndarray | None) -> np.ndarray:
        """Linear radiance ``(H, W)`` float32 at one instant: the pose and the projector frame shown."""
        truth = self.truth(wall3d_from_projector3d)
        cam = self.rig.camera
        w, h = cam.size
        albedo = cv2.warpPerspective(
            self._albedo_tex, truth.camera_from_wall @ self._wall_from_tex, (w, h), flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=self.paper_albedo,
        )  # fmt: skip
        src = self._projector_linear(projector_frame)
        if src is None:
            return albedo * np.float32(self.ambient)
        light = cv2.warpPerspective(
            src, truth.camera_from_projector, (w, h), flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT, borderValue=0,
        )  # fmt: skip
        light *= np.float32(self.projector_gain)
        light += np.float32(self.ambient)
        light *= albedo
        return light

    def encode(self, radiance: np.ndarray) -> np.ndarray:
        """Linear radiance ``(H, W)`` -> the camera's 8-bit grey frame (blur, gamma, noise)."""
        r = cv2.GaussianBlur(radiance, (0, 0), self.blur_px) if self.blur_px > 0 else radiance
        enc = np.power(np.clip(r, 0.0, 1.0), 1.0 / self.gamma) * 255.0
        if self.noise_sigma > 0:
            enc += self.rng.standard_normal(enc.shape, dtype=np.float32) * np.float32(self.noise_sigma)
        return np.clip(np.rint(enc), 0, 255).astype(np.uint8)


class TimedSimSource:
    """A frame source (as :class:`~mpar_addon.sim.rig.SimSource`) with the time model above.

    Args:
        trajectory: ``wall3d_from_projector3d(t_s) -> (4, 4)`` (:mod:`.trajectories`).
        frames: camera frames before the source ends.
        fps: camera frame rate.
        exposure_s: exposure time; ``exposure_samples`` poses are averaged over it.
        latency_s: from a camera frame's timestamp to the start of display of the projector
            frame computed from it; ``jitter_s``: uniform jitter on it (+-).
        rolling_shutter_s: readout time from the first row to the last (0: global shutter).
        t0_s: the first frame's timestamp (the trajectory's time).
        sim_options: keyword arguments of :class:`MotionRenderer`.
        rig_changes: ``[(t_s, rig), ...]`` in time order: from ``t_s`` on the rig is ``rig`` (a
            bump: the camera knocked against the projector; a zoom: other projector intrinsics).
    """

    virtual_clock = True

    def __init__(
        self,
        trajectory,
        frames: int = 150,
        fps: float = 30.0,
        exposure_s: float = 0.012,
        exposure_samples: int = 4,
        latency_s: float = 0.067,
        jitter_s: float = 0.0,
        rolling_shutter_s: float = 0.0,
        layout: TagLayout | None = None,
        rig: RigModel | None = None,
        seed: int = 0,
        t0_s: float = 0.0,
        sim_options: dict | None = None,
        rig_changes: list | None = None,
    ):
        from ..frames import Frame  # local: keeps sim importable on its own

        if not (fps > 0 and exposure_s >= 0 and exposure_samples >= 1 and latency_s >= 0 and jitter_s >= 0):
            raise ValueError("fps > 0, exposure_s >= 0, exposure_samples >= 1, latency_s >= 0, jitter_s >= 0")
        if exposure_s > 1.0 / fps:
            raise ValueError(f"exposure {exposure_s} s is longer than the frame interval {1.0 / fps} s")
        self._Frame = Frame
        self.trajectory = trajectory
        self.layout = layout or default_layout()
        self.renderer = MotionRenderer(self.layout, rig, seed=seed, **(sim_options or {}))
        self.rig = self.renderer.rig
        self._rigs = [(-math.inf, self.rig)] + [(float(t), r) for t, r in (rig_changes or [])]
        self.frames = int(frames)
        self.fps, self.exposure_s = float(fps), float(exposure_s)
        self.exposure_samples = int(exposure_samples)
        self.latency_s, self.jitter_s = float(latency_s), float(jitter_s)
        self.rolling_shutter_s = float(rolling_shutter_s)
        self.t0_s = float(t0_s)
        self._rng = np.random.default_rng(seed + 7919)
        self._k = 0
        self._ended = False
        self._starts: list[float] = []  # display start of each computed frame, in order
        self._shown: list[np.ndarray] = []
        self._source_index: list[int] = []  # the camera frame each was computed from
        self._truth: SimTruth | None = None

    # -- clock and truth ----------------------------------------------------------------------

    def timestamp_s(self, j: int) -> float:
        return self.t0_s + j / self.fps

    def rig_at(self, t_s: float) -> RigModel:
        """The rig at time ``t_s`` (see ``rig_changes``)."""
        return [r for t, r in self._rigs if t <= t_s][-1]

    def truth_at(self, t_s: float) -> SimTruth:
        """The ground truth at time ``t_s``."""
        self.renderer.rig = self.rig_at(t_s)
        return self.renderer.truth(self.trajectory.wall3d_from_projector3d(t_s))

    def truth(self) -> SimTruth | None:
        """The truth at the timestamp (mid-exposure) of the frame last returned."""
        return self._truth

    def display_start_s(self, k: int) -> float:
        """When the projector frame computed from camera frame ``k`` started to be shown."""
        return self._starts[self._source_index.index(k)]

    def displayed(self) -> list[tuple[int, float]]:
        """``(camera frame index, display start)`` of every computed frame, in order."""
        return list(zip(self._source_index, self._starts, strict=True))

    # -- the loop ---------------------------------------------------------------------------

    def observe_output(self, projector_frame: np.ndarray) -> None:
        """The projector frame computed from the camera frame last returned."""
        k = self._k - 1
        if k < 0:
            return
        start = self.timestamp_s(k) + self.latency_s
        if self.jitter_s > 0:
            start += float(self._rng.uniform(-self.jitter_s, self.jitter_s))
        if self._starts:
            start = max(start, self._starts[-1] + 1e-4)  # a projector shows its frames in order
        self._starts.append(start)
        self._shown.append(projector_frame.copy())
        self._source_index.append(k)

    def _shown_at(self, t_s: float) -> int:
        return bisect.bisect_right(self._starts, t_s) - 1

    def read(self, timeout_s: float | None = None):
        if self._ended or self._k >= self.frames:
            self._ended = True
            return None
        j = self._k
        t = self.timestamp_s(j)
        image = self.render_frame(t)
        self._truth = self.truth_at(t)
        self._k += 1
        return self._Frame(image, t)

    def render_frame(self, t_s: float) -> np.ndarray:
        """The camera frame whose exposure is centred on ``t_s`` (8-bit grey, ``(H, W)``)."""
        n, e, ro = self.exposure_samples, self.exposure_s, self.rolling_shutter_s
        span = e + ro
        times = [t_s] if span <= 0 else [t_s - span / 2 + span * (i + 0.5) / n for i in range(n)]
        cache: dict = {}
        acc = None
        h = self.rig.camera.height
        if ro > 0:  # each row's share of each sample: its exposure window against the sample's slot
            row_c = t_s + (np.arange(h) / max(h - 1, 1) - 0.5) * ro
            slot = span / n
        for tau in times:
            shown = self._shown_at(tau)
            pose = self.trajectory.wall3d_from_projector3d(tau)
            self.renderer.rig = self.rig_at(tau)
            key = (shown, pose.tobytes(), id(self.renderer.rig))
            rad = cache.get(key)
            if rad is None:
                rad = self.renderer.radiance(pose, self._shown[shown] if shown >= 0 else None)
                cache[key] = rad
            if ro > 0:
                lo = np.maximum(row_c - e / 2, tau - slot / 2)
                hi = np.minimum(row_c + e / 2, tau + slot / 2)
                wgt = (np.clip(hi - lo, 0, None) / max(e, 1e-12)).astype(np.float32)[:, None]
                term = rad * wgt
            else:
                term = rad * np.float32(1.0 / len(times))
            acc = term if acc is None else acc + term
        return self.renderer.encode(acc)

    # -- source protocol ----------------------------------------------------------------------

    @property
    def ended(self) -> bool:
        return self._ended

    def __iter__(self):
        while True:
            f = self.read()
            if f is None:
                return
            yield f

    def __len__(self) -> int:
        return self.frames

    def close(self) -> None:
        self._ended = True

    def stats(self) -> dict:
        return {"ended": self._ended, "frames": self._k}

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def projector_from_wall_at(rig: RigModel, wall3d_from_projector3d: np.ndarray) -> np.ndarray:
    """The true ``projector_from_wall`` homography of a pose."""
    return plane_homography(rig.projector, invert_rigid(wall3d_from_projector3d))
