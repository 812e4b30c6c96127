"""Finding utilities in a fused RF map: straight runs (pipes, conduits) and compact targets.

Input is a fused map (:class:`mpar_addon.rf.fusion.WallMap`, or its arrays with a
:class:`~mpar_addon.rf.fusion.MapGeometry`); output is a list of :class:`~mpar_addon.rf.detections.Detection` in wall mm
(x right, y up), each with a depth behind the face, a confidence in 0..1 and a signal-to-noise
ratio.  :func:`mpar_addon.rf.design.compare_with_design` matches detections with the as-designed
elements.

The detector (:func:`detect`, :func:`detect_map`; :class:`MapDetector` for a map that grows
frame by frame):

1. reads the observed part of the map at ``work_mm_per_px`` (sum-pooled if the map is finer);
2. removes the slowly varying wall clutter (normalised Gaussian of ``background_sigma_mm``) and
   smooths by ``smooth_sigma_mm``, both as normalised convolutions, so unobserved pixels neither
   darken their neighbours nor make a false edge at the rim;
3. takes the Hessian of the result: a ridge pixel has a strongly negative curvature across and a
   weak one along; its position across the ridge is refined to sub-pixel by Steger's method
   (Steger 1998, "An unbiased detector of curvilinear structures").  Thresholds are in units of
   the robust (MAD) noise of the curvature, which separates narrow utilities from smooth clutter
   far better than the amplitude does;
4. turns each connected set of ridge pixels into a straight piece (one weighted total-least-
   squares fit per component, from moments; seed growing only for components that are not
   straight), drops compact blobs, and merges collinear pieces across crossings and gaps;
5. finds blobs (both curvatures strongly negative and alike) away from the lines: point targets;
6. estimates depth from the map's depth channel (response-weighted median along the run), or, for
   a sensor without one, from the ridge's width through the scanner's beam model
   (``sigma = beam_sigma0_mm + beam_sigma_per_mm * depth``).

Steps 2-3 are :mod:`mpar_addon.rf.map_fields`, 4 and 6 :mod:`mpar_addon.rf.lines`, 5
:mod:`mpar_addon.rf.points`; this module reads the map and assembles their results.  The records
(:class:`~mpar_addon.rf.detections.DetectParams`, :class:`~mpar_addon.rf.detections.Detection`)
are :mod:`mpar_addon.rf.detections`.
"""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np

from ..errors import GeometryError
from ..geometry import apply_homography
from .detections import Detection, DetectParams, _radius_with_sigma, merge_runs
from .fusion import MapGeometry, WallMap
from .lines import _depth_estimate, _ridges, _segments, _support
from .map_fields import (
    _FIELDS,
    _RIDGE_FIELDS,
    NOISE_TILE_PX,
    _background,
    _fields,
    _noise,
    _ridge_pixels,
    _rim_px,
    _tile_noise,
)
from .points import _points

__all__ = ["detect", "detect_map", "MapDetector"]


def _pooled_inputs(acc: np.ndarray, rule: str, bbox, geometry: MapGeometry, params: DetectParams):
    """Crop the map's accumulators to ``bbox`` and sum-pool them to the working resolution.

    Returns ``(value, weight, depth | None, depth_weight | None, wall_from_work, work_mm, origin)``,
    ``origin`` the window's first pixel on the absolute working grid.
    """
    f = max(1, int(round(params.work_mm_per_px / geometry.mm_per_px)))
    gh, gw = acc.shape[:2]
    x0, y0, x1, y1 = bbox
    # pad, and align to the background's coarse grid (4 work px) like MapDetector's crops
    x0, y0 = max(0, (x0 - 8 * f) // (4 * f) * (4 * f)), max(0, (y0 - 8 * f) // (4 * f) * (4 * f))
    x1, y1 = min(gw, x1 + 8 * f), min(gh, y1 + 8 * f)
    h, w = (y1 - y0) // f, (x1 - x0) // f
    if h < 1 or w < 1:
        return None
    crop = acc[y0 : y0 + h * f, x0 : x0 + w * f]
    if rule != "mean":
        crop = crop.copy()
        crop[..., 0] *= crop[..., 1]
    if f > 1:
        pooled = cv2.resize(crop, (w, h), interpolation=cv2.INTER_AREA)
    else:
        pooled = crop
    vw, ww, dnum, dden = (pooled[..., k] for k in range(4))
    value = np.where(ww > 1e-9, vw / np.maximum(ww, 1e-9), 0.0).astype(np.float32)
    depth = depth_w = None
    if np.any(dden > 1e-9):
        depth = np.where(dden > 1e-9, dnum / np.maximum(dden, 1e-9), np.nan).astype(np.float32)
        depth_w = dden
    map_from_work = np.array([[f, 0.0, x0 + (f - 1) / 2], [0.0, f, y0 + (f - 1) / 2], [0.0, 0.0, 1.0]])
    return (
        value,
        ww.astype(np.float32),
        depth,
        depth_w,
        geometry.wall_from_map @ map_from_work,
        geometry.mm_per_px * f,
        (x0 // f, y0 // f),
    )


def detect(
    value: np.ndarray,
    weight: np.ndarray,
    geometry: MapGeometry,
    depth_mm: np.ndarray | None = None,
    params: DetectParams | None = None,
    beam: tuple[float, float] = (5.0, 0.12),
) -> list[Detection]:
    """Detect straight utilities and point targets in a fused map given as arrays.

    Args:
        value: ``(H, W)`` float32 fused response (the map's grid, ``geometry.shape``).
        weight: ``(H, W)`` float32 observation weight (0 = never seen).
        geometry: the map's placement on the wall.
        depth_mm: optional ``(H, W)`` float32 response-weighted depth (NaN where unknown).
        params: detector settings.
        beam: ``(beam_sigma0_mm, beam_sigma_per_mm)`` of the scanner, for width-based depth.

    Returns:
        Lines first (longest first), then points (strongest first); ids ``L1..``, ``P1..``.
    """
    v = np.asarray(value, np.float32)
    w = np.asarray(weight, np.float32)
    if v.ndim != 2 or w.shape != v.shape or v.shape != geometry.shape:
        raise GeometryError(f"map value {v.shape} and weight {w.shape} must both be {geometry.shape}")
    if not (np.all(np.isfinite(v)) and np.all(np.isfinite(w))):
        raise GeometryError("map value and weight must be finite")
    acc = np.zeros((*v.shape, 4), np.float32)
    acc[..., 0] = v * w
    acc[..., 1] = w
    if depth_mm is not None:
        d = np.asarray(depth_mm, np.float32)
        if d.shape != v.shape:
            raise GeometryError(f"map depth {d.shape} must be {geometry.shape}")
        ok = np.isfinite(d)
        acc[..., 3] = np.where(ok, v * w, 0.0)
        acc[..., 2] = np.where(ok, d, 0.0) * acc[..., 3]
    seen = w > 1e-3
    rows, cols = np.flatnonzero(seen.any(axis=1)), np.flatnonzero(seen.any(axis=0))
    if rows.size == 0:
        return []
    bbox = (int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1)
    return _detect_acc(acc, "mean", bbox, geometry, params or DetectParams(), beam)


def detect_map(
    wall_map: WallMap, params: DetectParams | None = None, beam: tuple[float, float] = (5.0, 0.12)
) -> list[Detection]:
    """:func:`detect` on a :class:`~mpar_addon.rf.fusion.WallMap` (reads its accumulators in place)."""
    bbox = wall_map.observed_bbox()
    if bbox is None:
        return []
    return _detect_acc(
        wall_map.accumulators, wall_map.rule, bbox, wall_map.geometry, params or DetectParams(), beam
    )


def _window_inputs(acc: np.ndarray, rule: str, x0: int, y0: int, x1: int, y1: int):
    """Value, weight, depth, depth weight of the map window ``[y0:y1, x0:x1]`` (no resampling)."""
    crop = acc[y0:y1, x0:x1]
    ww = crop[..., 1]
    vw = crop[..., 0] if rule == "mean" else crop[..., 0] * ww
    value = np.where(ww > 1e-9, vw / np.maximum(ww, 1e-9), 0.0).astype(np.float32)
    dden = crop[..., 3]
    if not np.any(dden > 1e-9):
        return value, ww, None, None
    depth = np.where(dden > 1e-9, crop[..., 2] / np.maximum(dden, 1e-9), np.nan).astype(np.float32)
    return value, ww, depth, dden


def _detect_acc(acc, rule, bbox, geometry: MapGeometry, params: DetectParams, beam) -> list[Detection]:
    """One full, stateless detection pass over the map's observed ``bbox``."""
    prep = _pooled_inputs(acc, rule, bbox, geometry, params)
    if prep is None:
        return []
    v, w, depth, depth_w, wall_from_work, s_mm, origin = prep
    seen = w > params.min_weight
    if seen.sum() < 16:
        return []
    m = seen.astype(np.float32)
    F = _fields(v, w, depth, depth_w, _background(v * m, m, params.background_sigma_mm / s_mm), params, s_mm)
    sigma_n, sigma_c = _noise(F, origin)
    if not (sigma_n > 0 and sigma_c > 0):
        return []
    return _extract(
        F, _ridge_pixels(F, sigma_n, sigma_c, params), sigma_c, wall_from_work, s_mm, params, beam
    )


def _extract(
    F: dict, R: dict, sigma_c: float, wall_from_work, s_mm: float, params: DetectParams, beam
) -> list[Detection]:
    """Lines and points from a window's fields ``F`` and ridge pixels ``R`` (``wall_from_work``:
    the window's pixels -> wall mm)."""
    sm_px = params.smooth_sigma_mm / s_mm
    ridge = _ridges(F, R, 0.4 * params.min_length_mm / s_mm)
    segs = []
    if ridge is not None:
        segs = _segments(ridge, params, s_mm)
        segs.sort(key=lambda e: -float(np.linalg.norm(e[0][1] - e[0][0])))
    dets: list[Detection] = []
    line_ends = []
    for ends_px, members in segs:
        ends_mm = apply_homography(wall_from_work, ends_px)
        if (ends_mm[1, 0], ends_mm[1, 1]) < (ends_mm[0, 0], ends_mm[0, 1]):
            ends_mm = ends_mm[::-1].copy()
        length_mm = float(np.linalg.norm(ends_mm[1] - ends_mm[0]))
        depth_est, src, width_mm, depth_sigma, width_sigma = _depth_estimate(
            ridge, members, s_mm, sm_px, beam, params, length_mm
        )
        if width_mm / 2.3548 < params.min_sigma_ratio * beam[0]:
            continue  # narrower than the beam can make
        line_ends.append(ends_mm)
        snr = float(np.mean(ridge.snr[members]))
        d = ends_px[1] - ends_px[0]
        support = min(
            1.0, _support((ridge.xy[members] - ends_px[0]) @ (d / max(float(np.hypot(d[0], d[1])), 1e-9)))
        )
        conf = float(np.clip(support * (1.0 - math.exp(-(snr - params.ridge_snr + 1.0) / 4.0)), 0.0, 1.0))
        radius, radius_sigma = _radius_with_sigma(width_mm, depth_est, beam, width_sigma)
        dets.append(
            Detection(
                "line",
                ends_mm,
                depth_est,
                conf,
                snr,
                width_mm,
                src,
                f"L{len(dets) + 1}",
                radius,
                depth_sigma,
                radius_sigma,
            )  # fmt: skip
        )
    dets += _points(F, R["peak"], sigma_c, wall_from_work, s_mm, sm_px, line_ends, params, beam)
    return dets


class MapDetector:
    """Detection that follows a growing map at a cost that does not grow with it.

    A full pass (:func:`detect_map`) costs in proportion to the scanned area; a new scan only
    changes the map inside its footprint.  After a first full pass (and whenever asked without
    ``changed``), each update recomputes only around what changed: the clutter background on its
    coarse grid under the footprint, blurred over the footprint's reach; the fine fields (smoothing,
    Hessian, ridge pixels) over the footprint and where the background moved (one ``sigma``
    around it, plus the smoothing's and Hessian's reach), into cached whole-map arrays; the noise
    of the tiles there (``map_fields.NOISE_TILE_PX``; the noise is the median over all tiles, so a
    constant false-alarm rate without a pass over the map); and lines and points in a window of
    ``extract_reach_mm`` around it.  The detections there replace the cached ones lying wholly
    inside the window; a cached line that reaches out of it is kept, joined with the window's
    piece of the same run.  A region recomputed incrementally holds exactly what a full pass
    computes (crops aligned to the background's coarse grid); outside it, the background's
    change (under ``exp(-1/2)`` of its peak change) waits for the next full pass.
    ``full_every``: a full pass every that many updates (``None``: only when asked).  Needs the
    map at the detector's working resolution (``mm_per_px == work_mm_per_px``); otherwise every
    pass is full.
    """

    def __init__(
        self,
        params: DetectParams | None = None,
        beam: tuple[float, float] = (5.0, 0.12),
        full_every: int | None = None,
        extract_reach_mm: float = 160.0,
    ):
        self.params = params or DetectParams()
        self.beam = beam
        self.full_every = None if full_every is None else int(full_every)
        self.extract_reach_mm = float(extract_reach_mm)
        self._F: dict | None = None
        self._R: dict = {}
        self._coarse = np.zeros((0, 0, 2), np.float32)
        self._key = None
        self._noise = (float("nan"), float("nan"))
        self._tiles: dict = {}
        self._dets: list[Detection] = []
        self._since_full = 0
        self.last_pass = ""

    def detect(self, wall_map: WallMap, changed: tuple[int, int, int, int] | None = None) -> list[Detection]:
        """Detections of ``wall_map``; ``changed`` = map px ``(x0, y0, x1, y1)`` written since the last call."""
        g = wall_map.geometry
        bbox = wall_map.observed_bbox()
        if bbox is None:
            return []
        f = max(1, int(round(self.params.work_mm_per_px / g.mm_per_px)))
        key = (g.rect_mm, g.mm_per_px, wall_map.rule)
        if f != 1:
            self.last_pass = "full"
            return _detect_acc(wall_map.accumulators, wall_map.rule, bbox, g, self.params, self.beam)
        stale = self.full_every is not None and self._since_full >= self.full_every
        if changed is None or self._F is None or key != self._key or stale:
            self._dets = self._full(wall_map, bbox, key)
        else:
            self._dets = self._partial(wall_map, bbox, changed)
        return list(self._dets)

    def _crop(self, box, shape, halo: int) -> tuple[int, int, int, int]:
        # aligned to 4 px (the background's coarse grid) and clipped to the map
        h, w = shape
        x0, y0, x1, y1 = box
        x0, y0 = max(0, (x0 - halo) // 4 * 4), max(0, (y0 - halo) // 4 * 4)
        return x0, y0, min(w, x1 + halo), min(h, y1 + halo)

    def _pool(self, wall_map: WallMap, box) -> None:
        """Refresh the coarse (4 x 4 mean) grid of ``(v * m, m)`` under ``box`` (aligned to 4)."""
        p = self.params
        h, w = wall_map.geometry.shape
        x0, y0 = box[0], box[1]
        x1, y1 = min(w, -(-box[2] // 4) * 4), min(h, -(-box[3] // 4) * 4)
        v, wt, _, _ = _window_inputs(wall_map.accumulators, wall_map.rule, x0, y0, x1, y1)
        m = (wt > p.min_weight).astype(np.float32)
        hh, ww = v.shape
        hp, wp = -(-hh // 4) * 4, -(-ww // 4) * 4
        both = np.zeros((hp, wp, 2), np.float32)
        both[:hh, :ww, 0], both[:hh, :ww, 1] = v * m, m
        self._coarse[y0 // 4 : y0 // 4 + hp // 4, x0 // 4 : x0 // 4 + wp // 4] = cv2.resize(
            both, (wp // 4, hp // 4), interpolation=cv2.INTER_AREA
        )

    def _background_of(self, box, region, sigma_px: float) -> np.ndarray:
        """The clutter background under ``box``: the coarse grid blurred over ``region`` (the
        observed area; outside it there is no data), upsampled only where needed."""
        ch, cw = self._coarse.shape[:2]
        cx0, cy0 = region[0] // 4, region[1] // 4
        cx1, cy1 = min(cw, -(-region[2] // 4)), min(ch, -(-region[3] // 4))
        blurred = cv2.GaussianBlur(
            self._coarse[cy0:cy1, cx0:cx1], (0, 0), sigma_px / 4, borderType=cv2.BORDER_CONSTANT
        )
        x0, y0, x1, y1 = box
        # one coarse cell of margin: inside it the upsampling equals that of the whole region
        sx0, sy0 = max(cx0, x0 // 4 - 1), max(cy0, y0 // 4 - 1)
        sx1, sy1 = min(cx1, -(-x1 // 4) + 1), min(cy1, -(-y1 // 4) + 1)
        sub = blurred[sy0 - cy0 : sy1 - cy0, sx0 - cx0 : sx1 - cx0]
        up = cv2.resize(sub, ((sx1 - sx0) * 4, (sy1 - sy0) * 4), interpolation=cv2.INTER_LINEAR)
        part = up[y0 - 4 * sy0 : y1 - 4 * sy0, x0 - 4 * sx0 : x1 - 4 * sx0]
        return part[..., 0] / np.maximum(part[..., 1], 1e-6)

    def _compute(self, wall_map: WallMap, box, region) -> dict:
        """Fields of the window ``box`` (aligned to 4), the background from the coarse grid."""
        p, g = self.params, wall_map.geometry
        x0, y0, x1, y1 = box
        v, w, depth, depth_w = _window_inputs(wall_map.accumulators, wall_map.rule, x0, y0, x1, y1)
        bg = self._background_of(box, region, p.background_sigma_mm / g.mm_per_px)
        return _fields(v, w, depth, depth_w, bg, p, g.mm_per_px)

    def _full(self, wall_map: WallMap, bbox, key) -> list[Detection]:
        g = wall_map.geometry
        h, w = g.shape
        if self._F is None or key != self._key:
            self._F = {k: np.zeros((h, w), bool if k in ("inner", "core") else np.float32) for k in _FIELDS}
            self._R = {
                k: np.zeros((h, w), bool if k in ("ridge", "ridge_cc", "peak") else np.float32)
                for k in _RIDGE_FIELDS
            }
            self._coarse = np.zeros((-(-h // 4), -(-w // 4), 2), np.float32)
            self._key = key
        for a in (*self._F.values(), *self._R.values(), self._coarse):
            a[...] = 0
        self._F["depth"][...] = np.nan
        box = self._crop(bbox, (h, w), 8)
        x0, y0, x1, y1 = box
        self._pool(wall_map, box)
        F = self._compute(wall_map, box, box)
        self._tiles = _tile_noise(F, (x0, y0))
        self._noise = _noise(F, (x0, y0))
        if not all(v > 0 for v in self._noise):
            return []
        R = _ridge_pixels(F, *self._noise, self.params)
        for k in _FIELDS:
            self._F[k][y0:y1, x0:x1] = F[k]
        for k in _RIDGE_FIELDS:
            self._R[k][y0:y1, x0:x1] = R[k]
        self._since_full = 0
        self.last_pass = "full"
        return self._extract(wall_map, bbox)

    def _partial(self, wall_map: WallMap, bbox, changed) -> list[Detection]:
        g = wall_map.geometry
        p = self.params
        # smoothing, erosions (rim and point core), Hessian
        fine = int(math.ceil(3 * p.smooth_sigma_mm / g.mm_per_px)) + 3 + _rim_px(p, g.mm_per_px)
        reach = int(math.ceil(p.background_sigma_mm / g.mm_per_px)) + fine  # where the fields change
        self._pool(wall_map, self._crop(changed, g.shape, 0))
        qx0, qy0, qx1, qy1 = self._crop(changed, g.shape, reach)
        box = self._crop((qx0, qy0, qx1, qy1), g.shape, fine)
        x0, y0, x1, y1 = box
        # the background's blur reaches 3 sigma: blurring the coarse grid over the box grown by
        # that gives, inside the box, what a blur over the whole map gives
        b = self._crop(box, g.shape, int(math.ceil(3 * p.background_sigma_mm / g.mm_per_px)) + 4)
        F = self._compute(wall_map, box, b)
        R = _ridge_pixels(F, *self._noise, p)
        sl = (slice(qy0 - y0, qy1 - y0), slice(qx0 - x0, qx1 - x0))
        for k in _FIELDS:
            self._F[k][qy0:qy1, qx0:qx1] = F[k][sl]
        for k in _RIDGE_FIELDS:
            self._R[k][qy0:qy1, qx0:qx1] = R[k][sl]
        # the noise of the tiles whose centre the scan covered (where the map changed most; a
        # sweep visits them all); the map's noise: the median over all tiles
        t = NOISE_TILE_PX
        cx0, cy0, cx1, cy1 = changed
        for ty in range(max(0, (cy0 - t // 2) // t + 1), min(g.shape[0] // t, (cy1 - t // 2 - 1) // t + 1)):
            for tx in range(
                max(0, (cx0 - t // 2) // t + 1), min(g.shape[1] // t, (cx1 - t // 2 - 1) // t + 1)
            ):
                sub = {
                    k: self._F[k][ty * t : (ty + 1) * t, tx * t : (tx + 1) * t]
                    for k in ("r", "inner", "lam_lo")
                }
                self._tiles.pop((ty, tx), None)
                self._tiles.update(_tile_noise(sub, (tx * t, ty * t)))
        if len(self._tiles) >= 3:
            v = np.array(list(self._tiles.values()))
            self._noise = (float(np.median(v[:, 0])), float(np.median(v[:, 1])))
        self._since_full += 1
        self.last_pass = "partial"
        # lines and points in a window around the change, joined with the cached ones
        r = int(math.ceil(self.extract_reach_mm / g.mm_per_px))
        wx0, wy0, wx1, wy1 = self._crop(changed, g.shape, r)
        ob = self._crop(bbox, g.shape, 8)
        wx0, wy0, wx1, wy1 = max(wx0, ob[0]), max(wy0, ob[1]), min(wx1, ob[2]), min(wy1, ob[3])
        if (wx0, wy0, wx1, wy1) == ob:
            return self._extract(wall_map, bbox)
        new = self._extract(wall_map, bbox, (wx0, wy0, wx1, wy1))
        return _join_window(self._dets, new, g, (wx0, wy0, wx1, wy1), p)

    def _extract(self, wall_map: WallMap, bbox, window=None) -> list[Detection]:
        sigma_n, sigma_c = self._noise
        if not (sigma_n > 0 and sigma_c > 0):
            return []
        x0, y0, x1, y1 = self._crop(bbox, wall_map.geometry.shape, 8) if window is None else window
        F = {k: a[y0:y1, x0:x1] for k, a in self._F.items()}
        R = {k: a[y0:y1, x0:x1] for k, a in self._R.items()}
        s = wall_map.geometry.mm_per_px
        wall_from_work = wall_map.geometry.wall_from_map @ np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
        return _extract(F, R, sigma_c, wall_from_work, s, self.params, self.beam)


def _join_window(
    old: list[Detection], new: list[Detection], g: MapGeometry, window, params
) -> list[Detection]:
    """The cached detections with those of the map ``window`` (px) put in: cached ones lying
    wholly inside it are replaced; a cached line reaching out of it is kept and joined with the
    window's piece of the same run (:func:`~mpar_addon.rf.detections.merge_runs`)."""
    x0, y0, x1, y1 = window
    c = apply_homography(g.wall_from_map, np.array([[x0 - 0.5, y1 - 0.5], [x1 - 0.5, y0 - 0.5]], float))
    lo, hi = c.min(axis=0) + 1.0, c.max(axis=0) - 1.0

    def inside(d):
        return bool(np.all((d.points_mm >= lo) & (d.points_mm <= hi)))

    keep = [d for d in old if not inside(d)]
    # only lines near the window can join the window's: the others pass as they are
    reach = 4 * params.max_gap_mm

    def near(d):
        return bool(
            np.all(d.points_mm.max(axis=0) >= lo - reach) and np.all(d.points_mm.min(axis=0) <= hi + reach)
        )

    far = [d for d in keep if d.kind == "line" and not near(d)]
    lines = far + merge_runs([d for d in keep + new if d.kind == "line" and near(d)], params)
    lines.sort(key=lambda d: -d.length_mm)
    pts = [d for d in keep if d.kind == "point"] + [d for d in new if d.kind == "point"]
    out = [replace(d, id=f"L{i + 1}") for i, d in enumerate(lines)]
    taken: list[Detection] = []
    for q in sorted(pts, key=lambda d: -d.snr):
        if any(
            float(np.linalg.norm(q.points_mm[0] - t.points_mm[0])) < params.point_clearance_mm for t in taken
        ):
            continue
        taken.append(q)
    return out + [replace(d, id=f"P{i + 1}") for i, d in enumerate(taken)]
