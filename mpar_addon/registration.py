"""Tag detection in camera frames, sub-pixel corners, and robust plane homographies.

Detection uses OpenCV's aruco module with the AprilTag 36h11 dictionary; corners are then
re-measured by :func:`refine_corners`: the four outer edges of each tag's black square are
sampled across, in *linear* light (the frame's gamma undone), the edge position along each
profile found by the area method (a blurred step's integral locates its edge without bias for a
symmetric blur), a straight line fitted per edge, and the corners taken as the lines'
intersections.  A thresholding detector puts the corners of a dark square on a gamma-encoded,
blurred image a few tenths of a pixel inward; this does not.  Where the paper is brighter than
the camera's full scale, the white half of each blurred edge is cut off and the area method too
would put the edge inward; such edges are located by fitting the clipped blurred step instead
(:func:`_refine_clipped`).

:func:`fit_homography_robust` estimates ``dst_from_src`` from per-tag groups of 4 corners and
drops whole tags that disagree (a misdecoded or moved tag), so one bad tag never drags the pose.
With the camera's intrinsics, :func:`estimate_camera_from_wall` constrains the homography to a
rigid pose of the plane (6 instead of 8 degrees of freedom), which extrapolates better beyond
the visible tags.

Conventions: :mod:`mpar_addon.geometry` (OpenCV pixels, ``dst_from_src``, H[2,2] = 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

from .errors import GeometryError
from .geometry import apply_homography, estimate_homography, from_cv_points, to_cv_points
from .rig import Intrinsics, plane_homography, pose_from_homography, rigid
from .tags import TagLayout, aruco_dictionary

# ---------------------------------------------------------------------------------------------
# Detection


@dataclass
class Detections:
    """Tags found in one frame: ``ids`` ``(N,)`` int and ``corners`` ``(N, 4, 2)`` float64 pixels."""

    ids: np.ndarray
    corners: np.ndarray

    @classmethod
    def empty(cls) -> Detections:
        return cls(np.zeros(0, int), np.zeros((0, 4, 2)))

    def __len__(self) -> int:
        return int(self.ids.shape[0])

    def subset(self, mask: np.ndarray) -> Detections:
        return Detections(self.ids[mask], self.corners[mask])

    def by_id(self) -> dict[int, np.ndarray]:
        return {int(i): c for i, c in zip(self.ids, self.corners, strict=True)}


def linear_lut(gamma: float) -> np.ndarray:
    """1x256 float32 table: 8-bit encoded value -> linear light in 0..1."""
    return ((np.arange(256, dtype=np.float64) / 255.0) ** float(gamma)).astype(np.float32).reshape(1, 256)


class TagDetector:
    """Finds tag36h11 tags in grey frames and measures their corners to a few hundredths of a pixel.

    Args:
        gamma: the camera's encoding gamma (2.2 for sRGB-like cameras, 1.0 for linear ones).
        refine: ``"edges"`` (this module's line-fit refinement), ``"subpix"`` (OpenCV's
            ``cornerSubPix``, the plain method) or ``"none"``.
        fast: use aruco's ArUco3 detection (several times faster, may miss tags smaller than
            ``min_marker_ratio`` of the frame).
    """

    def __init__(
        self, gamma: float = 2.2, refine: str = "edges", fast: bool = False, min_marker_ratio: float = 0.02
    ):
        if refine not in ("edges", "subpix", "none"):
            raise ValueError(f"refine must be 'edges', 'subpix' or 'none', got {refine!r}")
        params = cv2.aruco.DetectorParameters()
        params.cornerRefinementMethod = (
            cv2.aruco.CORNER_REFINE_SUBPIX if refine == "subpix" else cv2.aruco.CORNER_REFINE_NONE
        )
        if fast:
            params.useAruco3Detection = True
            params.minMarkerLengthRatioOriginalImg = float(min_marker_ratio)
        self._detector = cv2.aruco.ArucoDetector(aruco_dictionary(), params)
        self.refine = refine
        self.lut = linear_lut(gamma)

    def detect(self, gray: np.ndarray) -> Detections:
        """Detect and refine.  ``gray``: ``(H, W)`` uint8."""
        check_gray(gray)
        corners, ids, _ = self._detector.detectMarkers(gray)
        if ids is None or len(ids) == 0:
            return Detections.empty()
        dets = Detections(
            ids.reshape(-1).astype(int), np.stack([c.reshape(4, 2) for c in corners]).astype(np.float64)
        )
        if self.refine == "edges":
            dets = Detections(dets.ids, refine_corners(self.linearize(gray), dets.corners))
        return dets

    def linearize(self, gray: np.ndarray) -> np.ndarray:
        return cv2.LUT(gray, self.lut)


def check_gray(gray: np.ndarray) -> None:
    if not isinstance(gray, np.ndarray) or gray.ndim != 2 or gray.dtype != np.uint8 or gray.size == 0:
        shape = getattr(gray, "shape", None)
        dtype = getattr(gray, "dtype", type(gray).__name__)
        raise GeometryError(f"frame must be a non-empty (H, W) uint8 grey image, got {shape} {dtype}")


# ---------------------------------------------------------------------------------------------
# Corner refinement

_M = 10  # samples along each edge
_P = 15  # samples across each edge
REACH_IN = 0.6
REACH_OUT = 0.6


def refine_corners(
    linear: np.ndarray,
    corners: np.ndarray,
    iterations: int = 3,
    max_shift_px: float = 3.0,
    return_ok: bool = False,
    coarse_first: bool = True,
    settle_px: float = 0.0,
    clipped: bool | np.ndarray = True,
    print_contrast: float = 17.0,
):
    """Re-measure dark squares' corners by fitting lines to their four outer edges.

    Args:
        linear: ``(H, W)`` float32 frame in linear light (see :meth:`TagDetector.linearize`).
        corners: ``(N, 4, 2)`` float64 initial corners in OpenCV order, within ~1 px.
        iterations: passes (each re-samples around the previous estimate).
        max_shift_px: a corner that would move further than this keeps its initial value.
        coarse_first: the first pass uses the wide window (for a detector's corners, ~2 px off);
            ``False`` when the initial corners are already close (tracking predictions).
        settle_px: after the first pass, only quads whose corners still moved more than this are
            measured again (0: every quad every pass).
        clipped: re-measure the edges whose white side is clipped at full scale by the clipped
            blurred-step fit (:func:`_refine_clipped`); the area method puts them inward.  An
            ``(N,)`` bool mask applies it to those quads only: printed tags, whose contrast is
            ``print_contrast``, not projected markers, whose contrast is the projector's and
            the room's.
        print_contrast: the tags' paper-white over ink-black reflectance, which sets the height
            of a clipped edge's unclipped step (laser or inkjet black on white paper: 15-25;
            measure it on an unclipped frame of the printed tags where it matters).

    Returns:
        ``(N, 4, 2)`` float64 refined corners (and with ``return_ok`` an ``(N, 4)`` bool mask of
        the corners that were really re-measured; the others keep their input value).
    """
    c0 = np.asarray(corners, dtype=np.float64)
    if c0.ndim != 3 or c0.shape[1:] != (4, 2):
        raise GeometryError(f"corners must have shape (N, 4, 2), got {c0.shape}")
    if c0.shape[0] == 0:
        return (c0.copy(), np.zeros((0, 4), bool)) if return_ok else c0.copy()
    cur = c0.copy()
    ok_all = np.zeros(c0.shape[:2], bool)
    active = np.arange(c0.shape[0])
    for k in range(iterations):
        nxt, ok = _refine_once(linear, cur[active], coarse=(k == 0 and coarse_first))
        ok &= np.all(np.isfinite(nxt), axis=2)
        moved = np.max(np.linalg.norm(nxt - cur[active], axis=2), axis=1)
        cur[active] = np.where(ok[..., None], nxt, cur[active])
        ok_all[active] = ok
        if settle_px > 0 and k + 1 < iterations:
            active = active[~(moved <= settle_px)]
            if len(active) == 0:
                break
    # A corner that wandered off, or whose edges could not be measured in the last pass, keeps
    # the detector's value.
    keep = ok_all & (np.linalg.norm(cur - c0, axis=2) <= max_shift_px)
    cur = np.where(keep[..., None], cur, c0)
    # after the check: a detector's corners on a clipped tag are as far inward as the area
    # method's, and the clipped fit's own shift is bounded by its own checks
    whole = keep.all(axis=1) & np.asarray(clipped, bool)
    if whole.any():
        cur[whole] = _refine_clipped(linear, cur[whole], print_contrast)
    return (cur, keep) if return_ok else cur


_T = np.linspace(0.12, 0.88, _M)
_S = np.linspace(0.0, 1.0, _P)
_NEXT = np.array([1, 2, 3, 0])
_PREV = np.array([3, 0, 1, 2])


def _refine_once(
    linear: np.ndarray, corners: np.ndarray, coarse: bool = False
) -> tuple[np.ndarray, np.ndarray]:
    """One pass: sample across the four edges, locate each edge, fit lines, intersect.

    ``coarse`` (the first pass, from a detector's corners that may be ~2 px off) uses a wide
    window and the centroid of the rising gradient, which a neighbouring data cell cannot pull;
    later passes use a narrow window and the unbiased area method.

    All per-sample work is done on ``(N, 4, M, P)`` float32 arrays in as few numpy calls as
    possible (the session tracks ~40 quads per frame with two passes).
    """
    start = corners  # (N, 4, 2): edge k runs from corner k to corner k+1
    edge = corners[:, _NEXT] - start
    length = np.sqrt(edge[..., 0] ** 2 + edge[..., 1] ** 2)  # (N, 4)
    d = edge / np.maximum(length, 1e-9)[..., None]
    nx, ny = d[..., 1], -d[..., 0]
    # outward: away from the quad's centre
    out = start + 0.5 * edge - corners.mean(axis=1, keepdims=True)
    sign = np.where(nx * out[..., 0] + ny * out[..., 1] < 0, -1.0, 1.0)
    nx, ny = nx * sign, ny * sign

    cell = length / 8.0  # the black square is 8 cells across
    # Inside, stay within the 1-cell black border; outside, the quiet zone (>= 1 cell) and the
    # white around it.  The window must hold the whole blurred transition (~ +-2 px).
    if coarse:
        reach_in = np.clip(1.2 * cell, 1.5, 4.0)
        reach_out = np.clip(1.2 * cell, 2.0, 4.0)
    else:
        reach_in = np.clip(REACH_IN * cell, 1.2, 3.0)
        reach_out = np.clip(REACH_OUT * cell, 2.0, 3.5)
    span = reach_in + reach_out
    bx = start[..., 0, None] + _T * edge[..., 0, None]  # (N, 4, M)
    by = start[..., 1, None] + _T * edge[..., 1, None]
    offs = (_S * span[..., None] - reach_in[..., None]).astype(np.float32)  # (N, 4, P)
    mx = bx.astype(np.float32)[..., None] + offs[:, :, None, :] * nx.astype(np.float32)[..., None, None]
    my = by.astype(np.float32)[..., None] + offs[:, :, None, :] * ny.astype(np.float32)[..., None, None]
    n = corners.shape[0]
    vals = cv2.remap(
        linear, mx.reshape(-1, _P), my.reshape(-1, _P), cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE
    ).reshape(n, 4, _M, _P)
    lo = 0.5 * (vals[..., 0] + vals[..., 1])  # (N, 4, M)
    hi = 0.5 * (vals[..., -1] + vals[..., -2])
    contrast = hi - lo
    valid = contrast > 0.15 * np.maximum(hi, 1e-6)
    if coarse:
        grad = np.diff(vals, axis=-1)
        grad[grad <= 0.1 * grad.max(axis=-1, keepdims=True)] = 0.0
        mids = 0.5 * (offs[..., 1:] + offs[..., :-1])  # (N, 4, P-1)
        grad = _nearest_rise(grad, mids)
        pos = np.einsum("nkmp,nkp->nkm", grad, mids) / np.maximum(grad.sum(-1), 1e-12)
    else:
        c = np.where(np.abs(contrast) < 1e-9, 1e-9, contrast)
        f = np.clip((vals - lo[..., None]) / c[..., None], -0.5, 1.5)
        step = span / (_P - 1)  # (N, 4)
        integral = (f.sum(axis=-1) - 0.5 * (f[..., 0] + f[..., -1])) * step[..., None]  # trapezoid
        pos = reach_out[..., None] - integral  # edge offset from the base point along the outward normal
    pos = pos.astype(np.float64)
    valid &= (pos > -0.8 * reach_in[..., None]) & (pos < 0.8 * reach_out[..., None])
    ex = bx + pos * nx[..., None]  # (N, 4, M) edge points
    ey = by + pos * ny[..., None]

    # total least squares line per edge, with one pass of outlier rejection
    p0x, p0y, ux, uy = _fit_lines_xy(ex, ey, valid)
    resid = np.abs((ex - p0x[..., None]) * uy[..., None] - (ey - p0y[..., None]) * ux[..., None])
    k = valid.sum(axis=-1)
    srt = np.sort(np.where(valid, resid, np.inf), axis=-1)
    med = np.take_along_axis(srt, np.maximum((k - 1) // 2, 0)[..., None], axis=-1)
    med = np.where(np.isfinite(med), med, 0.0)
    valid &= ~(resid > np.maximum(4.0 * med, 0.15))
    p0x, p0y, ux, uy = _fit_lines_xy(ex, ey, valid)
    ok_edge = valid.sum(axis=-1) >= 4

    # corner k = intersection of edge k-1 and edge k
    pax, pay, uax, uay = p0x[:, _PREV], p0y[:, _PREV], ux[:, _PREV], uy[:, _PREV]
    cross = uax * uy - uay * ux
    dx, dy = p0x - pax, p0y - pay
    with np.errstate(divide="ignore", invalid="ignore"):
        lam = (dx * uy - dy * ux) / cross
        out = np.stack([pax + lam * uax, pay + lam * uay], axis=-1)
    ok = ok_edge & ok_edge[:, _PREV] & (np.abs(cross) > 0.2)
    return out, ok


def _nearest_rise(grad: np.ndarray, mids: np.ndarray) -> np.ndarray:
    """Keep, in each profile's gradient ``(N, 4, M, P-1)`` (>= 0), only the rise nearest the
    current edge estimate (offset 0; ``mids`` ``(N, 4, P-1)`` the gradient samples' offsets).

    Past a tag's quiet zone there may be another rise (a cube's or a frame's edge, a shadow's,
    brighter paper): the centroid of all of them would pull the edge outwards.  A rise is a run
    of positive gradient; it counts when its peak is at least a third of the profile's largest.
    """
    g = grad
    pad = np.pad(g, [(0, 0)] * 3 + [(1, 1)])
    peak = (g > 0) & (g >= pad[..., :-2]) & (g >= pad[..., 2:]) & (g >= g.max(axis=-1, keepdims=True) / 3.0)
    dist = np.where(peak, np.abs(mids)[:, :, None, :], np.inf)
    best = np.argmin(dist, axis=-1)[..., None]  # (N, 4, M, 1)
    run = np.cumsum(g <= 0, axis=-1)  # samples of one run of positive gradient share a value
    lobe = (g > 0) & (run == np.take_along_axis(run, best, axis=-1))
    return np.where(lobe, g, 0.0)


# Clipped edges.  Where the paper is brighter than the camera's full scale, the blurred step
# from ink to paper is cut off at full scale: the area method (and any threshold) then sees a
# narrower, earlier rise and puts the edge up to ~1 px inward, so a tag's corners move 1-2 px.
# The edge is still where the *unclipped* blurred step crosses half-way from ink to paper; the
# part of the rise below full scale, with the step's height known from the ink's level times the
# print's contrast, fixes it.

#: Linear value of the camera's full scale (8-bit 255 through :func:`linear_lut`).
FULL_SCALE = 1.0 - 1e-4
#: An edge is clipped when at least this share of the pixels 1.5-3 px outside it is at full scale.
CLIP_SHARE = 0.3
#: The clipped fit needs this many pixels of clean black inside the edge: cells narrower than
#: this across the edge (small or oblique tags) keep the area method's edge.
CLIP_MIN_CELL_PX = 3.5
_CLIP_SIGMAS = (0.55, 0.75, 1.0, 1.35, 1.8)  # blur candidates, px (with the pixel's box)
_CLIP_OFFS = np.arange(-3.0, 3.0 + 1e-9, 0.5)  # samples from the current edge, outward, px
_CLIP_COARSE = np.arange(-0.5, 2.5 + 1e-9, 0.25)  # candidate edge offsets, px outward
_CLIP_FINE = np.arange(-0.25, 0.25 + 1e-9, 0.125)  # around the coarse best
_CLIP_M = 8  # profiles per edge, two halves of 4
_CLIP_SIGMA_QUADS = 2  # quads the blur is chosen on
_CLIP_T = np.linspace(0.12, 0.88, _CLIP_M)
_PHI_STEP = 1.0 / 64.0
_PHI_Z = np.arange(-8.0, 8.0 + 1e-9, _PHI_STEP)


def _norm_cdf(x: np.ndarray) -> np.ndarray:
    """The standard normal CDF (Abramowitz & Stegun 7.1.26, |error| < 1.5e-7; no scipy)."""
    z = np.abs(x) * (1.0 / np.sqrt(2.0))
    t = 1.0 / (1.0 + 0.3275911 * z)
    poly = ((((1.061405429 * t - 1.453152027) * t + 1.421413741) * t - 0.284496736) * t + 0.254829592) * t
    return 0.5 * (1.0 + np.sign(x) * (1.0 - poly * np.exp(-z * z)))


_PHI_TABLE = _norm_cdf(_PHI_Z).astype(np.float32)
_BASIS_TABLES: dict[float, np.ndarray] = {}  # print contrast -> 1 + (c - 1) Phi on _PHI_Z


def _clip_fit(
    dd: np.ndarray, v: np.ndarray, win: np.ndarray, below: np.ndarray, top: np.ndarray,
    grid: np.ndarray, sigma: float, contrast: float,
) -> np.ndarray:  # fmt: skip
    """Cost of the clipped-step model per candidate edge offset: ``(K, 4, 2, G)``.

    ``dd``, ``v``, ``win``, ``below``: ``(K, 4, 2, S)`` float32 sample distances (px, outward),
    linear values, window and below-the-plateau masks; ``top`` ``(K, 4, 2)`` the plateau;
    ``grid`` ``(K, 4, 2, G)`` candidate offsets; ``sigma`` the blur, px; ``contrast`` the
    print's paper over ink reflectance.  The ink level is
    fitted by least squares per candidate, twice: over the samples below the plateau, then over
    those the model too puts below it.
    """
    shape = grid.shape
    nb, g, ns = int(np.prod(shape[:-1])), shape[-1], dd.shape[-1]
    t = (dd.reshape(nb, 1, ns) - grid.reshape(nb, g, 1)) * np.float32(1.0 / (_PHI_STEP * sigma))
    t += np.float32(len(_PHI_Z) // 2 + 0.5)
    np.clip(t, 0, len(_PHI_Z) - 1, out=t)
    table = _BASIS_TABLES.get(contrast)
    if table is None:
        table = _BASIS_TABLES.setdefault(contrast, (1.0 + (contrast - 1.0) * _PHI_TABLE).astype(np.float32))
    basis = table[t.astype(np.intp)]  # (B, G, S): 1 + (c - 1) Phi(z)
    vv = v.reshape(nb, ns, 1)
    top = top.reshape(nb, 1, 1)
    # masks as float32 (numpy multiplies by a broadcast bool array ten times slower)
    fb = basis * below.reshape(nb, 1, ns).astype(np.float32)
    ink = (fb @ vv)[..., 0] / np.maximum((fb * basis).sum(-1), 1e-12)  # (B, G)
    model = ink[..., None] * basis
    keep = np.less(model, np.float32(0.97) * top, out=t)
    fb *= keep
    ink = (fb @ vv)[..., 0] / np.maximum((fb * basis).sum(-1), 1e-12)
    np.multiply(ink[..., None], basis, out=model)
    np.minimum(model, top, out=model)
    r = (v.reshape(nb, 1, ns) - model) * win.reshape(nb, 1, ns).astype(np.float32)
    return (r * r).sum(-1).reshape(shape)


def _refine_clipped(linear: np.ndarray, corners: np.ndarray, contrast: float = 17.0) -> np.ndarray:
    """Re-measure the quads' clipped edges: ``(N, 4, 2)`` corners in, the same shape out.

    An edge is clipped when :data:`CLIP_SHARE` of the pixels 1.5-3 px outside it are at full
    scale.  It is sampled at the pixels themselves (nearest pixel, with the distance of the
    pixel's centre to the edge: interpolating between clipped pixels would bend the rise), in
    two halves of 4 profiles.  Per half, the model ``min(plateau, b (1 + (c - 1) Phi((d - s) /
    sigma)))`` (ink level ``b`` fitted, print contrast ``c`` = ``contrast``, the step
    at ``s`` px outward) is fitted over a grid of ``s``, coarse then fine; ``sigma`` (the blur
    with the pixel's box) is the candidate of :data:`_CLIP_SIGMAS` that fits the largest quads
    best.  The edge's line moves outward by the halves' mean ``s``.  An edge whose halves
    disagree by more than 0.6 px, or that the fit puts at the grid's ends, keeps its line, as
    do unclipped edges and those of a border narrower than :data:`CLIP_MIN_CELL_PX`.
    """
    n = corners.shape[0]
    if n == 0:
        return corners
    edge = corners[:, _NEXT] - corners
    length = np.sqrt(edge[..., 0] ** 2 + edge[..., 1] ** 2)  # (N, 4)
    d = edge / np.maximum(length, 1e-9)[..., None]
    nx, ny = d[..., 1], -d[..., 0]
    out = corners + 0.5 * edge - corners.mean(axis=1, keepdims=True)
    sign = np.where(nx * out[..., 0] + ny * out[..., 1] < 0, -1.0, 1.0)
    nx, ny = nx * sign, ny * sign
    bx = corners[..., 0, None] + _CLIP_T * edge[..., 0, None]  # (N, 4, M)
    by = corners[..., 1, None] + _CLIP_T * edge[..., 1, None]
    # First a cheap look at one pixel 2 px outside each profile: quads with none at full scale
    # (every quad of an unclipped frame) are left as they are.
    probe = cv2.remap(
        linear, (bx + 2.0 * nx[..., None]).reshape(n, -1).astype(np.float32),
        (by + 2.0 * ny[..., None]).reshape(n, -1).astype(np.float32), cv2.INTER_NEAREST,
        borderMode=cv2.BORDER_REPLICATE,
    )  # fmt: skip
    hit = np.any(probe >= FULL_SCALE, axis=1)
    if not hit.all():
        res = corners.copy()
        if hit.any():
            res[hit] = _refine_clipped(linear, corners[hit], contrast)
        return res
    across = np.minimum(length[:, _NEXT], length[:, _PREV]) / 8.0  # the border's width, px
    reach_in = np.clip(across - 2.5, 0.5, 3.0)  # clean black: the border minus shift and blur
    px = np.rint(bx[..., None] + _CLIP_OFFS * nx[..., None, None])  # (N, 4, M, P) pixel centres
    py = np.rint(by[..., None] + _CLIP_OFFS * ny[..., None, None])
    p = len(_CLIP_OFFS)
    vals = cv2.remap(
        linear, px.reshape(-1, p).astype(np.float32), py.reshape(-1, p).astype(np.float32),
        cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE,
    ).reshape(px.shape)  # fmt: skip
    dist = (px - bx[..., None]) * nx[..., None, None] + (py - by[..., None]) * ny[..., None, None]
    white = dist >= 1.5
    share = ((vals >= FULL_SCALE) & white).sum(axis=(-1, -2)) / np.maximum(white.sum(axis=(-1, -2)), 1)
    clip_edge = (share >= CLIP_SHARE) & (across >= CLIP_MIN_CELL_PX)  # (N, 4)
    sel = np.nonzero(clip_edge.any(axis=1))[0]
    if len(sel) == 0:
        return corners
    h = _CLIP_M // 2
    k = len(sel)
    clip_sel = clip_edge[sel]
    v = vals[sel].reshape(k, 4, 2, h * p)
    dd = dist[sel].reshape(k, 4, 2, h * p).astype(np.float32)
    win = (dd >= -reach_in[sel][..., None, None]) & (dd <= 3.0)
    on_white = dd >= 1.5
    top = (v * on_white).sum(-1) / np.maximum(on_white.sum(-1), 1)  # (K, 4, 2) the plateau
    below = win & (v < 0.97 * top[..., None])  # on the rise or the black, not the plateau
    # The blur: one for the frame, the candidate that fits the largest quads best on the coarse
    # grid (cheap: the search costs as much as the fit of _CLIP_SIGMA_QUADS quads per candidate).
    coarse = np.broadcast_to(_CLIP_COARSE.astype(np.float32), (k, 4, 2, len(_CLIP_COARSE)))
    big = np.argsort(-across[sel].min(axis=1), kind="stable")[:_CLIP_SIGMA_QUADS]
    best, sigma, cost_big = np.inf, _CLIP_SIGMAS[0], None
    for sg in _CLIP_SIGMAS:
        cost = _clip_fit(dd[big], v[big], win[big], below[big], top[big], coarse[big], sg, contrast)
        total = float(np.where(clip_sel[big][..., None], cost.min(axis=-1), 0.0).sum())
        if total < best:
            best, sigma, cost_big = total, sg, cost
    cost = np.empty((k, 4, 2, len(_CLIP_COARSE)), np.float32)
    cost[big] = cost_big
    rest = np.setdiff1d(np.arange(k), big)
    if len(rest):
        cost[rest] = _clip_fit(
            dd[rest], v[rest], win[rest], below[rest], top[rest], coarse[rest], sigma, contrast
        )
    centre = _CLIP_COARSE[np.argmin(cost, axis=-1)]
    fine = (centre[..., None] + _CLIP_FINE).astype(np.float32)  # (K, 4, 2, F)
    cost = _clip_fit(dd, v, win, below, top, fine, sigma, contrast)
    g = fine.shape[-1]
    j = np.clip(np.argmin(cost, axis=-1), 1, g - 2)
    c0 = np.take_along_axis(cost, (j - 1)[..., None], -1)[..., 0]
    c1 = np.take_along_axis(cost, j[..., None], -1)[..., 0]
    c2 = np.take_along_axis(cost, (j + 1)[..., None], -1)[..., 0]
    curv = c0 - 2.0 * c1 + c2
    frac = np.where(curv > 1e-15, 0.5 * (c0 - c2) / np.maximum(curv, 1e-15), 0.0)
    step = _CLIP_FINE[1] - _CLIP_FINE[0]
    pos = (np.take_along_axis(fine, j[..., None], -1)[..., 0] + np.clip(frac, -1.0, 1.0) * step).astype(
        np.float64
    )
    # A clipped edge only ever looks inward of where it is; the two halves see the same shift
    # (the light varies slowly along a tag): otherwise the fit is not trusted.
    good = np.all((pos > -0.5) & (pos < 2.5), axis=-1) & (np.abs(pos[..., 0] - pos[..., 1]) <= 0.6)
    use = clip_sel & good
    shift = np.where(use, pos.mean(axis=-1), 0.0)  # (K, 4) px along each edge's outward normal
    # Each edge's line moved by its shift (its direction stays the area method's, measured over
    # all 10 profiles); corner k, on edges k-1 and k, solves n_{k-1}.dc = s_{k-1}, n_k.dc = s_k.
    ax, ay = nx[sel][:, _PREV], ny[sel][:, _PREV]
    bx2, by2 = nx[sel], ny[sel]
    sa, sb = shift[:, _PREV], shift
    det = ax * by2 - ay * bx2
    with np.errstate(divide="ignore", invalid="ignore"):
        dcx = (sa * by2 - ay * sb) / det
        dcy = (ax * sb - sa * bx2) / det
    ok = (use | use[:, _PREV]) & (np.abs(det) > 0.2) & np.isfinite(dcx) & np.isfinite(dcy)
    res = corners.copy()
    res[sel] = corners[sel] + np.where(ok[..., None], np.stack([dcx, dcy], axis=-1), 0.0)
    return res


def _fit_lines_xy(x: np.ndarray, y: np.ndarray, valid: np.ndarray):
    """Weighted TLS lines through points ``(..., M)``: mean point and unit direction, per line."""
    w = valid.astype(np.float64)
    sw = np.maximum(w.sum(axis=-1), 1e-9)
    mx = (x * w).sum(axis=-1) / sw
    my = (y * w).sum(axis=-1) / sw
    qx = (x - mx[..., None]) * w
    qy = y - my[..., None]
    sxx = (qx * (x - mx[..., None])).sum(-1)
    syy = (qy * qy * w).sum(-1)
    sxy = (qx * qy).sum(-1)
    angle = 0.5 * np.arctan2(2 * sxy, sxx - syy)
    return mx, my, np.cos(angle), np.sin(angle)


_CODES: dict[int, np.ndarray] = {}
_CODE_SETS: dict[tuple[int, ...], tuple[np.ndarray, np.ndarray]] = {}  # ids -> centred codes, norms


def _expected_code(tag_id: int) -> np.ndarray:
    c = _CODES.get(tag_id)
    if c is None:
        from .tags import tag_cells

        c = np.where(tag_cells(tag_id) > 127, 1.0, -1.0).reshape(-1)
        _CODES[tag_id] = c
    return c


def verify_codes(
    linear: np.ndarray, ids: np.ndarray, corners: np.ndarray, min_corr: float = 0.6
) -> np.ndarray:
    """Whether each quad really shows the tag its id says: ``(N,)`` bool.

    The quad's :func:`code_correlation` is at least ``min_corr``.  The tracker uses it, since it
    re-measures tags where it expects them without decoding: on a regular tag grid a jump of
    one grid step would otherwise put every tag's neighbour where the tag was expected.
    """
    return code_correlation(linear, ids, corners) >= min_corr


def code_correlation(linear: np.ndarray, ids: np.ndarray, corners: np.ndarray) -> np.ndarray:
    """How well each quad shows the tag its id says: ``(N,)`` float in -1..1.

    Samples the 8 x 8 cell centres inside each quad (bilinear in the quad, enough for a tag's
    size) and correlates them with the tag's known pattern: 1 for a quad exactly on its tag,
    lower as its corners slide off (a cell's width off on one side costs about 0.3).
    """
    n = len(ids)
    if n == 0:
        return np.zeros(0)
    g = (np.arange(8) + 0.5) / 8.0
    u, v = np.meshgrid(g, g)  # row-major: v (down) by u (right), as the cell image
    u, v = u.reshape(-1), v.reshape(-1)
    c = np.asarray(corners, dtype=np.float64)
    w = np.stack([(1 - u) * (1 - v), u * (1 - v), u * v, (1 - u) * v], axis=1)  # (64, 4)
    pts = np.einsum("kc,ncd->nkd", w, c).astype(np.float32)  # (N, 64, 2)
    vals = cv2.remap(
        linear, pts[..., 0], pts[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0
    )
    vals = vals.astype(np.float64)
    key = tuple(int(i) for i in ids)
    b, nb = _CODE_SETS.get(key, (None, None))
    if b is None:
        expected = np.stack([_expected_code(i) for i in key])
        b = expected - expected.mean(axis=1, keepdims=True)
        nb = np.linalg.norm(b, axis=1)
        if len(_CODE_SETS) > 256:
            _CODE_SETS.clear()
        _CODE_SETS[key] = (b, nb)
    a = vals - vals.mean(axis=1, keepdims=True)
    return np.einsum("nk,nk->n", a, b) / np.maximum(np.sqrt(np.einsum("nk,nk->n", a, a)) * nb, 1e-12)


# ---------------------------------------------------------------------------------------------
# Robust homography from tag groups


@dataclass
class PlaneFit:
    """A robust fit of ``dst_from_src`` and how good it is."""

    dst_from_src: np.ndarray
    rms_px: float
    ids_used: list[int]
    ids_rejected: list[int] = field(default_factory=list)
    src_points: np.ndarray | None = None
    dst_points: np.ndarray | None = None

    @property
    def count(self) -> int:
        return len(self.ids_used)


def fit_homography_robust(
    ids: list[int],
    src_groups: list[np.ndarray],
    dst_groups: list[np.ndarray],
    reject_px: float = 1.5,
    model=None,
) -> PlaneFit:
    """``dst_from_src`` from per-tag corner groups, dropping whole tags that disagree.

    Args:
        ids: one id per group.
        src_groups / dst_groups: ``(4, 2)`` corner arrays per group (src in the model's frame,
            dst in pixels).
        reject_px: a tag whose worst corner lies further than ``max(reject_px, 4 x median)`` px
            from the fit is removed and the fit redone (one tag at a time, worst first).
        model: optional callable ``(src (N,2), dst (N,2)) -> dst_from_src`` replacing the
            unconstrained DLT (e.g. a pose-constrained fit).

    Raises:
        GeometryError: no group, or a degenerate configuration.
    """
    if not ids:
        raise GeometryError("no tags to fit a homography to")
    fit = model or estimate_homography
    keep = list(range(len(ids)))
    rejected: list[int] = []
    while True:
        src = np.vstack([src_groups[i] for i in keep])
        dst = np.vstack([dst_groups[i] for i in keep])
        m = fit(src, dst)
        err = np.linalg.norm(apply_homography(m, src) - dst, axis=1).reshape(-1, 4)
        worst = err.max(axis=1)
        if len(keep) <= 2:
            break  # cannot tell which of two tags is wrong; the quality figure shows it
        limit = max(reject_px, 4.0 * float(np.median(worst)))
        k = int(np.argmax(worst))
        if worst[k] <= limit:
            break
        rejected.append(ids[keep[k]])
        keep.pop(k)
    rms = float(np.sqrt(np.mean(err**2)))
    return PlaneFit(m, rms, [ids[i] for i in keep], rejected, src, dst)


class PoseConstrainedModel:
    """A fit callable for :func:`fit_homography_robust`: the homography of a rigid plane pose.

    Minimises the reprojection error over the pose (Levenberg-Marquardt), so the result is
    ``K [r1 r2 t]`` exactly.  The start is the DLT's decomposition or, with ``warm_start``, the
    pose of the previous call (a tracked rig moves little between frames); a warm start that
    fits worse than ``warm_max_rms_px`` is redone from the DLT, so a jump never sticks.
    """

    def __init__(self, intrinsics: Intrinsics, warm_start: bool = False, warm_max_rms_px: float = 1.0):
        self.intrinsics = intrinsics
        self.k = intrinsics.K
        self.warm_start = warm_start
        self.warm_max_rms_px = float(warm_max_rms_px)
        self._last: tuple[np.ndarray, np.ndarray] | None = None  # rvec, tvec (camera_from_wall3d)

    def forget(self) -> None:
        self._last = None

    def _solve(self, obj, img, rvec, tvec):
        ok, rvec, tvec = cv2.solvePnP(obj, img, self.k, None, rvec, tvec, True, cv2.SOLVEPNP_ITERATIVE)
        return (rvec, tvec) if ok else None

    def __call__(self, src: np.ndarray, dst: np.ndarray) -> np.ndarray:
        obj = np.hstack([src, np.zeros((len(src), 1))]).astype(np.float64).reshape(-1, 1, 3)
        img = to_cv_points(dst).astype(np.float64)
        if self.warm_start and self._last is not None:
            sol = self._solve(obj, img, self._last[0].copy(), self._last[1].copy())
            if sol is not None:
                proj, _ = cv2.projectPoints(obj, sol[0], sol[1], self.k, None)
                rms = float(np.sqrt(np.mean(np.sum((proj.reshape(-1, 2) - dst) ** 2, axis=1))))
                if rms <= self.warm_max_rms_px and sol[1][2, 0] > 0:
                    return self._result(sol)
        init = estimate_homography(src, dst)
        pose = pose_from_homography(self.intrinsics, init)
        rvec, _ = cv2.Rodrigues(pose[:3, :3])
        sol = self._solve(obj, img, rvec, pose[:3, 3].reshape(3, 1).copy())
        if sol is None:
            self._last = None
            return init
        return self._result(sol)

    def _result(self, sol) -> np.ndarray:
        self._last = (sol[0], sol[1])
        r, _ = cv2.Rodrigues(sol[0])
        return plane_homography(self.intrinsics, rigid(r, sol[1].reshape(3)))


def pose_constrained_model(intrinsics: Intrinsics, warm_start: bool = False) -> PoseConstrainedModel:
    """A fit callable for :func:`fit_homography_robust` (see :class:`PoseConstrainedModel`)."""
    return PoseConstrainedModel(intrinsics, warm_start)


def estimate_camera_from_wall(
    layout: TagLayout,
    detections: Detections,
    intrinsics: Intrinsics | None = None,
    reject_px: float = 1.5,
    model=None,
) -> PlaneFit:
    """``camera_from_wall`` from every visible layout tag on the main wall (ids not in the layout,
    and tags on other surfaces, are ignored: this is a fit to one plane).

    ``model``: a fit callable (e.g. a warm-started :class:`PoseConstrainedModel` kept by a
    session); by default the pose-constrained fit when ``intrinsics`` are given, else the DLT.
    """
    tags = layout.corners_by_id()
    if any(t.surface for t in layout.tags):  # a layout over several surfaces: the wall's own
        tags = {t.id: tags[t.id] for t in layout.tags if not t.surface}
    ids, src, dst = [], [], []
    for i, c in zip(detections.ids, detections.corners, strict=True):
        t = tags.get(int(i))
        if t is not None:
            ids.append(int(i))
            src.append(t)
            dst.append(c)
    if not ids:
        raise GeometryError("no layout tag visible")
    if model is None and intrinsics is not None:
        model = pose_constrained_model(intrinsics)
    return fit_homography_robust(ids, src, dst, reject_px, model)


def cv_corners(detections: Detections) -> list[np.ndarray]:
    """Corners in aruco's list-of-(1, 4, 2)-float32 form (for drawing with cv2.aruco)."""
    return [to_cv_points(c).reshape(1, 4, 2) for c in detections.corners]


__all__ = [
    "Detections",
    "TagDetector",
    "refine_corners",
    "PlaneFit",
    "fit_homography_robust",
    "pose_constrained_model",
    "estimate_camera_from_wall",
    "code_correlation",
    "verify_codes",
    "linear_lut",
    "from_cv_points",
]
