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

__all__ = ["DetectParams", "Detection", "polyline_distance", "sample_segment"]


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
