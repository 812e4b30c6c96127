"""What the RF detector finds: its settings, a detection, and the geometry both sides of it share.

:class:`DetectParams` (lengths in wall mm) configures :mod:`mpar_addon.rf.detect`; a
:class:`Detection` is a straight run (``"line"``) or a compact target (``"point"``) in wall mm (x
right, y up) with a depth behind the face, a confidence in 0..1 and a signal-to-noise ratio.
:func:`sample_segment` and :func:`polyline_distance` measure polylines ``(N, 2)`` wall mm; the
width model (a Gaussian target's own width from the measured one, its radius from that width
and the beam) is shared by the line and point stages.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np

from ..geometry import as_points2

__all__ = ["DetectParams", "Detection", "polyline_distance", "sample_segment", "same_run", "absorb"]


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
    point_rim_mm: float = 24.0
    point_beam_ratio: float = 0.45
    min_sigma_ratio: float = 0.6
    depth_min_mm: float = 0.0
    depth_max_mm: float = 300.0
    depth_step_mm: float = 5.75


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
        depth_sigma_mm, radius_sigma_mm: one-sigma uncertainties of ``depth_mm`` and
            ``radius_mm`` (NaN when unknown).

    ``depth_mm`` is the depth of the reflection, the target's near surface (a radar's echo comes
    from the first interface); its centre is :attr:`center_depth_mm` = depth + radius.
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
    depth_sigma_mm: float = float("nan")
    radius_sigma_mm: float = float("nan")

    @property
    def center_depth_mm(self) -> float:
        """Depth of the target's centre (axis of a pipe): near-surface depth + radius (NaN if
        either is unknown)."""
        return self.depth_mm + self.radius_mm

    @property
    def center_depth_sigma_mm(self) -> float:
        """One-sigma uncertainty of :attr:`center_depth_mm` (depth and radius errors independent)."""
        return math.hypot(self.depth_sigma_mm, self.radius_sigma_mm)

    @property
    def center_mm(self) -> np.ndarray:
        return self.points_mm.mean(axis=0)

    @functools.cached_property
    def direction(self) -> np.ndarray:
        """Unit 2-vector along a line (x >= 0 half-plane); ``(0, 0)`` for a point."""
        if self.kind != "line":
            return np.zeros(2)
        d = self.points_mm[1] - self.points_mm[0]
        return d / max(float(np.linalg.norm(d)), 1e-12)

    @functools.cached_property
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
            "depth_sigma_mm": _r(self.depth_sigma_mm, 2),
            "radius_sigma_mm": _r(self.radius_sigma_mm, 1),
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
            float("nan") if d.get("depth_sigma_mm") is None else float(d["depth_sigma_mm"]),
            float("nan") if d.get("radius_sigma_mm") is None else float(d["radius_sigma_mm"]),
        )


def _r(x: float, nd: int):
    return None if not math.isfinite(x) else round(float(x), nd)


def same_run(a: Detection, b: Detection, tol_mm: float, tol_deg: float, min_overlap: float = 0.3) -> bool:
    """Two line detections are pieces of one straight run: parallel within ``tol_deg``, ``b``'s
    stretch beside ``a`` within ``tol_mm`` of ``a``'s line, and overlapping (or within
    ``tol_mm`` end to end) over at least ``min_overlap`` of the shorter one."""
    ua, ub = a.direction, b.direction
    if abs(float(ua @ ub)) < math.cos(math.radians(tol_deg)):
        return False
    la, lb = a.length_mm, b.length_mm
    rel = b.points_mm - a.points_mm[0]
    t = rel @ ua
    n = rel @ np.array([-ua[1], ua[0]])
    lo, hi = max(min(t), -tol_mm), min(max(t), la + tol_mm)
    if hi - lo < min_overlap * min(la, lb) - 1e-9 and hi - lo < 0:
        return False
    if hi < lo:
        return False
    mid = 0.5 * (lo + hi)
    # b's line at the overlap's middle, across a's line
    if abs(t[1] - t[0]) < 1e-9:
        across = float(abs(n).max())
    else:
        across = float(abs(n[0] + (n[1] - n[0]) * (mid - t[0]) / (t[1] - t[0])))
    return across <= tol_mm and (hi - lo) >= min(min_overlap * min(la, lb), tol_mm)


def absorb(a: Detection, b: Detection) -> Detection:
    """``a`` with its extent grown along its line to cover ``b``'s (``a``'s other estimates kept)."""
    from dataclasses import replace

    u = a.direction
    t = np.concatenate([(a.points_mm - a.points_mm[0]) @ u, (b.points_mm - a.points_mm[0]) @ u])
    return replace(a, points_mm=a.points_mm[0] + np.outer([t.min(), t.max()], u))


def merge_runs(lines: list[Detection], params: DetectParams) -> list[Detection]:
    """Line detections with the pieces of one run joined: strongest first, a weaker piece along
    a kept one (:func:`same_run`, within twice the line tolerance or the response's sigma) grows
    the kept one's extent (:func:`absorb`) and is dropped.  Pairs are screened at once by
    direction and by their boxes (grown by the tolerance), so only neighbours are compared."""
    if len(lines) < 2:
        return list(lines)
    order = sorted(range(len(lines)), key=lambda i: -lines[i].snr)
    ls = [lines[i] for i in order]
    tol_deg = 2 * params.angle_tol_deg / 3
    u = np.array([d.direction for d in ls])
    ends = np.array([d.points_mm for d in ls])  # (n, 2, 2)
    tol = np.maximum(params.line_tol_mm * 2.0, np.array([d.width_mm for d in ls]) / 2.3548)
    lo, hi = ends.min(axis=1) - tol[:, None], ends.max(axis=1) + tol[:, None]
    cand = np.abs(u @ u.T) >= math.cos(math.radians(tol_deg))
    cand &= np.all(lo[:, None, :] <= hi[None, :, :], axis=2) & np.all(
        lo[None, :, :] <= hi[:, None, :], axis=2
    )
    kept: list[Detection] = []
    members: list[list[int]] = []
    for j, d in enumerate(ls):
        for i, k in enumerate(kept):
            if not cand[j, members[i]].any():
                continue
            t = max(params.line_tol_mm * 2.0, max(k.width_mm, d.width_mm) / 2.3548)
            if same_run(k, d, t, tol_deg) or same_run(d, k, t, tol_deg):
                kept[i] = absorb(k, d)
                members[i].append(j)
                break
        else:
            kept.append(d)
            members.append([j])
    return kept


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
    return _radius_with_sigma(width_mm, depth_mm, beam)[0]


#: relative uncertainty of a scanner's beam model (a beam measured on one wall, used on another)
BEAM_MODEL_REL_SIGMA = 0.25


def _radius_with_sigma(
    width_mm: float, depth_mm: float, beam: tuple[float, float], width_sigma_mm: float = 0.0
) -> tuple[float, float]:
    """Radius from the FWHM (``sigma^2 = beam(depth)^2 + (r / 2)^2``) and its one-sigma
    uncertainty: the width's own spread and the beam model's (``BEAM_MODEL_REL_SIGMA``)
    propagated through ``r = 2 sqrt(sigma^2 - beam^2)``; the radius is clipped to 3..100 mm and
    its uncertainty to at most that range."""
    if not math.isfinite(depth_mm):
        return float("nan"), float("nan")
    sig = width_mm / 2.3548
    sig_beam = beam[0] + beam[1] * max(depth_mm, 0.0)
    r = 2.0 * math.sqrt(max(sig**2 - sig_beam**2, 0.0))
    rc = float(np.clip(r, 3.0, 100.0))
    ds = width_sigma_mm / 2.3548
    # dr/dsig = 4 sig / r, dr/dbeam = 4 beam / r (r floored at 3 mm where the width is all beam)
    r_eff = max(r, 3.0)
    sr = math.hypot(4 * sig / r_eff * ds, 4 * sig_beam / r_eff * BEAM_MODEL_REL_SIGMA * sig_beam)
    return rc, float(min(sr, 100.0))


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
