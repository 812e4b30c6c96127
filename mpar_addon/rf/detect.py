"""Finding utilities in a fused RF map: straight runs (pipes, conduits) and compact targets.

Input is a fused map (:class:`mpar_addon.rf.fusion.WallMap`, or its arrays with a
:class:`~mpar_addon.rf.fusion.MapGeometry`); output is a list of :class:`Detection` in wall mm
(x right, y up), each with a depth behind the face, a confidence in 0..1 and a signal-to-noise
ratio.  :func:`compare_with_design` matches detections with the as-designed elements.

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
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from ..errors import GeometryError
from ..geometry import apply_homography, as_points2
from .fusion import MapGeometry, WallMap

__all__ = [
    "DetectParams",
    "Detection",
    "DesignedElement",
    "Comparison",
    "detect",
    "detect_map",
    "MapDetector",
    "compare_with_design",
    "polyline_distance",
    "sample_segment",
]


@dataclass(frozen=True)
class DetectParams:
    """Detector settings (lengths in wall mm)."""

    work_mm_per_px: float = 4.0
    min_weight: float = 0.3
    background_sigma_mm: float = 40.0
    smooth_sigma_mm: float = 4.0
    ridge_snr: float = 4.0
    anisotropy: float = 2.0
    line_tol_mm: float = 6.0
    angle_tol_deg: float = 15.0
    min_length_mm: float = 80.0
    min_support: float = 0.5
    max_gap_mm: float = 40.0
    ridge_amp_snr: float = 1.0
    point_snr: float = 6.0
    point_isotropy: float = 0.35
    point_clearance_mm: float = 30.0
    min_sigma_ratio: float = 0.6
    depth_min_mm: float = 0.0
    depth_max_mm: float = 300.0


@dataclass(frozen=True)
class Detection:
    """A detected utility.

    Attributes:
        kind: ``"line"`` (pipe, conduit) or ``"point"`` (compact target).
        points_mm: ``(2, 2)`` start and end (line) or ``(1, 2)`` centre (point), wall mm.
        depth_mm: estimated depth behind the wall face (NaN if unknown).
        confidence: 0..1 (signal strength and, for lines, how continuously the run is seen).
        snr: mean response over the noise.
        width_mm: apparent full width at half maximum of the response.
        depth_source: ``"sensor"`` (depth channel) or ``"width"`` (beam model).
        id: ``"L1"``, ``"P1"``: stable for a given map.
        radius_mm: the target's radius estimated from the width left after the beam's own
            spread at that depth (coarse: +-50 %; NaN when the depth is unknown).
    """

    kind: str
    points_mm: np.ndarray
    depth_mm: float
    confidence: float
    snr: float
    width_mm: float
    depth_source: str = "sensor"
    id: str = ""
    radius_mm: float = float("nan")

    @property
    def center_mm(self) -> np.ndarray:
        return self.points_mm.mean(axis=0)

    @property
    def direction(self) -> np.ndarray:
        """Unit 2-vector along a line (x >= 0 half-plane); ``(0, 0)`` for a point."""
        if self.kind != "line":
            return np.zeros(2)
        d = self.points_mm[1] - self.points_mm[0]
        return d / max(float(np.linalg.norm(d)), 1e-12)

    @property
    def length_mm(self) -> float:
        return float(np.linalg.norm(self.points_mm[-1] - self.points_mm[0]))

    @property
    def angle_deg(self) -> float:
        """Direction angle from the wall's x axis, in [0, 180)."""
        d = self.direction
        return math.degrees(math.atan2(d[1], d[0])) % 180.0

    def to_dict(self) -> dict:
        return {
            "id": self.id,
            "kind": self.kind,
            "points_mm": np.round(self.points_mm, 2).tolist(),
            "center_mm": np.round(self.center_mm, 2).tolist(),
            "direction": np.round(self.direction, 5).tolist(),
            "angle_deg": round(self.angle_deg, 3),
            "length_mm": round(self.length_mm, 2),
            "depth_mm": None if not math.isfinite(self.depth_mm) else round(self.depth_mm, 2),
            "depth_source": self.depth_source,
            "confidence": round(self.confidence, 4),
            "snr": round(self.snr, 3),
            "width_mm": round(self.width_mm, 2),
            "radius_mm": None if not math.isfinite(self.radius_mm) else round(self.radius_mm, 1),
        }

    @classmethod
    def from_dict(cls, d: dict) -> Detection:
        depth = d.get("depth_mm")
        return cls(
            str(d["kind"]),
            as_points2(d["points_mm"], "detection points_mm", 1),
            float("nan") if depth is None else float(depth),
            float(d["confidence"]),
            float(d["snr"]),
            float(d["width_mm"]),
            str(d.get("depth_source", "sensor")),
            str(d.get("id", "")),
            float("nan") if d.get("radius_mm") is None else float(d["radius_mm"]),
        )


# ---------------------------------------------------------------------------------------------
# Helpers


def sample_segment(points_mm: np.ndarray, step_mm: float = 2.0) -> np.ndarray:
    """Points every ``step_mm`` along a polyline ``(N, 2)`` (ends included) -> ``(M, 2)``."""
    pts = as_points2(points_mm, "polyline", 1)
    if len(pts) == 1:
        return pts.copy()
    out = [pts[:1]]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        n = max(1, int(math.ceil(np.linalg.norm(b - a) / step_mm)))
        t = np.arange(1, n + 1)[:, None] / n
        out.append(a + t * (b - a))
    return np.vstack(out)


def polyline_distance(points_mm: np.ndarray, polyline_mm: np.ndarray) -> np.ndarray:
    """Distance ``(N,)`` from each point ``(N, 2)`` to the polyline ``(M, 2)`` (segments, end caps)."""
    p = as_points2(points_mm, "points")
    line = as_points2(polyline_mm, "polyline", 1)
    if len(line) == 1:
        return np.linalg.norm(p - line[0], axis=1)
    best = np.full(len(p), np.inf)
    for a, b in zip(line[:-1], line[1:], strict=True):
        ab = b - a
        l2 = float(ab @ ab)
        t = np.zeros(len(p)) if l2 == 0 else np.clip(((p - a) @ ab) / l2, 0.0, 1.0)
        best = np.minimum(best, np.linalg.norm(p - (a + t[:, None] * ab), axis=1))
    return best


def _radius_estimate(width_mm: float, depth_mm: float, beam: tuple[float, float]) -> float:
    """Radius from the response's FWHM: ``sigma^2 = beam(depth)^2 + (r / 2)^2`` (the simulator's model)."""
    if not math.isfinite(depth_mm):
        return float("nan")
    sig = width_mm / 2.3548
    sig_beam = beam[0] + beam[1] * depth_mm
    return float(np.clip(2.0 * math.sqrt(max(sig**2 - sig_beam**2, 0.0)), 3.0, 100.0))


def _gauss(img: np.ndarray, sigma_px: float) -> np.ndarray:
    return cv2.GaussianBlur(img, (0, 0), sigma_px, borderType=cv2.BORDER_REPLICATE)


def _background(vm: np.ndarray, m: np.ndarray, sigma_px: float) -> np.ndarray:
    """Normalised Gaussian smoothing ``G(vm) / G(m)`` (outside the array = no data).

    Computed on a 4x coarser grid (the result is smooth anyway); the caller keeps crops aligned
    to multiples of 4 so that a crop's background equals the whole map's.
    """
    h, w = vm.shape
    k = 4 if sigma_px >= 4 else 1
    if k > 1 and h >= k and w >= k:
        hp, wp = -(-h // k) * k, -(-w // k) * k
        both = np.zeros((hp, wp, 2), np.float32)
        both[:h, :w, 0], both[:h, :w, 1] = vm, m
        small = cv2.resize(both, (wp // k, hp // k), interpolation=cv2.INTER_AREA)
        small = cv2.GaussianBlur(small, (0, 0), sigma_px / k, borderType=cv2.BORDER_CONSTANT)
        big = cv2.resize(small, (wp, hp), interpolation=cv2.INTER_LINEAR)[:h, :w]
        num, den = big[..., 0], big[..., 1]
    else:
        num = cv2.GaussianBlur(vm, (0, 0), sigma_px, borderType=cv2.BORDER_CONSTANT)
        den = cv2.GaussianBlur(m, (0, 0), sigma_px, borderType=cv2.BORDER_CONSTANT)
    return num / np.maximum(den, 1e-6)


def _mad_sigma(values: np.ndarray, max_samples: int = 4096) -> float:
    """Robust standard deviation (1.4826 MAD); a regular subsample of large sets is enough."""
    if values.size == 0:
        return float("nan")
    if values.size > max_samples:
        values = values[:: values.size // max_samples]
    med = float(np.median(values))
    return 1.4826 * float(np.median(np.abs(values - med)))


# ---------------------------------------------------------------------------------------------
# Detection


@dataclass
class _Ridge:
    xy: np.ndarray  # (N, 2) work px, sub-pixel
    angle: np.ndarray  # (N,) line direction in [0, pi)
    snr: np.ndarray  # (N,)
    sigma_px: np.ndarray  # (N,) apparent Gaussian width across the ridge (work px)
    depth: np.ndarray  # (N,) depth channel at the point (NaN if none)
    weight: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) depth-channel weight
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # (N,) connected ridge component


def _pooled_inputs(acc: np.ndarray, rule: str, bbox, geometry: MapGeometry, params: DetectParams):
    """Crop the map's accumulators to ``bbox`` and sum-pool them to the working resolution.

    Returns ``(value, weight, depth | None, depth_weight | None, wall_from_work, work_mm)``.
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
    )


_KX = np.array([[-0.5, 0.0, 0.5]], np.float32)
_KXX = np.array([[1.0, -2.0, 1.0]], np.float32)
_KXY = np.array([[0.25, 0.0, -0.25], [0.0, 0.0, 0.0], [-0.25, 0.0, 0.25]], np.float32)


def _hessian(r: np.ndarray):
    """Gradient, Hessian and its eigenvalues of ``r`` (central differences)."""

    def f(k):
        return cv2.filter2D(r, cv2.CV_32F, k, borderType=cv2.BORDER_REPLICATE)

    gx, gy = f(_KX), f(_KX.T)
    hxx, hyy, hxy = f(_KXX), f(_KXX.T), f(_KXY)
    tr = hxx + hyy
    disc = np.sqrt((hxx - hyy) ** 2 + 4 * hxy**2)
    return gx, gy, hxx, hxy, hyy, 0.5 * (tr - disc), 0.5 * (tr + disc)


_FIELDS = ("r", "inner", "gx", "gy", "hxx", "hxy", "hyy", "lam_lo", "lam_hi", "depth", "depth_w")


def _fields(v, w, depth, depth_w, background, params: DetectParams, s_mm: float) -> dict[str, np.ndarray]:
    """Per-pixel fields of a window: clutter-free smoothed response ``r``, the ``inner`` mask
    (observed, off the rim), its derivatives and Hessian eigenvalues, the depth channel."""
    seen = w > params.min_weight
    m = seen.astype(np.float32)
    resid = np.where(seen, v - background, 0.0).astype(np.float32)
    sm_px = params.smooth_sigma_mm / s_mm
    num = cv2.GaussianBlur(resid, (0, 0), sm_px, borderType=cv2.BORDER_CONSTANT)
    den = cv2.GaussianBlur(m, (0, 0), sm_px, borderType=cv2.BORDER_CONSTANT)
    # normalised convolution, so the rim of the observed area is no false edge
    r = np.where(seen, num / np.maximum(den, 1e-6), 0.0).astype(np.float32)
    # the rim's background estimate is one-sided: leave it out
    inner = (
        cv2.erode(seen.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=max(1, int(round(sm_px)))) > 0
    )
    gx, gy, hxx, hxy, hyy, lam_lo, lam_hi = _hessian(r)
    shape = v.shape
    return {
        "r": r, "inner": inner, "gx": gx, "gy": gy, "hxx": hxx, "hxy": hxy, "hyy": hyy,
        "lam_lo": lam_lo, "lam_hi": lam_hi,
        "depth": depth if depth is not None else np.full(shape, np.nan, np.float32),
        "depth_w": depth_w if depth_w is not None else np.zeros(shape, np.float32),
    }  # fmt: skip


def _noise(F: dict) -> tuple[float, float]:
    """Robust noise of the response and of its across-ridge curvature over the inner pixels."""
    inner = F["inner"]
    if inner.sum() < 16:
        return float("nan"), float("nan")
    return _mad_sigma(F["r"][inner]), _mad_sigma(F["lam_lo"][inner])


_RIDGE_FIELDS = ("ridge", "ridge_cc", "ox", "oy", "angle", "snr", "sigma", "peak")


def _ridge_pixels(F: dict, sigma_n: float, sigma_c: float, params: DetectParams) -> dict[str, np.ndarray]:
    """Per-pixel ridge candidates of a window: mask, sub-pixel offset (Steger), direction,
    curvature SNR, apparent width; and the point-target candidate mask ``peak``."""
    r, inner, lam_lo, lam_hi = F["r"], F["inner"], F["lam_lo"], F["lam_hi"]
    strength = -lam_lo / sigma_c
    cand = inner & (strength > params.ridge_snr) & (r > params.ridge_amp_snr * sigma_n)
    cand &= -lam_lo >= params.anisotropy * np.abs(lam_hi)
    shape = r.shape
    out = {k: np.zeros(shape, np.float32) for k in _RIDGE_FIELDS}
    out["ridge_cc"] = cand.copy()  # components are taken before the sub-pixel test thins them
    ys, xs = np.nonzero(cand)
    if ys.size:
        hxx, hxy, hyy = F["hxx"][ys, xs], F["hxy"][ys, xs], F["hyy"][ys, xs]
        ph = 0.5 * np.arctan2(2 * hxy, hxx - hyy)  # eigenvector of lam_hi: along the ridge
        nx, ny = -np.sin(ph), np.cos(ph)  # across the ridge
        lo = lam_lo[ys, xs]
        t = -(F["gx"][ys, xs] * nx + F["gy"][ys, xs] * ny) / lo  # Steger: the profile's peak
        ox, oy = t * nx, t * ny
        keep = (np.abs(ox) <= 0.5) & (np.abs(oy) <= 0.5)
        cand[ys[~keep], xs[~keep]] = False
        ys, xs, ox, oy, ph, lo = ys[keep], xs[keep], ox[keep], oy[keep], ph[keep], lo[keep]
        out["ox"][ys, xs], out["oy"][ys, xs] = ox, oy
        out["angle"][ys, xs] = np.mod(ph, np.pi)
        out["snr"][ys, xs] = strength[ys, xs]
        out["sigma"][ys, xs] = np.sqrt(np.maximum(-r[ys, xs] / lo, 1e-6))
    out["ridge"] = cand
    dil = cv2.dilate(r, np.ones((3, 3), np.uint8))
    peak = inner & (r >= dil) & (r > 0) & (-lam_hi / sigma_c > params.point_snr)
    out["peak"] = peak & (
        lam_hi <= params.point_isotropy * lam_lo
    )  # both curvatures alike (lam_lo <= lam_hi < 0)
    return out


def _ridges(F: dict, R: dict, min_extent_px: float) -> _Ridge | None:
    """Gather the ridge points of a window, dropping short isolated fragments (noise)."""
    _, labels, stats, _ = cv2.connectedComponentsWithStats(R["ridge_cc"].astype(np.uint8), connectivity=8)
    extent = np.hypot(stats[:, cv2.CC_STAT_WIDTH], stats[:, cv2.CC_STAT_HEIGHT])
    long_enough = extent >= min_extent_px
    long_enough[0] = False
    ys, xs = np.nonzero(long_enough[labels] & R["ridge"])
    if ys.size < 3:
        return None
    return _Ridge(
        np.stack([xs + R["ox"][ys, xs], ys + R["oy"][ys, xs]], axis=1).astype(np.float64),
        R["angle"][ys, xs].astype(np.float64),
        R["snr"][ys, xs].astype(np.float64),
        R["sigma"][ys, xs].astype(np.float64),
        F["depth"][ys, xs],
        F["depth_w"][ys, xs],
        labels[ys, xs],
    )


def _fit_line(xy: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Weighted total least squares line: centroid and unit direction (x >= 0)."""
    ws = w.sum()
    c = (xy * w[:, None]).sum(axis=0) / ws
    d = xy - c
    sxx = float((w * d[:, 0] ** 2).sum())
    syy = float((w * d[:, 1] ** 2).sum())
    sxy = float((w * d[:, 0] * d[:, 1]).sum())
    a = 0.5 * math.atan2(2 * sxy, sxx - syy)
    u = np.array([math.cos(a), math.sin(a)])
    if u[0] < 0 or (u[0] == 0 and u[1] < 0):
        u = -u
    return c, u


def _angle_diff(a: np.ndarray, b: float) -> np.ndarray:
    d = np.abs(np.mod(a - b, np.pi))
    return np.minimum(d, np.pi - d)


def _grow_lines(ridge: _Ridge, subset: np.ndarray, params: DetectParams, s_mm: float, min_len: float) -> list:
    """Straight pieces among the ridge points ``subset``: ``[(endpoints (2, 2) work px, members)]``.

    Seeds are taken strongest first; a seed collects the points near its line and parallel to it,
    the line is refitted (weighted TLS) until the set is stable, the run around the seed is cut at
    gaps, and kept if at least ``min_len`` px long and continuous enough.
    """
    xy, ang, snr = ridge.xy[subset], ridge.angle[subset], ridge.snr[subset]
    avail = np.ones(len(subset), bool)
    min_pts = max(3, int(0.5 * min_len))
    tol = params.line_tol_mm / s_mm
    ang_tol = math.radians(params.angle_tol_deg)
    gap = params.max_gap_mm / s_mm
    out = []
    for seed in np.argsort(-snr, kind="stable"):
        if not avail[seed]:
            continue
        if np.count_nonzero(avail) < min_pts:
            break
        c, u = xy[seed], np.array([math.cos(ang[seed]), math.sin(ang[seed])])
        idx = None
        for _ in range(4):
            ok = avail & (np.abs((xy - c) @ np.array([-u[1], u[0]])) <= tol)
            ok &= _angle_diff(ang, math.atan2(u[1], u[0]) % np.pi) <= ang_tol
            new_idx = np.flatnonzero(ok)
            if new_idx.size < 3:
                idx = None
                break
            if idx is not None and np.array_equal(new_idx, idx):
                break
            idx = new_idx
            c, u = _fit_line(xy[idx], snr[idx])
        if idx is None:
            avail[seed] = False
            continue
        t = (xy[idx] - c) @ u
        srt = np.argsort(t, kind="stable")
        ts, ids = t[srt], idx[srt]
        cuts = np.flatnonzero(np.diff(ts) > gap) + 1
        k = (
            int(np.searchsorted(cuts, int(np.flatnonzero(ids == seed)[0]), side="right"))
            if seed in ids
            else -1
        )
        if k < 0:
            avail[seed] = False
            continue
        bounds = np.concatenate([[0], cuts, [len(ts)]])
        members = ids[bounds[k] : bounds[k + 1]]
        avail[members] = False
        avail[seed] = False
        if members.size < 3:
            continue
        c, u = _fit_line(xy[members], snr[members])
        t = (xy[members] - c) @ u
        if float(t.max() - t.min()) + 1.0 >= min_len:
            out.append((np.array([c + u * t.min(), c + u * t.max()]), subset[members]))
    return out


def _moments(xy: np.ndarray, w: np.ndarray, labels: np.ndarray, n: int) -> np.ndarray:
    """``(n, 6)`` weighted sums ``[W, Sx, Sy, Sxx, Sxy, Syy]`` of the points of each label."""
    x, y = xy[:, 0], xy[:, 1]
    cols = (w, w * x, w * y, w * x * x, w * x * y, w * y * y)
    return np.stack([np.bincount(labels, c, minlength=n) for c in cols], axis=1)


def _lines_from_moments(m: np.ndarray):
    """Weighted TLS lines of moment rows: centroids ``(n, 2)``, directions ``(n, 2)`` (x >= 0),
    rms distance across ``(n,)`` and spread along ``(n,)`` (weighted standard deviations)."""
    wsum = np.maximum(m[:, 0], 1e-12)
    c = m[:, 1:3] / wsum[:, None]
    cxx = m[:, 3] / wsum - c[:, 0] ** 2
    cxy = m[:, 4] / wsum - c[:, 0] * c[:, 1]
    cyy = m[:, 5] / wsum - c[:, 1] ** 2
    a = 0.5 * np.arctan2(2 * cxy, cxx - cyy)
    u = np.empty_like(c)
    u[:, 0], u[:, 1] = np.cos(a), np.sin(a)
    u[(u[:, 0] < 0) | ((u[:, 0] == 0) & (u[:, 1] < 0))] *= -1
    half, dev = 0.5 * (cxx + cyy), np.hypot(0.5 * (cxx - cyy), cxy)
    return c, u, np.sqrt(np.maximum(half - dev, 0.0)), np.sqrt(np.maximum(half + dev, 0.0))


def _support(t: np.ndarray) -> float:
    """Share of the 2-px bins along a run that hold ridge points (a weak ridge is intermittent)."""
    t0 = t.min()
    length = float(t.max() - t0) + 1.0
    return np.count_nonzero(np.bincount(((t - t0) / 2.0).astype(np.int64))) / math.ceil(length / 2.0)


def _pair_test(
    items: list, tol: float, ang_tol: float, reach: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For all pairs of pieces: may they merge (upper triangle, bool), their end-to-end gap; and
    each piece's own rms distance to its line."""
    mom = np.stack([m for m, _, _ in items])
    ends = np.stack([e for _, e, _ in items])  # (n, 2, 2)
    _, _, rms, _ = _lines_from_moments(mom)
    d = ends[:, 1] - ends[:, 0]
    length = np.maximum(np.hypot(d[:, 0], d[:, 1]), 1e-9)
    u = d / length[:, None]
    nrm = np.stack([-u[:, 1], u[:, 0]], axis=1)
    theta = np.arctan2(u[:, 1], u[:, 0]) % np.pi
    dth = np.abs(theta[:, None] - theta[None, :])
    dth = np.minimum(dth, np.pi - dth)
    rel = ends[None, :, :, :] - ends[:, None, None, 0, :]  # (i, j, end, xy): j's ends from i's start
    t = np.einsum("ijkc,ic->ijk", rel, u)
    off = np.abs(np.einsum("ijkc,ic->ijk", rel, nrm)).max(axis=2)
    gap = np.maximum(t.min(axis=2) - length[:, None], -t.max(axis=2))
    ok = (dth <= ang_tol) & (gap <= reach) & (off <= 3 * tol)
    # either piece may be the reference (a short piece's own direction is the less certain)
    ok, gap = ok | ok.T, np.minimum(gap, gap.T)
    ok &= np.triu(np.ones_like(ok), 1)
    ii, jj = np.nonzero(ok)
    if ii.size:
        _, _, rms_joint, _ = _lines_from_moments(mom[ii] + mom[jj])
        ok[ii, jj] = rms_joint <= np.maximum(0.5 * tol, 1.3 * np.maximum(rms[ii], rms[jj]))
    return ok, gap, rms


def _join(parts: list) -> tuple[tuple, float]:
    """One piece from several (moments summed, ends projected on the joint line) and its rms."""
    m = np.sum([p[0] for p in parts], axis=0)
    c, u, rms, _ = _lines_from_moments(m[None])
    tt = (np.vstack([p[1] for p in parts]) - c[0]) @ u[0]
    ends = np.array([c[0] + u[0] * tt.min(), c[0] + u[0] * tt.max()])
    return (m, ends, np.concatenate([p[2] for p in parts])), float(rms[0])


def _merge_collinear(pieces: list, params: DetectParams, s_mm: float) -> list:
    """Join pieces of one straight run that a crossing or a gap in coverage split.

    Two pieces may merge if parallel, close end to end (``4 * max_gap_mm``: the ridge of a deep
    pipe vanishes for several centimetres either side of a strong shallow one it crosses), and
    one line fits both (its rms distance under half the line tolerance, or not much above each
    piece's own).  Chains of such pairs are merged at once when one line fits the whole chain;
    otherwise closest pairs first.  ``pieces``: ``[(moments (6,), ends (2, 2), members)]``; a
    merged piece's moments are the sum of its parts', so every joint fit is O(1).
    """
    tol = params.line_tol_mm / s_mm
    ang_tol = math.radians(params.angle_tol_deg)
    reach = 4 * params.max_gap_mm / s_mm
    items = list(pieces)
    if len(items) < 2:
        return items
    ok, gap, rms = _pair_test(items, tol, ang_tol, reach)
    parent = list(range(len(items)))

    def root(i):
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i, j in zip(*np.nonzero(ok), strict=True):
        parent[root(int(i))] = root(int(j))
    groups: dict[int, list[int]] = {}
    for i in range(len(items)):
        groups.setdefault(root(i), []).append(i)
    out = []
    for members in groups.values():
        parts = [items[i] for i in members]
        if len(parts) == 1:
            out.append(parts[0])
            continue
        joined, rms_joint = _join(parts)
        if rms_joint <= max(0.5 * tol, 1.3 * float(rms[members].max())):
            out.append(joined)
            continue
        # the chain is not one line (e.g. two parallel runs bridged by a short piece): pairwise
        while len(parts) > 1:
            ok, gap, _ = _pair_test(parts, tol, ang_tol, reach)
            if not ok.any():
                break
            i, j = np.unravel_index(np.argmin(np.where(ok, gap, np.inf)), ok.shape)
            merged, _ = _join([parts[i], parts[j]])
            del parts[max(i, j)], parts[min(i, j)]
            parts.append(merged)
        out.extend(parts)
    return out


def _segments(ridge: _Ridge, params: DetectParams, s_mm: float) -> list:
    """Straight utilities: ``[(ends (2, 2) work px, member indices)]``.

    Every ridge component is first tested as one straight run, all at once from weighted moments
    (most are: crossings break ridges apart); compact blobs (a point target's ring of ridge points)
    are dropped; the rest are split by seed growing.  Pieces are then merged across crossings and
    gaps, and kept if long and continuous enough.
    """
    min_len = params.min_length_mm / s_mm
    piece_min = 0.25 * min_len
    tol = params.line_tol_mm / s_mm
    ang_tol = math.radians(params.angle_tol_deg)
    gap = params.max_gap_mm / s_mm
    present = np.flatnonzero(np.bincount(ridge.label))  # (np.unique, but cheaper on small sets)
    remap = np.zeros(int(present[-1]) + 1, np.int64)
    remap[present] = np.arange(present.size)
    labs, lab = present, remap[ridge.label]
    n = labs.size
    counts = np.bincount(lab, minlength=n)
    mom = _moments(ridge.xy, ridge.snr, lab, n)
    c, u, rms, spread = _lines_from_moments(mom)
    rel = ridge.xy - c[lab]
    t = np.einsum("ij,ij->i", rel, u[lab])
    res = np.abs(rel[:, 0] * -u[lab, 1] + rel[:, 1] * u[lab, 0])
    theta = np.arctan2(u[:, 1], u[:, 0]) % np.pi
    dang = np.abs(ridge.angle - theta[lab])
    dang = np.minimum(dang, np.pi - dang)
    worst_res, worst_ang = np.zeros(n), np.zeros(n)
    tmin, tmax, worst_gap = np.full(n, np.inf), np.full(n, -np.inf), np.zeros(n)
    np.maximum.at(worst_res, lab, res)
    np.maximum.at(worst_ang, lab, dang)
    np.minimum.at(tmin, lab, t)
    np.maximum.at(tmax, lab, t)
    order = np.lexsort((t, lab))
    same = lab[order][1:] == lab[order][:-1]
    np.maximum.at(worst_gap, lab[order][1:][same], np.diff(t[order])[same])
    extent = tmax - tmin + 1.0
    big = counts >= max(3, int(0.125 * min_len))
    straight = big & (worst_res <= tol) & (worst_ang <= ang_tol) & (worst_gap <= gap) & (extent >= piece_min)
    blob = (rms > 0.35 * spread) & (extent < 4 * min_len)
    # support of every component as one run: occupied 2-px bins along its line
    bins = np.floor((t - tmin[lab]) / 2.0).astype(np.int64)
    occ = np.zeros((n, int(bins.max()) + 1), bool)
    occ[lab, bins] = True
    occupied = occ.sum(axis=1)
    support = occupied / np.ceil(extent / 2.0)
    pieces = []
    members_of = np.split(order, np.flatnonzero(~same) + 1)  # indices per label (label order)
    for k in np.argsort(-counts, kind="stable"):
        if not big[k] or blob[k] and not straight[k]:
            continue
        if straight[k]:
            if support[k] >= params.min_support:
                ends = np.array([c[k] + u[k] * tmin[k], c[k] + u[k] * tmax[k]])
                pieces.append((mom[k], ends, members_of[k]))
            continue
        idx = members_of[k]
        inl = idx[(res[idx] <= tol) & (dang[idx] <= ang_tol)]
        if inl.size >= 0.95 * idx.size:
            # nearly straight: a few stray pixels where another ridge touches it; refit without them
            m = _moments(ridge.xy[inl], ridge.snr[inl], np.zeros(inl.size, int), 1)[0]
            ci, ui, _, _ = _lines_from_moments(m[None])
            ti = np.sort((ridge.xy[inl] - ci[0]) @ ui[0])
            if ti[-1] - ti[0] + 1.0 >= piece_min and not np.any(np.diff(ti) > gap):
                if _support(ti) >= params.min_support:
                    pieces.append((m, np.array([ci[0] + ui[0] * ti[0], ci[0] + ui[0] * ti[-1]]), inl))
                continue
        for ends, members in _grow_lines(ridge, idx, params, s_mm, piece_min):
            tt = (ridge.xy[members] - ends[0]) @ (
                (ends[1] - ends[0]) / max(float(np.linalg.norm(ends[1] - ends[0])), 1e-9)
            )
            if _support(tt) >= params.min_support:
                m = _moments(ridge.xy[members], ridge.snr[members], np.zeros(len(members), int), 1)[0]
                pieces.append((m, ends, members))
    out = []
    for _, ends, members in _merge_collinear(pieces, params, s_mm):
        d = ends[1] - ends[0]
        length = float(np.hypot(d[0], d[1]))
        if (
            length + 1.0 >= min_len
            and _support((ridge.xy[members] - ends[0]) @ (d / max(length, 1e-9))) >= params.min_support
        ):
            out.append((ends, members))
    return out


def _true_sigma(measured: np.ndarray, smooth: float, background: float, dims: int) -> np.ndarray:
    """A Gaussian target's own width from the width the detector measures (``sqrt(-r / r'')`` at
    the peak), undoing the smoothing and the clutter background's subtraction (all in px).

    For a profile ``exp(-x^2 / 2 sigma^2)`` across ``dims`` dimensions (1 for a line, 2 for a blob),
    smoothed by ``smooth`` and less its background of ``background``: with ``s1^2 = sigma^2 +
    smooth^2`` and ``s2^2 = s1^2 + background^2``, ``r(0) ~ s1^-d - s2^-d`` and
    ``-r''(0) ~ s1^-(d+2) - s2^-(d+2)``; the ratio grows monotonically with ``sigma``: inverted by
    table lookup.
    """
    ratio, sig = _sigma_table(float(smooth), float(background), int(dims))
    return np.interp(np.asarray(measured, float), ratio, sig)


@functools.lru_cache(maxsize=16)
def _sigma_table(smooth: float, background: float, dims: int) -> tuple[np.ndarray, np.ndarray]:
    sig = np.linspace(0.05, 4.0 * background, 400)
    s1 = np.sqrt(sig**2 + smooth**2)
    s2 = np.sqrt(s1**2 + background**2)
    return np.sqrt((s1**-dims - s2**-dims) / (s1 ** -(dims + 2) - s2 ** -(dims + 2))), sig


def _depth_estimate(
    ridge: _Ridge, idx: np.ndarray, s_mm: float, smooth_px: float, beam, params
) -> tuple[float, str, float]:
    """Depth (from the depth channel, else from the width), its source, and the FWHM in mm."""
    sig_px = float(
        _true_sigma(np.median(ridge.sigma_px[idx]), smooth_px, params.background_sigma_mm / s_mm, 1)
    )
    width_mm = 2.3548 * sig_px * s_mm
    d = ridge.depth[idx]
    w = ridge.weight[idx]
    ok = np.isfinite(d) & (w > 0)
    if ok.sum() >= 3:
        # response-weighted median: robust to the few pixels where noise won the depth argmax
        o = np.argsort(d[ok], kind="stable")
        cw = np.cumsum(w[ok][o])
        depth = float(d[ok][o][np.searchsorted(cw, 0.5 * cw[-1])])
        return depth, "sensor", width_mm
    sigma0, per_mm = beam
    if per_mm > 0:
        depth = (sig_px * s_mm - sigma0) / per_mm
        return float(np.clip(depth, params.depth_min_mm, params.depth_max_mm)), "width", width_mm
    return float("nan"), "none", width_mm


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
    v, w, depth, depth_w, wall_from_work, s_mm = prep
    seen = w > params.min_weight
    if seen.sum() < 16:
        return []
    m = seen.astype(np.float32)
    F = _fields(v, w, depth, depth_w, _background(v * m, m, params.background_sigma_mm / s_mm), params, s_mm)
    sigma_n, sigma_c = _noise(F)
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
        depth_est, src, width_mm = _depth_estimate(ridge, members, s_mm, sm_px, beam, params)
        if width_mm / 2.3548 < params.min_sigma_ratio * beam[0]:
            continue  # narrower than the beam can make
        line_ends.append(ends_mm)
        snr = float(np.mean(ridge.snr[members]))
        d = ends_px[1] - ends_px[0]
        support = min(
            1.0, _support((ridge.xy[members] - ends_px[0]) @ (d / max(float(np.hypot(d[0], d[1])), 1e-9)))
        )
        conf = float(np.clip(support * (1.0 - math.exp(-(snr - params.ridge_snr + 1.0) / 4.0)), 0.0, 1.0))
        radius = _radius_estimate(width_mm, depth_est, beam)
        dets.append(
            Detection("line", ends_mm, depth_est, conf, snr, width_mm, src, f"L{len(dets) + 1}", radius)
        )
    dets += _points(F, R["peak"], sigma_c, wall_from_work, s_mm, sm_px, line_ends, params, beam)
    return dets


class MapDetector:
    """Detection that follows a growing map cheaply.

    A full pass (:func:`detect_map`) costs in proportion to the scanned area; a new scan only
    changes the map inside its footprint.  So between full passes (every ``full_every`` updates,
    and whenever asked without ``changed``) the clutter background is recomputed on its coarse
    grid over the observed area, and the fine fields only over the footprint and where the
    background moved (one ``sigma`` around it, plus the smoothing's and Hessian's reach), into
    cached whole-map arrays; ridge, line and point extraction then runs on the
    cache with the noise levels of the last full pass.  A full pass also runs when the observed
    area has grown by a quarter since the last one (the noise estimate of a young map is poor).  Full passes and the incremental updates
    use crops aligned to the background's coarse grid, so a region recomputed incrementally holds
    exactly what a full pass computes; outside it, the background's change (under ``exp(-1/2)``
    of its peak change) is picked up at the next full pass.  Needs the map at the
    detector's working resolution (``mm_per_px == work_mm_per_px``); otherwise every pass is full.
    """

    def __init__(
        self,
        params: DetectParams | None = None,
        beam: tuple[float, float] = (5.0, 0.12),
        full_every: int = 15,
    ):
        self.params = params or DetectParams()
        self.beam = beam
        self.full_every = int(full_every)
        self._F: dict | None = None
        self._R: dict = {}
        self._coarse = np.zeros((0, 0, 2), np.float32)
        self._key = None
        self._noise = (float("nan"), float("nan"))
        self._since_full = 0
        self._area_at_full = 0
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
        area = (bbox[2] - bbox[0]) * (bbox[3] - bbox[1])
        stale = self._since_full >= self.full_every or area > 1.25 * self._area_at_full
        if changed is None or self._F is None or key != self._key or stale:
            return self._full(wall_map, bbox, key)
        return self._partial(wall_map, bbox, changed)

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
            self._F = {k: np.zeros((h, w), bool if k == "inner" else np.float32) for k in _FIELDS}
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
        self._noise = _noise(F)
        if not all(v > 0 for v in self._noise):
            return []
        R = _ridge_pixels(F, *self._noise, self.params)
        for k in _FIELDS:
            self._F[k][y0:y1, x0:x1] = F[k]
        for k in _RIDGE_FIELDS:
            self._R[k][y0:y1, x0:x1] = R[k]
        self._since_full = 0
        self._area_at_full = (bbox[2] - bbox[0]) * (bbox[3] - bbox[1])
        self.last_pass = "full"
        return self._extract(wall_map, bbox)

    def _partial(self, wall_map: WallMap, bbox, changed) -> list[Detection]:
        g = wall_map.geometry
        p = self.params
        fine = int(math.ceil(3 * p.smooth_sigma_mm / g.mm_per_px)) + 3  # smoothing, erosion, Hessian
        reach = int(math.ceil(p.background_sigma_mm / g.mm_per_px)) + fine  # where the fields change
        self._pool(wall_map, self._crop(changed, g.shape, 0))
        qx0, qy0, qx1, qy1 = self._crop(changed, g.shape, reach)
        box = self._crop((qx0, qy0, qx1, qy1), g.shape, fine)
        x0, y0, x1, y1 = box
        b = self._crop(bbox, g.shape, 8)
        F = self._compute(wall_map, box, (min(b[0], x0), min(b[1], y0), max(b[2], x1), max(b[3], y1)))
        R = _ridge_pixels(F, *self._noise, p)
        sl = (slice(qy0 - y0, qy1 - y0), slice(qx0 - x0, qx1 - x0))
        for k in _FIELDS:
            self._F[k][qy0:qy1, qx0:qx1] = F[k][sl]
        for k in _RIDGE_FIELDS:
            self._R[k][qy0:qy1, qx0:qx1] = R[k][sl]
        self._since_full += 1
        self.last_pass = "partial"
        return self._extract(wall_map, bbox)

    def _extract(self, wall_map: WallMap, bbox) -> list[Detection]:
        sigma_n, sigma_c = self._noise
        if not (sigma_n > 0 and sigma_c > 0):
            return []
        x0, y0, x1, y1 = self._crop(bbox, wall_map.geometry.shape, 8)
        F = {k: a[y0:y1, x0:x1] for k, a in self._F.items()}
        R = {k: a[y0:y1, x0:x1] for k, a in self._R.items()}
        s = wall_map.geometry.mm_per_px
        wall_from_work = wall_map.geometry.wall_from_map @ np.array([[1.0, 0, x0], [0, 1.0, y0], [0, 0, 1.0]])
        return _extract(F, R, sigma_c, wall_from_work, s, self.params, self.beam)


def _points(
    F: dict, cand: np.ndarray, sigma_c, wall_from_work, s_mm, sm_px, line_ends, params, beam
) -> list[Detection]:
    """Point targets at the blob candidates ``cand``, away from the lines, strongest first."""
    r, depth = F["r"], F["depth"]
    gx, gy, hxx, hxy, hyy, lam_lo, lam_hi = (
        F[k] for k in ("gx", "gy", "hxx", "hxy", "hyy", "lam_lo", "lam_hi")
    )
    ys, xs = np.nonzero(cand)
    if ys.size == 0:
        return []
    # sub-pixel peak: one Newton step x = -H^-1 g (clipped to a pixel)
    a, b, c = hxx[ys, xs], hxy[ys, xs], hyy[ys, xs]
    det = a * c - b * b
    det = np.where(np.abs(det) > 1e-12, det, 1e-12)
    g0, g1 = gx[ys, xs], gy[ys, xs]
    sx = np.clip(-(c * g0 - b * g1) / det, -1.0, 1.0)
    sy = np.clip(-(-b * g0 + a * g1) / det, -1.0, 1.0)
    p_all = apply_homography(wall_from_work, np.stack([xs + sx, ys + sy], axis=1))
    clear = np.ones(len(p_all), bool)
    for e in line_ends:
        clear &= polyline_distance(p_all, e) >= params.point_clearance_mm
    pts: list[Detection] = []
    strength = -lam_hi[ys, xs] / sigma_c
    for o in np.argsort(-strength, kind="stable"):
        if not clear[o]:
            continue
        y, x = int(ys[o]), int(xs[o])
        p_mm = p_all[o : o + 1]
        if any(np.linalg.norm(p_mm[0] - q.points_mm[0]) < params.point_clearance_mm for q in pts):
            continue
        snr = float(strength[o])
        sig_px = float(
            _true_sigma(
                math.sqrt(max(-r[y, x] / min(lam_lo[y, x], -1e-12), 1e-6)),
                sm_px,
                params.background_sigma_mm / s_mm,
                2,
            )
        )
        if sig_px * s_mm < params.min_sigma_ratio * beam[0]:
            continue  # narrower than the beam can make: an impulse, not a target
        if math.isfinite(float(depth[y, x])):
            d_est, src = float(depth[y, x]), "sensor"
        else:
            d_est = (sig_px * s_mm - beam[0]) / max(beam[1], 1e-9)
            d_est, src = float(np.clip(d_est, params.depth_min_mm, params.depth_max_mm)), "width"
        conf = float(np.clip(1.0 - math.exp(-(snr - params.point_snr + 1.0) / 4.0), 0.0, 1.0))
        width = 2.3548 * sig_px * s_mm
        radius = _radius_estimate(width, d_est, beam)
        pts.append(Detection("point", p_mm, d_est, conf, snr, width, src, f"P{len(pts) + 1}", radius))
    return pts


# ---------------------------------------------------------------------------------------------
# Scan versus design


@dataclass(frozen=True)
class DesignedElement:
    """An as-designed element from the model, projected on the wall.

    ``points_mm``: ``(N, 2)`` wall mm, or ``(N, 3)`` with z < 0 behind the face (depth = -z);
    ``kind`` ``"line"`` (a run's centreline) or ``"point"``.
    """

    name: str
    points_mm: np.ndarray
    kind: str = "line"
    guid: str | None = None
    radius_mm: float | None = None

    def __post_init__(self):
        p = np.asarray(self.points_mm, dtype=np.float64)
        if p.ndim != 2 or p.shape[1] not in (2, 3) or len(p) < 1 or not np.all(np.isfinite(p)):
            raise GeometryError(
                f"designed element {self.name!r}: points_mm must be finite (N, 2|3), got {p.shape}"
            )
        object.__setattr__(self, "points_mm", p)

    @property
    def points_2d(self) -> np.ndarray:
        return self.points_mm[:, :2]

    @property
    def depth_mm(self) -> float | None:
        return float(-self.points_mm[:, 2].mean()) if self.points_mm.shape[1] == 3 else None


@dataclass(frozen=True)
class Comparison:
    """How one detection and/or one designed element agree.

    ``status``: ``"agrees"`` (within tolerance), ``"offset"`` (matched, but off by more than the
    tolerance), ``"unexpected"`` (detected, not in the model), ``"missing"`` (in the model, in the
    scanned area, not detected), ``"not_scanned"`` (in the model, outside the scanned area).
    """

    status: str
    detection: Detection | None
    element: DesignedElement | None
    offset_mm: float = float("nan")
    angle_deg: float = float("nan")
    depth_diff_mm: float = float("nan")

    def to_dict(self) -> dict:
        def r(x):
            return None if not math.isfinite(x) else round(float(x), 2)

        return {
            "status": self.status,
            "detection": self.detection.id if self.detection else None,
            "element": self.element.name if self.element else None,
            "element_guid": self.element.guid if self.element else None,
            "offset_mm": r(self.offset_mm),
            "angle_deg": r(self.angle_deg),
            "depth_diff_mm": r(self.depth_diff_mm),
        }


def compare_with_design(
    detections: list[Detection],
    designed: list[DesignedElement],
    scanned=None,
    tol_mm: float = 25.0,
    tol_deg: float = 10.0,
    match_mm: float = 120.0,
    match_deg: float = 30.0,
) -> list[Comparison]:
    """Match detections with designed elements (greedy by distance, one to one).

    Args:
        detections: from :func:`detect`.
        designed: as-designed elements on this wall.
        scanned: optional callable ``(N, 2) wall mm -> (N,) bool``: inside the scanned area.  An
            undetected designed element is ``"missing"`` if half its length or 150 mm of it was
            scanned, else ``"not_scanned"``.  ``None``: everything counts as scanned.
        tol_mm, tol_deg: within these a match ``"agrees"``, beyond it is an ``"offset"``.
        match_mm, match_deg: farther than this, the two are unrelated.
    """
    pairs = []
    for i, det in enumerate(detections):
        samples = sample_segment(det.points_mm, 5.0)
        for j, el in enumerate(designed):
            if el.kind != det.kind:
                continue
            if det.kind == "line":
                el_pts = el.points_2d
                dist = float(polyline_distance(samples, el_pts).mean())
                # direction of the designed run near the detection: its closest segment
                seg_angle = _closest_segment_angle(el_pts, det.center_mm)
                ang = abs(((det.angle_deg - seg_angle) + 90.0) % 180.0 - 90.0)
                if ang > match_deg:
                    continue
            else:
                dist = float(polyline_distance(det.points_mm, el.points_2d)[0])
                ang = float("nan")
            if dist <= match_mm:
                pairs.append((dist, i, j, ang))
    pairs.sort(key=lambda p: (p[0], p[1], p[2]))
    used_d, used_e = set(), set()
    out: list[Comparison] = []
    for dist, i, j, ang in pairs:
        if i in used_d or j in used_e:
            continue
        used_d.add(i)
        used_e.add(j)
        det, el = detections[i], designed[j]
        ok = dist <= tol_mm and (det.kind != "line" or ang <= tol_deg)
        dd = det.depth_mm - el.depth_mm if el.depth_mm is not None else float("nan")
        out.append(Comparison("agrees" if ok else "offset", det, el, dist, ang, dd))
    for i, det in enumerate(detections):
        if i not in used_d:
            out.append(Comparison("unexpected", det, None))
    for j, el in enumerate(designed):
        if j in used_e:
            continue
        status = "missing"
        if scanned is not None:
            samples = sample_segment(el.points_2d, 5.0)
            inside = np.asarray(scanned(samples), bool)
            length = (
                float(np.sum(np.linalg.norm(np.diff(el.points_2d, axis=0), axis=1)))
                if len(samples) > 1
                else 0.0
            )
            # missing only where enough of it was scanned to have been seen
            if inside.mean() * length < min(0.5 * length, 150.0) or not inside.any():
                status = "not_scanned"
        out.append(Comparison(status, None, el))
    return out


def _closest_segment_angle(polyline: np.ndarray, p: np.ndarray) -> float:
    if len(polyline) == 1:
        return 0.0
    best, ang = np.inf, 0.0
    for a, b in zip(polyline[:-1], polyline[1:], strict=True):
        d = float(polyline_distance(p[None], np.array([a, b]))[0])
        if d < best:
            best = d
            u = b - a
            ang = math.degrees(math.atan2(u[1], u[0])) % 180.0
    return ang
