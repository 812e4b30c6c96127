"""The RF detector's line stage: ridge pixels -> straight runs (pipes, conduits), with their depth.

Steps 4 and 6 of :mod:`mpar_addon.rf.detect`: each connected set of ridge pixels becomes a
straight piece (one weighted total-least-squares fit per component, from moments; seed growing
only for components that are not straight), compact blobs are dropped, and collinear pieces are
merged across crossings and gaps; the depth comes from the depth channel (response-weighted
median along the run) or from the ridge's width through the scanner's beam model.  Positions are
working-grid pixels ``(N, 2)``; lengths in mm are converted with ``s_mm`` (mm per pixel).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import cv2
import numpy as np

from .detections import BEAM_MODEL_REL_SIGMA, DetectParams, _true_sigma

__all__ = []


@dataclass
class _Ridge:
    xy: np.ndarray  # (N, 2) work px, sub-pixel
    angle: np.ndarray  # (N,) line direction in [0, pi)
    snr: np.ndarray  # (N,)
    sigma_px: np.ndarray  # (N,) apparent Gaussian width across the ridge (work px)
    depth: np.ndarray  # (N,) depth channel at the point (NaN if none)
    weight: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (N,) depth-channel weight
    label: np.ndarray = field(default_factory=lambda: np.zeros(0, int))  # (N,) connected ridge component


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


def _depth_estimate(
    ridge: _Ridge, idx: np.ndarray, s_mm: float, smooth_px: float, beam, params, length_mm: float = 0.0
) -> tuple[float, str, float, float, float]:
    """Depth (from the depth channel, else from the width), its source, the FWHM in mm, and the
    one-sigma uncertainties of the depth and of the FWHM.

    The uncertainties are the spread of the samples along the run over the root of the number of
    independent looks at it (run length over the response's width), with a floor: the depth
    channel's quantisation (``params.depth_step_mm / sqrt(12)``), or for the width-based depth
    the beam model's uncertainty.
    """
    sig_all = _true_sigma(ridge.sigma_px[idx], smooth_px, params.background_sigma_mm / s_mm, 1)
    sig_px = float(np.median(sig_all))
    width_mm = 2.3548 * sig_px * s_mm
    n_eff = max(1.0, length_mm / max(width_mm, 4.0 * s_mm))
    mad_w = 1.4826 * float(np.median(np.abs(sig_all - sig_px))) * 2.3548 * s_mm
    width_sigma = mad_w / math.sqrt(n_eff)
    d = ridge.depth[idx]
    w = ridge.weight[idx]
    ok = np.isfinite(d) & (w > 0)
    if ok.sum() >= 3:
        # response-weighted median: robust to the few pixels where noise won the depth argmax
        o = np.argsort(d[ok], kind="stable")
        cw = np.cumsum(w[ok][o])
        depth = float(d[ok][o][np.searchsorted(cw, 0.5 * cw[-1])])
        spread = 1.4826 * float(np.median(np.abs(d[ok] - depth)))
        sigma = math.hypot(spread / math.sqrt(n_eff), params.depth_step_mm / math.sqrt(12.0))
        return depth, "sensor", width_mm, sigma, width_sigma
    sigma0, per_mm = beam
    if per_mm > 0:
        depth = (sig_px * s_mm - sigma0) / per_mm
        sigma = (
            math.hypot(width_sigma / 2.3548, BEAM_MODEL_REL_SIGMA * (sigma0 + per_mm * max(depth, 0.0)))
            / per_mm
        )
        return (
            float(np.clip(depth, params.depth_min_mm, params.depth_max_mm)),
            "width",
            width_mm,
            float(sigma),
            width_sigma,
        )
    return float("nan"), "none", width_mm, float("nan"), width_sigma
