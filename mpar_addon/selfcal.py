"""Self-calibration of the projector from ordinary use: ``K_p`` and ``projector_from_camera3d``.

Every fresh frame of a marker-mode session is a calibration target: the printed tags give the
camera's pose (``camera_from_wall3d``, with the camera's intrinsics) and the projected markers
give, for each marker corner, a projector pixel ``p`` and the wall point ``X`` (mm) its light
lands on (the camera ray through the corner, cut with the wall plane).  In the camera's frame
that wall point is ``Q = camera_from_wall3d @ X``, and the rigid rig maps it into the projector::

    p ~ K_p (R_E Q + t_E)          R_E, t_E: projector_from_camera3d (shared by every view)

Estimation (:func:`calibrate_projector`):

1. **Closed form.**  Zhang's method on the per-view homographies ``projector_from_wall`` (zero
   skew; the principal point free, so lens shift far off the picture's centre is fine; pixels
   normalised first) gives ``K_p``; each view's projector pose is then decomposed and
   ``projector_from_camera3d`` is the rotation average (chordal mean) and the mean translation
   of the per-view ``projector_from_camera3d``.  A second start, the direct linear resection of
   ``p ~ M Q`` over all views (``M = K_p [R_E | t_E]``: the camera's metric poses make the
   points ``Q`` non-coplanar as soon as the wall's depth or tilt changes), is tried too: Zhang's
   focal length needs the wall tilted against the projector, the resection only a change of depth.
2. **Bundle adjustment.**  Levenberg-Marquardt over the 10 parameters (``fx, fy, cx, cy``, the
   extrinsic's rotation and translation) on the projector reprojection error of every marker
   corner of every view, with an analytic Jacobian; points beyond 5 x RMS (at least 1 px) are
   dropped once and the fit redone.  The camera poses are taken as measured (each rests on tens
   of tag corners at ~0.06 px).
3. **Uncertainty.**  Jackknife of the bundle adjustment (delete-a-group: the views in at most
   10 interleaved groups, each left out in turn): it includes the
   per-view errors the camera pose puts into all of a view's points (which the formal
   ``(J^T J)^-1`` would treat as independent).
4. **Convergence test** (:class:`SelfCalConfig`): enough views, each axis of motion covered,
   the reprojection RMS small, and every uncertainty below a third of its tolerance.  When it
   has not converged, :attr:`SelfCalResult.missing` says, in words, which motion is missing.

:class:`SelfCalibrator` collects views from a running session (only views whose wall plane, as
seen from the camera, differs from those kept: moving along the wall at a constant distance and
aim adds nothing), and solves.

Conventions: projector pixels OpenCV's; 3D frames mm, OpenCV device axes (x right, y down, z
forward); wall frame :mod:`mpar_addon.wall` (z out of the wall).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, GeometryError
from .fileio import atomic_write_text
from .geometry import apply_homography, estimate_homography
from .projector_calibration import ProjectorCalibration
from .rig import Intrinsics, pose_from_homography, rigid

__all__ = [
    "CalibrationView",
    "SelfCalConfig",
    "SelfCalResult",
    "SelfCalibrator",
    "calibrate_projector",
    "view_from_observations",
    "zhang_intrinsics",
    "resection",
    "save_views",
    "load_views",
]


@dataclass
class CalibrationView:
    """One frame's calibration data.

    Attributes:
        t_s: the camera frame's timestamp (s).
        camera_from_wall3d: ``(4, 4)`` the camera's rigid pose (mm), from the tags.
        wall_mm: ``(M, 2)`` wall points (mm, z = 0) where the marker corners' light lands.
        projector_px: ``(M, 2)`` the marker corners in projector pixels.
    """

    t_s: float
    camera_from_wall3d: np.ndarray
    wall_mm: np.ndarray
    projector_px: np.ndarray

    def __post_init__(self):
        self.camera_from_wall3d = np.asarray(self.camera_from_wall3d, dtype=np.float64)
        self.wall_mm = np.asarray(self.wall_mm, dtype=np.float64)
        self.projector_px = np.asarray(self.projector_px, dtype=np.float64)
        if self.camera_from_wall3d.shape != (4, 4):
            raise ValueError(f"camera_from_wall3d must be (4, 4), got {self.camera_from_wall3d.shape}")
        if (
            self.wall_mm.ndim != 2
            or self.wall_mm.shape[1] != 2
            or self.wall_mm.shape != self.projector_px.shape
        ):
            raise ValueError(
                f"wall_mm and projector_px must both be (M, 2), got {self.wall_mm.shape} and {self.projector_px.shape}"
            )

    def camera_points_mm(self) -> np.ndarray:
        """``(M, 3)``: the wall points in the camera's frame (mm)."""
        m = self.camera_from_wall3d
        return self.wall_mm @ m[:3, :2].T + m[:3, 3]

    def plane_key(self) -> np.ndarray:
        """``(3,)``: the wall plane as the camera sees it: its normal's two tilt angles (deg) and
        the camera's distance to it (mm)."""
        n = self.camera_from_wall3d[:3, 2]
        d = float(n @ self.camera_from_wall3d[:3, 3])  # camera origin to plane, along the normal
        if d < 0:
            n, d = -n, -d
        # n now points from the camera towards the wall (n_z > 0 when the wall is in front)
        return np.array([math.degrees(math.atan2(n[0], n[2])), math.degrees(math.atan2(n[1], n[2])), d])

    def to_dict(self) -> dict:
        return {
            "t_s": float(self.t_s),
            "camera_from_wall3d": self.camera_from_wall3d.tolist(),
            "wall_mm": self.wall_mm.tolist(),
            "projector_px": self.projector_px.tolist(),
        }

    @classmethod
    def from_dict(cls, d: dict) -> CalibrationView:
        try:
            return cls(float(d["t_s"]), d["camera_from_wall3d"], d["wall_mm"], d["projector_px"])
        except (KeyError, TypeError, ValueError) as e:
            raise ConfigError(f"calibration view: malformed ({type(e).__name__}: {e})") from None


def view_from_observations(
    camera: Intrinsics,
    camera_from_wall: np.ndarray,
    projector_px: np.ndarray,
    camera_px: np.ndarray,
    t_s: float = 0.0,
) -> CalibrationView:
    """A view from one frame's fits: the pose-constrained ``camera_from_wall`` ``(3, 3)`` (exactly
    ``K [r1 r2 t]``), the marker corners in projector px ``(M, 2)`` and where the camera saw them
    ``(M, 2)`` (ideal pinhole pixels)."""
    p = np.asarray(projector_px, dtype=np.float64)
    c = np.asarray(camera_px, dtype=np.float64)
    if p.ndim != 2 or p.shape[1] != 2 or p.shape != c.shape:
        raise ValueError(f"projector_px and camera_px must both be (M, 2), got {p.shape} and {c.shape}")
    pose = pose_from_homography(camera, camera_from_wall)
    wall = apply_homography(np.linalg.inv(camera_from_wall), c)
    return CalibrationView(t_s, pose, wall, p)


# ---------------------------------------------------------------------------------------------
# Closed forms


def zhang_intrinsics(projector_from_wall: list[np.ndarray], size: tuple[int, int]) -> np.ndarray | None:
    """``K_p`` ``(3, 3)`` from ``>= 2`` wall homographies by Zhang's method with zero skew, or
    ``None`` when the views do not determine it (too little tilt)."""
    if len(projector_from_wall) < 2:
        return None
    w = float(size[0])
    # pixels scaled to ~[-1, 1] so the conic's entries are of one magnitude (a principal point
    # far off the picture's centre stays well conditioned)
    norm = np.array([[2.0 / w, 0, -1.0], [0, 2.0 / w, -size[1] / w], [0, 0, 1.0]])
    rows = []
    for h in projector_from_wall:
        hn = norm @ np.asarray(h, dtype=np.float64)
        hn /= np.linalg.norm(hn[:, :2])

        def v(i, j, hn=hn):
            a, b = hn[:, i], hn[:, j]
            return np.array(
                [a[0] * b[0], a[1] * b[1], a[0] * b[2] + a[2] * b[0], a[1] * b[2] + a[2] * b[1], a[2] * b[2]]
            )

        rows += [v(0, 1), v(0, 0) - v(1, 1)]
    _, s, vt = np.linalg.svd(np.array(rows))
    b11, b22, b13, b23, b33 = vt[-1] if vt[-1][0] > 0 else -vt[-1]
    if b11 <= 0 or b22 <= 0:
        return None
    cx, cy = -b13 / b11, -b23 / b22
    lam = b33 - b13 * b13 / b11 - b23 * b23 / b22
    if lam <= 0:
        return None
    kn = np.array([[math.sqrt(lam / b11), 0, cx], [0, math.sqrt(lam / b22), cy], [0, 0, 1.0]])
    k = np.linalg.solve(norm, kn)
    return k / k[2, 2] if np.all(np.isfinite(k)) and k[0, 0] > 0 and k[1, 1] > 0 else None


def _mean_rotation(rotations: list[np.ndarray]) -> np.ndarray:
    """Chordal L2 mean of rotations (the SO(3) projection of their sum)."""
    u, _, vt = np.linalg.svd(np.sum(rotations, axis=0))
    r = u @ vt
    if np.linalg.det(r) < 0:
        r = u @ np.diag([1.0, 1.0, -1.0]) @ vt
    return r


def extrinsics_from_views(k_p: np.ndarray, views: list[CalibrationView], size) -> np.ndarray:
    """``projector_from_camera3d`` (4x4) averaged over the views' projector poses under ``k_p``."""
    intr = Intrinsics(k_p[0, 0], k_p[1, 1], k_p[0, 2], k_p[1, 2], int(size[0]), int(size[1]))
    rs, ts = [], []
    for v in views:
        pw = pose_from_homography(intr, estimate_homography(v.wall_mm, v.projector_px))
        e = pw @ np.linalg.inv(v.camera_from_wall3d)
        rs.append(e[:3, :3])
        ts.append(e[:3, 3])
    return rigid(_mean_rotation(rs), np.median(ts, axis=0))


def resection(views: list[CalibrationView]) -> tuple[np.ndarray, np.ndarray] | None:
    """``(K_p, projector_from_camera3d)`` by the direct linear transform of ``p ~ M Q`` over all
    views' points (normalised), or ``None`` when degenerate (all views see the same plane)."""
    q = np.vstack([v.camera_points_mm() for v in views])
    p = np.vstack([v.projector_px for v in views])
    if len(q) < 6:
        return None
    qc, pc = q.mean(axis=0), p.mean(axis=0)
    sv = np.linalg.svd(q - qc, compute_uv=False)
    if sv[2] < 1e-3 * sv[0]:  # one plane (one view, or views of the same plane): no resection
        return None
    qs = math.sqrt(3.0) / np.mean(np.linalg.norm(q - qc, axis=1))
    ps = math.sqrt(2.0) / np.mean(np.linalg.norm(p - pc, axis=1))
    tq = np.diag([qs, qs, qs, 1.0])
    tq[:3, 3] = -qs * qc
    tp = np.array([[ps, 0, -ps * pc[0]], [0, ps, -ps * pc[1]], [0, 0, 1.0]])
    qn = (q - qc) * qs
    pn = (p - pc) * ps
    n = len(q)
    qh = np.hstack([qn, np.ones((n, 1))])
    a = np.zeros((2 * n, 12))
    a[0::2, 0:4] = qh
    a[0::2, 8:12] = -pn[:, :1] * qh
    a[1::2, 4:8] = qh
    a[1::2, 8:12] = -pn[:, 1:] * qh
    _, s, vt = np.linalg.svd(a, full_matrices=False)
    if s[-2] <= 0 or s[-1] / s[-2] > 0.5:  # no distinct null vector: the points are (nearly) coplanar
        return None
    m = np.linalg.solve(tp, vt[-1].reshape(3, 4) @ tq)
    k, r, c, *_ = cv2.decomposeProjectionMatrix(m)
    k = k / k[2, 2]
    c = c[:3, 0] / c[3, 0]
    # decomposeProjectionMatrix may return a negative focal length with a flipped rotation
    flip = np.diag(np.sign(np.diag(k)))
    k, r = k @ flip, flip @ r
    if np.linalg.det(r) < 0:
        return None
    if not np.all(np.isfinite(k)) or k[0, 0] <= 0 or k[1, 1] <= 0:
        return None
    k[0, 1] = 0.0
    return k, rigid(r, -r @ c)


# ---------------------------------------------------------------------------------------------
# Bundle adjustment


class _Problem:
    """All views' points stacked: ``Q`` ``(N, 3)`` camera-frame mm, ``p`` ``(N, 2)`` projector px."""

    def __init__(self, views: list[CalibrationView]):
        self.q = np.vstack([v.camera_points_mm() for v in views])
        self.p = np.vstack([v.projector_px for v in views])
        self.view = np.concatenate([np.full(len(v.projector_px), i) for i, v in enumerate(views)])
        self.keep = np.ones(len(self.q), bool)

    def subset(self, mask: np.ndarray) -> _Problem:
        out = object.__new__(_Problem)
        out.q, out.p, out.view, out.keep = self.q, self.p, self.view, self.keep & mask
        return out

    def residuals(self, k: np.ndarray, e: np.ndarray, jac: bool = False):
        q, p = self.q[self.keep], self.p[self.keep]
        rq = q @ e[:3, :3].T
        x = rq + e[:3, 3]
        z = x[:, 2]
        xn, yn = x[:, 0] / z, x[:, 1] / z
        fx, fy = k[0, 0], k[1, 1]
        r = np.column_stack([fx * xn + k[0, 2] - p[:, 0], fy * yn + k[1, 2] - p[:, 1]]).reshape(-1)
        if not jac:
            return r
        n = len(q)
        j = np.zeros((n, 2, 10))
        j[:, 0, 0], j[:, 1, 1] = xn, yn
        j[:, 0, 2], j[:, 1, 3] = 1.0, 1.0
        # d(u, v)/dx: [[fx/z, 0, -fx x/z^2], [0, fy/z, -fy y/z^2]]
        du = np.zeros((n, 2, 3))
        du[:, 0, 0], du[:, 0, 2] = fx / z, -fx * xn / z
        du[:, 1, 1], du[:, 1, 2] = fy / z, -fy * yn / z
        j[:, :, 7:10] = du
        # rotation perturbed on the left, R <- exp([w]x) R: dx/dw = -[R Q]x
        skew = np.zeros((n, 3, 3))
        skew[:, 0, 1], skew[:, 0, 2] = rq[:, 2], -rq[:, 1]
        skew[:, 1, 0], skew[:, 1, 2] = -rq[:, 2], rq[:, 0]
        skew[:, 2, 0], skew[:, 2, 1] = rq[:, 1], -rq[:, 0]
        j[:, :, 4:7] = du @ skew
        return r, j.reshape(-1, 10)


def _apply_step(k: np.ndarray, e: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k2 = k.copy()
    k2[0, 0] += d[0]
    k2[1, 1] += d[1]
    k2[0, 2] += d[2]
    k2[1, 2] += d[3]
    e2 = e.copy()
    e2[:3, :3] = cv2.Rodrigues(d[4:7].reshape(3, 1))[0] @ e[:3, :3]
    e2[:3, 3] = e[:3, 3] + d[7:10]
    return k2, e2


def _bundle_adjust(
    problem: _Problem, k: np.ndarray, e: np.ndarray, iterations: int = 60
) -> tuple[np.ndarray, np.ndarray, float]:
    """Levenberg-Marquardt; returns ``(K_p, projector_from_camera3d, cost)`` (cost: sum of squares)."""
    lam = 1e-3
    r, j = problem.residuals(k, e, jac=True)
    cost = float(r @ r)
    for _ in range(iterations):
        a = j.T @ j
        g = j.T @ r
        diag = np.diag(a).copy()
        diag[diag <= 0] = 1.0
        improved = False
        for _ in range(10):
            try:
                d = -np.linalg.solve(a + lam * np.diag(diag), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            k2, e2 = _apply_step(k, e, d)
            if k2[0, 0] <= 0 or k2[1, 1] <= 0:
                lam *= 10
                continue
            r2 = problem.residuals(k2, e2)
            c2 = float(r2 @ r2)
            if np.isfinite(c2) and c2 < cost:
                rel = (cost - c2) / max(cost, 1e-300)
                k, e, cost = k2, e2, c2
                lam = max(lam / 3, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved:
            break
        r, j = problem.residuals(k, e, jac=True)
        if rel < 1e-9:  # the cost no longer moves (its 9th digit): converged
            break
    return k, e, cost


# ---------------------------------------------------------------------------------------------
# The result and the convergence test


@dataclass
class SelfCalConfig:
    """What counts as converged: the uncertainties below a third of the tolerances MPAR aims at
    (focal 0.3 %, principal point 3 px, extrinsics 1 mm and 0.2 deg).  ``max_rms_px`` is a
    consistency gate, not an accuracy one: views of one rig fit within the corner noise (0.3 px
    on a still rig, ~1 px on a moving one, motion blur), views mixing two rigs (a bump while
    collecting: 1 deg is tens of px) do not."""

    min_views: int = 8
    max_views: int = 40
    max_focal_rel_std: float = 0.001
    max_centre_std_px: float = 1.0
    max_rotation_std_deg: float = 0.067
    max_translation_std_mm: float = 0.33
    max_rms_px: float = 1.5
    min_tilt_span_deg: float = 5.0
    min_distance_span_mm: float = 150.0
    #: a new view is kept if its wall plane (as the camera sees it) differs from every kept
    #: view's by this much (deg of tilt, or mm of distance over ``novelty_mm_per_deg``)
    novelty_deg: float = 1.0
    novelty_mm_per_deg: float = 40.0
    min_points: int = 12


@dataclass
class SelfCalResult:
    """A self-calibration attempt: the estimate (``None`` if none could be made), whether it
    converged, and what is missing when it has not."""

    calibration: ProjectorCalibration | None
    converged: bool
    missing: list[str]
    rms_px: float = float("nan")
    views: int = 0
    spans: dict = field(default_factory=dict)
    std: dict = field(default_factory=dict)
    init: str = ""

    def message(self) -> str:
        if self.converged and self.calibration is not None:
            c, s = self.calibration.projector, self.std
            return (
                f"projector calibrated from {self.views} views: fx {c.fx:.1f} fy {c.fy:.1f} (±{100 * s['focal_rel']:.2f} %), "
                f"cx {c.cx:.1f} cy {c.cy:.1f} (±{s['centre_px']:.2f} px), extrinsics ±{s['rotation_deg']:.3f} deg "
                f"±{s['translation_mm']:.2f} mm, reprojection {self.rms_px:.3f} px RMS"
            )
        return "projector not calibrated yet: " + "; ".join(self.missing)


def _spans(views: list[CalibrationView]) -> dict:
    keys = np.array([v.plane_key() for v in views]) if views else np.zeros((0, 3))
    if not len(keys):
        return {"left_right_deg": 0.0, "up_down_deg": 0.0, "distance_mm": 0.0}
    span = keys.max(axis=0) - keys.min(axis=0)
    return {"left_right_deg": float(span[0]), "up_down_deg": float(span[1]), "distance_mm": float(span[2])}


MOTION_LEFT_RIGHT = "tilt the rig left/right (aim it at the wall's left and right parts)"
MOTION_UP_DOWN = "tilt the rig up/down (aim it higher and lower on the wall)"
MOTION_DISTANCE = "move closer to and further from the wall"


JACKKNIFE_GROUPS = 10


def _std_from_jackknife(samples: list[tuple[np.ndarray, np.ndarray]], k: np.ndarray, e: np.ndarray) -> dict:
    n = len(samples)
    ks = np.array([[s[0][0, 0], s[0][1, 1], s[0][0, 2], s[0][1, 2]] for s in samples])
    rot = np.array([cv2.Rodrigues(s[1][:3, :3] @ e[:3, :3].T)[0].reshape(3) for s in samples])
    tr = np.array([s[1][:3, 3] for s in samples])

    def jk(x):
        return np.sqrt((n - 1) / n * np.sum((x - x.mean(axis=0)) ** 2, axis=0))

    sk, sr, st = jk(ks), jk(rot), jk(tr)
    return {
        "fx": float(sk[0]),
        "fy": float(sk[1]),
        "cx": float(sk[2]),
        "cy": float(sk[3]),
        "focal_rel": float(max(sk[0] / k[0, 0], sk[1] / k[1, 1])),
        "centre_px": float(max(sk[2], sk[3])),
        "rotation_deg": float(math.degrees(sr.max())),
        "translation_mm": float(st.max()),
        "translation_x_mm": float(st[0]),
        "translation_y_mm": float(st[1]),
        "translation_z_mm": float(st[2]),
    }


def calibrate_projector(
    views: list[CalibrationView],
    camera: Intrinsics,
    projector_size: tuple[int, int],
    config: SelfCalConfig | None = None,
) -> SelfCalResult:
    """Estimate and test the projector's calibration from ``views`` (see the module docstring).

    Never raises for too little data: the result then says what is missing."""
    cfg = config or SelfCalConfig()
    size = (int(projector_size[0]), int(projector_size[1]))
    views = [v for v in views if len(v.projector_px) >= cfg.min_points]
    spans = _spans(views)
    missing = []
    if spans["left_right_deg"] < cfg.min_tilt_span_deg:
        missing.append(MOTION_LEFT_RIGHT)
    if spans["up_down_deg"] < cfg.min_tilt_span_deg:
        missing.append(MOTION_UP_DOWN)
    if spans["distance_mm"] < cfg.min_distance_span_mm:
        missing.append(MOTION_DISTANCE)
    if len(views) < cfg.min_views:
        missing.append(
            f"keep the markers in view while moving ({len(views)} of {cfg.min_views} views so far)"
        )
    if len(views) < 3:
        return SelfCalResult(None, False, missing, views=len(views), spans=spans)
    problem = _Problem(views)
    starts = []
    k0 = zhang_intrinsics([estimate_homography(v.wall_mm, v.projector_px) for v in views], size)
    if k0 is not None:
        try:
            starts.append(("zhang", k0, extrinsics_from_views(k0, views, size)))
        except (GeometryError, np.linalg.LinAlgError, ConfigError):
            pass
    res = resection(views)
    if res is not None:
        starts.append(("resection", *res))
    best = None
    for name, k, e in starts:
        k, e, cost = _bundle_adjust(problem, k, e)
        if np.isfinite(cost) and (best is None or cost < best[3]):
            best = (name, k, e, cost)
    if best is None:
        return SelfCalResult(None, False, missing or [MOTION_DISTANCE], views=len(views), spans=spans)
    name, k, e, _ = best
    # drop gross outliers once (a marker corner mis-measured at a tag's edge), then refit
    r = problem.residuals(k, e).reshape(-1, 2)
    err = np.linalg.norm(r, axis=1)
    rms = float(np.sqrt(np.mean(err**2)))
    bad = err > max(1.0, 5.0 * rms)
    if bad.any():
        problem.keep[np.flatnonzero(problem.keep)[bad]] = False
        k, e, _ = _bundle_adjust(problem, k, e)
    r = problem.residuals(k, e)
    rms = float(np.sqrt(np.mean(r.reshape(-1, 2) ** 2) * 2.0))  # RMS of the 2D error
    # delete-a-group jackknife over at most JACKKNIFE_GROUPS groups of views (interleaved in
    # time, so each group spans the motion): the same estimate as leaving out one view at a
    # time, at a bounded cost
    groups = min(len(views), JACKKNIFE_GROUPS)
    samples = []
    for g in range(groups):
        sub = problem.subset(problem.view % groups != g)
        ki, ei, _ = _bundle_adjust(sub, k, e, iterations=10)
        samples.append((ki, ei))
    std = _std_from_jackknife(samples, k, e)
    # an uncertain parameter names the motion that would pin it down
    if std["focal_rel"] > cfg.max_focal_rel_std or std["translation_z_mm"] > cfg.max_translation_std_mm:
        if MOTION_DISTANCE not in missing:
            missing.append(MOTION_DISTANCE)
    if std["cx"] > cfg.max_centre_std_px or std["fx"] / k[0, 0] > cfg.max_focal_rel_std:
        if MOTION_LEFT_RIGHT not in missing:
            missing.append(MOTION_LEFT_RIGHT)
    if std["cy"] > cfg.max_centre_std_px or std["fy"] / k[1, 1] > cfg.max_focal_rel_std:
        if MOTION_UP_DOWN not in missing:
            missing.append(MOTION_UP_DOWN)
    if std["rotation_deg"] > cfg.max_rotation_std_deg or std["translation_mm"] > cfg.max_translation_std_mm:
        if not missing:
            missing.append("keep moving: tilt the rig both ways and change the distance")
    if rms > cfg.max_rms_px:
        missing.append(
            f"the views disagree ({rms:.2f} px RMS): was the rig bumped or the zoom changed while collecting?"
        )
    intr = Intrinsics(float(k[0, 0]), float(k[1, 1]), float(k[0, 2]), float(k[1, 2]), *size)
    cal = ProjectorCalibration(
        intr,
        e,
        camera,
        rms,
        {kk: std[kk] for kk in ("fx", "fy", "cx", "cy", "rotation_deg", "translation_mm")},
        len(views),
    )
    return SelfCalResult(cal, not missing, missing, rms, len(views), spans, std, name)


# ---------------------------------------------------------------------------------------------
# Collecting views from a running session


class SelfCalibrator:
    """Collects :class:`CalibrationView` s as the rig moves and solves when asked.

    A view is kept when its wall plane, as the camera sees it, is new (see
    :class:`SelfCalConfig`); past ``max_views`` the most redundant view (the one closest to
    another) gives way.
    """

    def __init__(
        self, camera: Intrinsics, projector_size: tuple[int, int], config: SelfCalConfig | None = None
    ):
        self.camera = camera
        self.projector_size = (int(projector_size[0]), int(projector_size[1]))
        self.config = config or SelfCalConfig()
        self.views: list[CalibrationView] = []
        self._keys: list[np.ndarray] = []
        self.added_since_solve = 0
        self.seen = 0

    def _distance(self, a: np.ndarray, b: np.ndarray) -> float:
        c = self.config
        return float(max(abs(a[0] - b[0]), abs(a[1] - b[1]), abs(a[2] - b[2]) / c.novelty_mm_per_deg))

    def add(self, view: CalibrationView) -> bool:
        """Offer a view; ``True`` when it was kept."""
        self.seen += 1
        if len(view.projector_px) < self.config.min_points:
            return False
        key = view.plane_key()
        if self._keys and min(self._distance(key, k) for k in self._keys) < self.config.novelty_deg:
            return False
        self.views.append(view)
        self._keys.append(key)
        self.added_since_solve += 1
        if len(self.views) > self.config.max_views:
            keys = np.array(self._keys)
            d = np.full(len(keys), np.inf)
            for i in range(len(keys)):
                for j in range(len(keys)):
                    if i != j:
                        d[i] = min(d[i], self._distance(keys[i], keys[j]))
            drop = int(np.argmin(d[:-1]))  # never the view just added
            del self.views[drop]
            del self._keys[drop]
        return True

    def clear(self) -> None:
        self.views, self._keys, self.added_since_solve = [], [], 0

    def solve(self) -> SelfCalResult:
        self.added_since_solve = 0
        return calibrate_projector(self.views, self.camera, self.projector_size, self.config)


def save_views(views: list[CalibrationView], path: str | Path, camera: Intrinsics, projector_size) -> Path:
    """Write views as a JSON document (``mpar_calibration_views: 1``) atomically."""
    doc = {
        "mpar_calibration_views": 1,
        "camera": camera.to_dict(),
        "projector": {"width": int(projector_size[0]), "height": int(projector_size[1])},
        "views": [v.to_dict() for v in views],
    }
    return atomic_write_text(path, json.dumps(doc))


def load_views(path: str | Path) -> tuple[list[CalibrationView], Intrinsics, tuple[int, int]]:
    """``(views, camera, projector_size)`` from :func:`save_views`' file; ``ConfigError`` otherwise."""
    from .fileio import read_json

    d = read_json(Path(path), "calibration views file")
    if not isinstance(d, dict) or d.get("mpar_calibration_views") != 1:
        raise ConfigError(f"{path}: not an MPAR calibration views file")
    try:
        cam = Intrinsics.from_dict(d["camera"])
        size = (int(d["projector"]["width"]), int(d["projector"]["height"]))
        views = [CalibrationView.from_dict(v) for v in d["views"]]
    except (KeyError, TypeError) as e:
        raise ConfigError(f"{path}: malformed calibration views file ({e})") from None
    return views, cam, size
