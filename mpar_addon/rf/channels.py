"""Depth-aware detection: the maps detection runs on, their beam-matched detectors, the merge.

A scanner's response widens with depth (``sigma = beam_sigma0_mm + beam_sigma_per_mm * depth``),
so no single smoothing and background scale suits a shallow water pipe and a deep drain.  The
:class:`DetectionChannels` of a scan are

* with depth bands (frames carrying :attr:`~mpar_addon.rf.sensor.SensorFrame.bands`, the raw 3D
  image reduced per band): one fused :class:`~mpar_addon.rf.fusion.WallMap` per band, each with
  its band's depth channel, detected at the beam width of the band's centre;
* without (a 2D amplitude image and a depth channel): the pipeline's one map, detected at two
  scales, the beam at 15 % and at 60 % of the depth range.

Each channel's detector (:class:`~mpar_addon.rf.detect.MapDetector`) measures the noise in its
own map (robust MAD of the response and of the curvature across ridges) and thresholds in units
of it, a constant false-alarm rate per channel: a deep band with less signal and the same noise
finds less, as the physics says, and a band full of a layer echo's smooth clutter is no worse
for it (the clutter is removed first).  Live, one channel is brought up to date per call, round
robin, over what changed since its last update, so the cost per fused frame is one incremental
pass whatever the number of channels.  The channels' detections are merged
(:func:`merge_detections`): of the same run seen in several bands the strongest is kept, with
its band's depth, and its extent grown to the union.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from .detect import MapDetector
from .detections import Detection, DetectParams, _radius_with_sigma, merge_runs, polyline_distance
from .fusion import MapGeometry, WallMap, add_to_maps
from .sensor import ScannerSpec, depth_band_edges

__all__ = ["DetectionChannels", "params_for_beam", "merge_detections", "estimate_beam_scale"]


def params_for_beam(base: DetectParams, beam_sigma_mm: float) -> DetectParams:
    """Detector settings for a response of lateral sigma ``beam_sigma_mm``: smoothing ~0.6 of
    it (a matched scale: the curvature's noise falls faster than the ridge's curvature), the
    clutter background at least 4x it (so that the background does not eat the ridge), the
    line tolerance at least half of it; never below ``base``'s."""
    s = float(beam_sigma_mm)
    return replace(
        base,
        smooth_sigma_mm=max(base.smooth_sigma_mm, 0.6 * s),
        background_sigma_mm=max(base.background_sigma_mm, 4.0 * s),
        line_tol_mm=max(base.line_tol_mm, 0.5 * s),
    )


@dataclass
class _Channel:
    name: str
    depth_mm: float
    band: int | None  # index into the band maps; None: the pipeline's main map
    detector: MapDetector
    changed: tuple[int, int, int, int] | None = None
    dets: list[Detection] = field(default_factory=list)


def _union(a, b):
    if a is None or b is None:
        return b if a is None else a
    return (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))


class DetectionChannels:
    """The detection channels of one scan (module docstring).

    Args:
        spec: the scanner (its beam model and depth range).
        geometry, rule: of the pipeline's map (band maps share them).
        params: base detector settings (``smooth_sigma_mm`` etc. are raised per channel).
        n_bands: depth bands (0: none, the main map at two scales).
        full_every: incremental passes between full passes of each channel's detector (None: none).
        coarse_mm_per_px: the grid of the bands whose beam sigma is at least 1.25 times it.
    """

    def __init__(
        self,
        spec: ScannerSpec,
        geometry: MapGeometry,
        rule: str,
        params: DetectParams,
        n_bands: int = 0,
        full_every: int | None = None,
        coarse_mm_per_px: float = 8.0,
    ):
        self.spec = spec
        self.params = params
        self.n_bands = int(n_bands)
        beam = (spec.beam_sigma0_mm, spec.beam_sigma_per_mm)
        self.bands: list[WallMap] = []
        self.channels: list[_Channel] = []
        if self.n_bands:
            edges = depth_band_edges(spec, self.n_bands)
            for b in range(self.n_bands):
                z = 0.5 * (edges[b] + edges[b + 1])
                sig = float(spec.beam_sigma_mm(z))
                # a wide beam needs no fine grid: 8 mm pixels from a sigma of 10 mm (a quarter of
                # the work; the ridge is still ~3 px wide and Steger's fit sub-pixel)
                px = coarse_mm_per_px if sig >= 2.5 * coarse_mm_per_px / 2 else geometry.mm_per_px
                g = geometry if px == geometry.mm_per_px else MapGeometry(geometry.rect_mm, px)
                self.bands.append(WallMap(g, rule))
                det = MapDetector(replace(params_for_beam(params, sig), work_mm_per_px=px), beam, full_every)
                self.channels.append(_Channel(f"band {edges[b]:.0f}-{edges[b + 1]:.0f} mm", z, b, det))
        else:
            z0, z1 = spec.depth_range_mm
            for frac in (0.15, 0.6):
                z = z0 + frac * (z1 - z0)
                det = MapDetector(params_for_beam(params, float(spec.beam_sigma_mm(z))), beam, full_every)
                self.channels.append(_Channel(f"scale of {z:.0f} mm", z, None, det))
        self._next = 0
        self._merged: tuple | None = None  # (the channels' detection keys, merged detections)
        #: the beam's width over the spec's, measured in the data by the last pass
        self.beam_scale = 1.0

    def add_bands(self, bands, band_depth, wall_from_image, weight, timestamp_s) -> bool:
        """Fuse one frame's ``(K, H, W)`` bands (and their depths) into the band maps."""
        ok = add_to_maps(self.bands, bands, wall_from_image, weight, band_depth, timestamp_s)
        if ok:
            for c in self.channels:
                c.changed = _union(c.changed, self.bands[c.band].last_roi)
        return ok

    def mark_changed(self, roi) -> None:
        """The main map was written in ``roi`` (map px): channels on it must look there."""
        for c in self.channels:
            if c.band is None:
                c.changed = _union(c.changed, roi)

    def _map(self, c: _Channel, main: WallMap) -> WallMap:
        return main if c.band is None else self.bands[c.band]

    def detect_live(self, main: WallMap) -> list[Detection]:
        """Bring the next channel (round robin) up to date incrementally; merged detections."""
        c = self.channels[self._next]
        self._next = (self._next + 1) % len(self.channels)
        if c.changed is not None or c.detector.last_pass == "":
            c.dets = c.detector.detect(self._map(c, main), c.changed)
            c.changed = None
        # an update mostly gives back the channel's detections unchanged (the scan away from any
        # utility): the merge (a pass over every channel's detections) is then what it was
        keys = tuple(_dets_key(ch.dets) for ch in self.channels)
        if self._merged is None or self._merged[0] != keys:
            self._merged = (
                keys,
                self._finish(merge_detections([ch.dets for ch in self.channels], self.params)),
            )
        return list(self._merged[1])

    def detect_full(self, main: WallMap) -> list[Detection]:
        """A full pass on every channel; merged detections (what logs, saves and the model get)."""
        self._merged = None
        for c in self.channels:
            c.dets = c.detector.detect(self._map(c, main), None)
            c.changed = None
        return self._finish(merge_detections([ch.dets for ch in self.channels], self.params))

    def _finish(self, dets: list[Detection]) -> list[Detection]:
        """Radii re-estimated with the beam measured in the data (:func:`estimate_beam_scale`)."""
        self.beam_scale = estimate_beam_scale(dets, self.spec)
        if self.beam_scale == 1.0:
            return dets
        beam = (self.spec.beam_sigma0_mm * self.beam_scale, self.spec.beam_sigma_per_mm * self.beam_scale)
        out = []
        for d in dets:
            r, sr = _radius_with_sigma(d.width_mm, d.depth_mm, beam)
            out.append(replace(d, radius_mm=r, radius_sigma_mm=sr))
        return out


def _dets_key(dets: list[Detection]) -> bytes:
    """The exact content of a list of detections, as bytes (NaN compares equal to itself)."""
    out = []
    for d in dets:
        out.append(f"{d.kind}|{d.depth_source}|{d.id}|".encode())
        out.append(np.asarray(d.points_mm, np.float64).tobytes())
        nums = (d.depth_mm, d.confidence, d.snr, d.width_mm, d.radius_mm, d.depth_sigma_mm, d.radius_sigma_mm)
        out.append(np.array(nums, np.float64).tobytes())
    return b"".join(out)


def estimate_beam_scale(dets: list[Detection], spec: ScannerSpec, min_radius_mm: float = 6.0) -> float:
    """How much wider (> 1) or narrower the beam is than the spec's, from the data: ridge widths
    across depth.  Each line with a depth gives an upper bound of the beam at its depth (its
    width less that of a pipe of ``min_radius_mm``, the thinnest pipe expected); the thinnest
    relative to the spec's beam is taken, clipped to 0.5..2.  Needs two lines or more, and is 1
    (the spec trusted) unless the data disagree with it by more than a third (the prior of a
    thinnest pipe is coarse)."""
    ratios = []
    for d in dets:
        if d.kind != "line" or not math.isfinite(d.depth_mm) or d.depth_source != "sensor":
            continue
        sig = d.width_mm / 2.3548
        beam = math.sqrt(max(sig**2 - (0.5 * min_radius_mm) ** 2, 0.25 * sig**2))
        ratios.append(beam / float(spec.beam_sigma_mm(max(d.depth_mm, 0.0))))
    if len(ratios) < 2:
        return 1.0
    scale = float(np.clip(min(ratios), 0.5, 2.0))
    return 1.0 if 0.75 <= scale <= 1.33 else scale


def _crossing_stub(d: Detection, lines: list[Detection], params: DetectParams) -> bool:
    """A short line lying where two longer, non-parallel lines cross: the crossing's blob, whose
    curvature makes a ridge along the bisector, not a utility."""
    if d.length_mm >= 2.0 * params.min_length_mm:
        return False
    reach = max(params.point_clearance_mm, d.width_mm)
    near = [
        k
        for k in lines
        if k is not d
        and k.length_mm > d.length_mm
        and polyline_distance(d.center_mm[None], k.points_mm)[0] <= reach
    ]
    for i, a in enumerate(near):
        for b in near[i + 1 :]:
            if abs(((a.angle_deg - b.angle_deg) + 90.0) % 180.0 - 90.0) > 20.0:
                return True
    return False


def merge_detections(groups: list[list[Detection]], params: DetectParams) -> list[Detection]:
    """One list from the channels' detections: the strongest of a run seen in several channels,
    its extent grown to the union of theirs; points off the lines and apart; ids renumbered
    (lines longest first, then points strongest first)."""
    kept = merge_runs([d for g in groups for d in g if d.kind == "line"], params)
    kept = [d for d in kept if not _crossing_stub(d, kept, params)]
    kept.sort(key=lambda d: -d.length_mm)
    out = [replace(d, id=f"L{i + 1}") for i, d in enumerate(kept)]
    pts = sorted((d for g in groups for d in g if d.kind == "point"), key=lambda d: -d.snr)
    taken: list[Detection] = []
    for p in pts:
        if any(polyline_distance(p.points_mm, ln.points_mm)[0] < params.point_clearance_mm for ln in out):
            continue
        if any(
            float(np.linalg.norm(p.points_mm[0] - q.points_mm[0])) < params.point_clearance_mm for q in taken
        ):
            continue
        taken.append(p)
    out += [replace(d, id=f"P{i + 1}") for i, d in enumerate(taken)]
    return out


def band_summary(channels: DetectionChannels) -> list[dict]:
    """Per channel: name, centre depth, the detector's scales and noise (for logs)."""
    out = []
    for c in channels.channels:
        p = c.detector.params
        sn, sc = c.detector._noise
        out.append(
            {
                "channel": c.name,
                "depth_mm": round(c.depth_mm, 1),
                "smooth_sigma_mm": round(p.smooth_sigma_mm, 2),
                "background_sigma_mm": round(p.background_sigma_mm, 1),
                "noise": None if not math.isfinite(sn) else float(f"{sn:.4g}"),
                "curvature_noise": None if not math.isfinite(sc) else float(f"{sc:.4g}"),
            }
        )
    return out
