"""The IMU's rotation to the camera, its clock offset and its gyro bias, from ordinary motion.

A gyroscope on the rig measures the rig's angular velocity in its own frame; the camera sees the
same rotation as the change of its pose between frames.  Pairing the two over a few seconds of
hand-held motion gives:

* ``imu_from_camera3d`` (3x3): the rotation taking camera-frame vectors to IMU-frame vectors, by
  Kabsch/Procrustes on the paired angular-velocity vectors (with the gyro bias as the fit's
  translation: ``gyro = imu_from_camera3d @ omega_camera + bias``);
* ``time_offset_s``: the sensor clock minus the camera clock, i.e. a gyro sample stamped ``t``
  was measured at camera time ``t - time_offset_s``: a cross-correlation of the rate magnitudes
  (which do not depend on the rotation) on a 1 ms grid, refined by golden-section search on the
  fit's residual;
* ``gyro_bias_rad_s`` (3,) in the IMU frame, and the residual (rad/s RMS).

Visual rates (:func:`visual_rates`) are body rates in the camera frame, rad/s, from consecutive
poses: the rotation vector of ``R_k^T R_{k+1}`` over ``dt`` (``R`` = ``wall3d_from_camera3d``'s
rotation), which is what a gyro on the camera would read on average over the interval; the gyro
is compared with them averaged over the same interval (not sampled at its middle), so tremor
faster than the frame rate does not bias the fit.

Conventions: times in s (host monotonic), rates in rad/s, vectors stacked as rows ``(N, 3)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

__all__ = [
    "ImuAlignment",
    "estimate_alignment",
    "visual_rates",
    "rotvec_from_matrix",
    "matrix_from_rotvec",
    "gyro_interval_means",
]

# a rotation axis the motion must cover, with what to do to cover it (camera frame: x right,
# y down, z forward)
_AXIS_HINTS = (
    "tilt up and down too (rotate about the horizontal axis)",
    "pan left and right too (rotate about the vertical axis)",
    "roll the rig about its optical axis too",
)
MIN_RATE_STD_RAD_S = math.radians(0.5)  # rate std about an axis below which it counts as unmoved
MAX_ROTATION_SPREAD_DEG = 0.7  # converged when fits to the two halves agree this well (the whole
# data's estimate is then about twice as good: each half has twice its variance)
MAX_OFFSET_S = 0.2  # the time offset searched: +-200 ms


def rotvec_from_matrix(r: np.ndarray) -> np.ndarray:
    """Rotation vectors ``(..., 3)`` (rad) of rotation matrices ``(..., 3, 3)``."""
    r = np.asarray(r, dtype=np.float64)
    if r.shape[-2:] != (3, 3):
        raise ValueError(f"rotations must have shape (..., 3, 3), got {r.shape}")
    cos = np.clip((np.trace(r, axis1=-2, axis2=-1) - 1.0) / 2.0, -1.0, 1.0)
    angle = np.arccos(cos)
    v = np.stack([r[..., 2, 1] - r[..., 1, 2], r[..., 0, 2] - r[..., 2, 0], r[..., 1, 0] - r[..., 0, 1]], -1)
    sin = np.sin(angle)
    small = sin < 1e-8
    scale = np.where(small, 0.5, angle / (2.0 * np.where(small, 1.0, sin)))
    out = v * scale[..., None]
    big = small & (angle > 1.0)  # angle ~ pi: axis from the symmetric part
    if np.any(big):
        for idx in zip(*np.nonzero(np.atleast_1d(big)), strict=False):
            m = r[idx] if r.ndim > 2 else r
            w, vecs = np.linalg.eigh((m + m.T) / 2.0)
            axis = vecs[:, np.argmax(w)]
            if r.ndim > 2:
                out[idx] = axis * math.pi
            else:
                out = axis * math.pi
    return out


def matrix_from_rotvec(v: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` of rotation vectors ``(..., 3)`` (rad), by Rodrigues."""
    v = np.asarray(v, dtype=np.float64)
    if v.shape[-1:] != (3,):
        raise ValueError(f"rotation vectors must have shape (..., 3), got {v.shape}")
    angle = np.linalg.norm(v, axis=-1)
    safe = np.where(angle < 1e-12, 1.0, angle)
    k = v / safe[..., None]
    kx = np.zeros(v.shape[:-1] + (3, 3))
    kx[..., 0, 1], kx[..., 0, 2] = -k[..., 2], k[..., 1]
    kx[..., 1, 0], kx[..., 1, 2] = k[..., 2], -k[..., 0]
    kx[..., 2, 0], kx[..., 2, 1] = -k[..., 1], k[..., 0]
    s = np.sin(angle)[..., None, None]
    c = (1.0 - np.cos(angle))[..., None, None]
    return np.eye(3) + s * kx + c * (kx @ kx)


def visual_rates(t_s, wall3d_from_camera3d, stride: int = 1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Body rates of the camera between poses ``stride`` frames apart.

    A longer stride divides the pose noise by a longer interval: at 30 fps, ``stride=3`` (100 ms)
    still follows hand-held aim changes, with a third of the rate noise.

    Args:
        t_s: ``(N,)`` capture times, s, increasing.
        wall3d_from_camera3d: ``(N, 4, 4)`` or ``(N, 3, 3)`` camera poses.
        stride: pair pose ``k`` with pose ``k + stride``.

    Returns:
        ``(t0_s (N-s,), t1_s (N-s,), omega_rad_s (N-s, 3))``: each interval's ends and the mean
        angular velocity over it in the camera frame (rotation vector of ``R_k^T R_{k+s}`` / dt).
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    m = np.asarray(wall3d_from_camera3d, dtype=np.float64)
    if m.ndim != 3 or m.shape[1:] not in ((4, 4), (3, 3)) or len(m) != len(t):
        raise ValueError(f"poses must have shape (N, 4, 4) or (N, 3, 3) with N = {len(t)}, got {m.shape}")
    s = int(stride)
    if s < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    r = m[:, :3, :3]
    if np.any(~(np.diff(t) > 0)):
        raise ValueError("pose times must increase")
    dt = t[s:] - t[:-s]
    rel = np.swapaxes(r[:-s], 1, 2) @ r[s:]
    return t[:-s], t[s:], rotvec_from_matrix(rel) / dt[:, None]


def gyro_interval_means(t_s: np.ndarray, gyro: np.ndarray, t0_s: np.ndarray, t1_s: np.ndarray) -> np.ndarray:
    """Mean of the gyro ``(M, 3)`` (piecewise linear between samples ``t_s (M,)``) over each interval
    ``[t0, t1]`` ``(N,)``; NaN rows where an interval is not fully covered by samples."""
    t = np.asarray(t_s, dtype=np.float64)
    g = np.asarray(gyro, dtype=np.float64)
    # cumulative integral at the samples (trapezoid), then linear-in-rate interpolation of it
    cum = np.zeros_like(g)
    cum[1:] = np.cumsum(0.5 * (g[1:] + g[:-1]) * np.diff(t)[:, None], axis=0)

    def integral(tq):
        i = np.clip(np.searchsorted(t, tq, side="right") - 1, 0, len(t) - 2)
        h = (tq - t[i])[:, None]
        span = (t[i + 1] - t[i])[:, None]
        slope = (g[i + 1] - g[i]) / span
        return cum[i] + g[i] * h + 0.5 * slope * h * h

    out = (integral(t1_s) - integral(t0_s)) / (t1_s - t0_s)[:, None]
    out[(t0_s < t[0]) | (t1_s > t[-1])] = np.nan
    return out


@dataclass
class ImuAlignment:
    """An estimated alignment (see the module docstring); ``converged`` says whether to trust it."""

    imu_from_camera3d: np.ndarray = field(default_factory=lambda: np.eye(3))
    time_offset_s: float = 0.0
    gyro_bias_rad_s: np.ndarray = field(default_factory=lambda: np.zeros(3))
    residual_rad_s: float = math.inf
    converged: bool = False
    missing: str | None = "no motion yet"
    pairs: int = 0
    correlation: float = 0.0
    rotation_spread_deg: float = math.inf

    def camera_rates(self, gyro_rad_s: np.ndarray) -> np.ndarray:
        """Gyro rows ``(N, 3)`` (IMU frame) as bias-corrected camera-frame rates ``(N, 3)``."""
        return (np.asarray(gyro_rad_s, dtype=np.float64) - self.gyro_bias_rad_s) @ self.imu_from_camera3d


def _kabsch(cam: np.ndarray, imu: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
    """``(imu_from_camera, bias, rms)`` minimising ``|imu - (R cam + b)|``."""
    mc, mi = cam.mean(axis=0), imu.mean(axis=0)
    h = (cam - mc).T @ (imu - mi)
    u, _, vt = np.linalg.svd(h)
    d = np.sign(np.linalg.det(vt.T @ u.T)) or 1.0
    r = vt.T @ np.diag([1.0, 1.0, d]) @ u.T
    b = mi - r @ mc
    res = imu - (cam @ r.T + b)
    return r, b, float(np.sqrt(np.mean(np.sum(res * res, axis=1))))


def _golden(f, lo: float, hi: float, tol: float = 1e-5) -> float:
    g = (math.sqrt(5.0) - 1.0) / 2.0
    a, b = lo, hi
    c, d = b - g * (b - a), a + g * (b - a)
    fc, fd = f(c), f(d)
    while b - a > tol:
        if fc < fd:
            b, d, fd = d, c, fc
            c = b - g * (b - a)
            fc = f(c)
        else:
            a, c, fc = c, d, fd
            d = a + g * (b - a)
            fd = f(d)
    return (a + b) / 2.0


def estimate_alignment(
    t0_s,
    t1_s,
    omega_camera_rad_s,
    gyro_t_s,
    gyro_rad_s,
    max_offset_s: float = MAX_OFFSET_S,
    offset_guess_s: float = 0.0,
    min_rate_std_rad_s: float = MIN_RATE_STD_RAD_S,
    max_rotation_spread_deg: float = MAX_ROTATION_SPREAD_DEG,
) -> ImuAlignment:
    """Estimate the alignment from visual rates (:func:`visual_rates`) and gyro samples.

    Args:
        t0_s, t1_s: ``(N,)`` the visual intervals (s, camera clock).
        omega_camera_rad_s: ``(N, 3)`` visual body rates (camera frame); rows with NaN are ignored.
        gyro_t_s: ``(M,)`` gyro sample times (s, sensor clock as reported), increasing.
        gyro_rad_s: ``(M, 3)`` gyro samples (IMU frame).
        max_offset_s, offset_guess_s: the offset is searched in ``offset_guess_s +- max_offset_s``
            (a narrow search around the last estimate is cheap: ~40 ms for 20 s at 1 kHz).
        min_rate_std_rad_s: each rotation axis needs this much rate variation to be observed.
        max_rotation_spread_deg: converged only when the rotations fitted to the first and the
            second half of the data differ by less than this.

    Returns:
        An :class:`ImuAlignment`; ``converged`` is false (with ``missing`` saying what motion is
        lacking) when the motion does not span all three axes or the rates do not correlate.
    """
    t0 = np.asarray(t0_s, dtype=np.float64).reshape(-1)
    t1 = np.asarray(t1_s, dtype=np.float64).reshape(-1)
    cam = np.asarray(omega_camera_rad_s, dtype=np.float64)
    gt = np.asarray(gyro_t_s, dtype=np.float64).reshape(-1)
    g = np.asarray(gyro_rad_s, dtype=np.float64)
    if cam.ndim != 2 or cam.shape[1] != 3 or len(cam) != len(t0) or len(t1) != len(t0):
        raise ValueError(f"omega_camera_rad_s must have shape (N, 3) with N = {len(t0)}, got {cam.shape}")
    if g.ndim != 2 or g.shape[1] != 3 or len(g) != len(gt):
        raise ValueError(f"gyro_rad_s must have shape (M, 3) with M = {len(gt)}, got {g.shape}")
    ok = np.all(np.isfinite(cam), axis=1) & np.isfinite(t0) & np.isfinite(t1) & (t1 > t0)
    t0, t1, cam = t0[ok], t1[ok], cam[ok]
    gok = np.all(np.isfinite(g), axis=1) & np.isfinite(gt)
    gt, g = gt[gok], g[gok]
    if len(gt) > 1 and np.any(np.diff(gt) <= 0):
        raise ValueError("gyro sample times must increase")
    result = ImuAlignment()
    if len(cam) < 10 or len(gt) < 10:
        result.missing = "not enough data yet (a few seconds of motion are needed)"
        return result

    def means(offset):  # gyro averaged over the visual intervals shifted onto the sensor clock
        return gyro_interval_means(gt, g, t0 + offset, t1 + offset)

    # 1. coarse offset: correlation of rate magnitudes (independent of the rotation) on a 1 ms grid
    cam_mag = np.linalg.norm(cam, axis=1)
    best, best_off = -math.inf, 0.0
    for off in offset_guess_s + np.arange(-max_offset_s, max_offset_s + 1e-9, 0.001):
        mag = np.linalg.norm(means(off), axis=1)
        use = np.isfinite(mag)
        if use.sum() < max(10, len(cam) // 2):
            continue
        a, b = cam_mag[use] - cam_mag[use].mean(), mag[use] - mag[use].mean()
        den = math.sqrt(float(a @ a) * float(b @ b))
        c = float(a @ b) / den if den > 0 else -math.inf
        if c > best:
            best, best_off = c, float(off)
    result.correlation = best if math.isfinite(best) else 0.0
    if not math.isfinite(best):
        result.missing = "the gyro and the camera do not overlap in time (check the sensor's clock)"
        return result

    # 2. fine offset: the rigid fit's residual around the peak, by golden-section search
    def residual(off):
        gm = means(off)
        use = np.all(np.isfinite(gm), axis=1)
        if use.sum() < 10:
            return math.inf
        return _kabsch(cam[use], gm[use])[2]

    off = _golden(residual, best_off - 0.002, best_off + 0.002)
    gm = means(off)
    use = np.all(np.isfinite(gm), axis=1)
    r, b, res = _kabsch(cam[use], gm[use])
    # a wrong vision pose makes two wrong rates: leave out pairs far off the fit, fit again
    err = np.linalg.norm(gm - (cam @ r.T + b), axis=1)
    inlier = use & ~(err > 4.0 * np.median(err[use]) + 1e-9)
    if inlier.sum() >= max(10, use.sum() // 2) and inlier.sum() < use.sum():
        use = inlier
        r, b, res = _kabsch(cam[use], gm[use])
    result.imu_from_camera3d, result.gyro_bias_rad_s, result.residual_rad_s = r, b, res
    result.time_offset_s, result.pairs = float(off), int(use.sum())

    # 3. observability.  A small rotation error dtheta changes the fit by dtheta x omega: two axes
    # of varied rotation determine the rotation (the weakest direction is about the dominant rate
    # axis, with information ~ the sum of the two smaller rate variances).  The rotation's
    # uncertainty is taken from the data, as the angle between fits to its two halves (noise in
    # overlapping intervals largely cancels, so a formula from the residual is far too pessimistic).
    centred = cam[use] - cam[use].mean(axis=0)
    lam, vecs = np.linalg.eigh(centred.T @ centred / len(centred))  # ascending rate variances
    std = np.sqrt(np.maximum(lam, 0.0))
    half = len(centred) // 2
    idx = np.nonzero(use)[0]
    r_a = _kabsch(cam[idx[:half]], gm[idx[:half]])[0]
    r_b = _kabsch(cam[idx[half:]], gm[idx[half:]])[0]
    result.rotation_spread_deg = math.degrees(float(np.linalg.norm(rotvec_from_matrix(r_a.T @ r_b))))
    if result.correlation < 0.5 or res > 0.5 * math.sqrt(float(np.mean(np.sum(centred**2, axis=1)))):
        result.missing = "the gyro does not follow the camera's rotation (wrong sensor or bad timestamps)"
        return result
    # an axis counts as moved when its rate varies clearly more than the fit's noise
    moved = max(min_rate_std_rad_s, 2.0 * res / math.sqrt(3.0))
    if std[1] < moved:
        weak = [i for i in range(2) if std[i] < moved]
        result.missing = " and ".join(_AXIS_HINTS[int(np.argmax(np.abs(vecs[:, i])))] for i in weak)
        return result
    if result.rotation_spread_deg > max_rotation_spread_deg:
        result.missing = "keep moving the rig a little longer (the estimate is not stable yet)"
        return result
    result.converged, result.missing = True, None
    return result
