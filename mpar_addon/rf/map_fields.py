"""The RF detector's per-pixel stage: clutter removal, smoothing, the Hessian, ridge and blob candidates.

Steps 2 and 3 of :mod:`mpar_addon.rf.detect`: the slowly varying wall clutter is removed
(normalised Gaussian background), the response smoothed as a normalised convolution, and its
Hessian taken; ridge pixels (strong curvature across, weak along) are refined to sub-pixel by
Steger's method, blob pixels (both curvatures alike) become point-target candidates.  Arrays are
``(H, W)`` float32 on the detector's working grid; thresholds are in units of the robust (MAD)
noise.
"""

from __future__ import annotations

import cv2
import numpy as np

from .detections import DetectParams

__all__ = []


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


_FIELDS = ("r", "inner", "core", "gx", "gy", "hxx", "hxy", "hyy", "lam_lo", "lam_hi", "depth", "depth_w")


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
    # point targets further in: at the rim of the sweep a pixel has had the fewest looks, and the
    # arena's edge sees it (its noise is the highest there; a spike stays a blob)
    core = cv2.erode(inner.astype(np.uint8), np.ones((3, 3), np.uint8), iterations=_rim_px(params, s_mm)) > 0
    gx, gy, hxx, hxy, hyy, lam_lo, lam_hi = _hessian(r)
    shape = v.shape
    return {
        "r": r, "inner": inner, "core": core, "gx": gx, "gy": gy, "hxx": hxx, "hxy": hxy, "hyy": hyy,
        "lam_lo": lam_lo, "lam_hi": lam_hi,
        "depth": depth if depth is not None else np.full(shape, np.nan, np.float32),
        "depth_w": depth_w if depth_w is not None else np.zeros(shape, np.float32),
    }  # fmt: skip


NOISE_TILE_PX = 32


def _rim_px(params: DetectParams, s_mm: float) -> int:
    """Pixels between the sweep's rim and the point targets (``params.point_rim_mm``)."""
    return max(1, int(round(params.point_rim_mm / s_mm)))


def _noise(F: dict, origin: tuple[int, int] = (0, 0)) -> tuple[float, float]:
    """Robust noise of the response and of its across-ridge curvature: the median over tiles
    (``NOISE_TILE_PX`` square, on the grid of absolute pixel ``origin + index``) of each tile's
    MAD over its inner pixels (:func:`_tile_noise`), so that a tile full of pipes moves it little;
    with under three such tiles, the MAD over all inner pixels."""
    tiles = _tile_noise(F, origin)
    if len(tiles) >= 3:
        v = np.array(list(tiles.values()))
        return float(np.median(v[:, 0])), float(np.median(v[:, 1]))
    inner = F["inner"]
    if inner.sum() < 16:
        return float("nan"), float("nan")
    return _mad_sigma(F["r"][inner]), _mad_sigma(F["lam_lo"][inner])


def _tile_noise(F: dict, origin=(0, 0), box=None, min_px: int = NOISE_TILE_PX**2 // 4) -> dict:
    """``{(tile row, tile column): (response MAD, curvature MAD)}`` of the tiles lying wholly in
    the window (``box`` = ``(x0, y0, x1, y1)`` px of ``F``, default all) with at least ``min_px``
    inner pixels; tiles are on the absolute grid (``origin`` = ``F``'s pixel (0, 0))."""
    t = NOISE_TILE_PX
    h, w = F["r"].shape
    ox, oy = origin
    x0, y0, x1, y1 = box if box is not None else (0, 0, w, h)
    out = {}
    for ty in range(-(-(oy + y0) // t), (oy + y1) // t):
        for tx in range(-(-(ox + x0) // t), (ox + x1) // t):
            sl = (slice(ty * t - oy, (ty + 1) * t - oy), slice(tx * t - ox, (tx + 1) * t - ox))
            m = F["inner"][sl]
            if np.count_nonzero(m) >= min_px:
                out[(ty, tx)] = (_mad_sigma(F["r"][sl][m], 256), _mad_sigma(F["lam_lo"][sl][m], 256))
    return out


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
    peak = F["core"] & (r >= dil) & (r > 0) & (-lam_hi / sigma_c > params.point_snr)
    out["peak"] = peak & (
        lam_hi <= params.point_isotropy * lam_lo
    )  # both curvatures alike (lam_lo <= lam_hi < 0)
    return out
