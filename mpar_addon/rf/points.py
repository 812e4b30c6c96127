"""The RF detector's point stage: compact targets at the blob candidates, away from the lines.

Step 5 of :mod:`mpar_addon.rf.detect`: each candidate peak is refined to sub-pixel by one Newton
step, kept if it is clear of the lines and of stronger targets, and given a width, depth and
radius from the beam model.  Returns :class:`~mpar_addon.rf.detections.Detection` in wall mm.
"""

from __future__ import annotations

import math

import numpy as np

from ..geometry import apply_homography
from .detections import Detection, _radius_with_sigma, _true_sigma, polyline_distance

__all__ = []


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
            # narrower than half the beam at its depth (a beam half the spec's is the narrowest
            # expected): a spike's residue, not a target
            if sig_px * s_mm < params.point_beam_ratio * (beam[0] + beam[1] * max(d_est, 0.0)):
                continue
        else:
            d_est = (sig_px * s_mm - beam[0]) / max(beam[1], 1e-9)
            d_est, src = float(np.clip(d_est, params.depth_min_mm, params.depth_max_mm)), "width"
        conf = float(np.clip(1.0 - math.exp(-(snr - params.point_snr + 1.0) / 4.0), 0.0, 1.0))
        width = 2.3548 * sig_px * s_mm
        radius, radius_sigma = _radius_with_sigma(width, d_est, beam)
        depth_sigma = params.depth_step_mm if src == "sensor" else 15.0
        pts.append(
            Detection(
                "point",
                p_mm,
                d_est,
                conf,
                snr,
                width,
                src,
                f"P{len(pts) + 1}",
                radius,
                depth_sigma,
                radius_sigma,
            )
        )
    return pts
