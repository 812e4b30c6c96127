"""Gyro-aided prediction: the camera's rotation from a capture time to a display time, from the gyro.

Vision measures the rig's pose at each camera frame's capture time ``t_k``; the frame computed
from it is shown at ``t_d`` (50-100 ms later).  A gyro on the rig keeps measuring after ``t_k``,
so the rotation over most of ``[t_k, t_d]`` is *measured*, not extrapolated, and only the last
few milliseconds (the sensor's own latency plus the time between computing the frame and showing
it) are extrapolated, from the latest rates.  :class:`GyroFusion` does this:

* it reads a :class:`~mpar_addon.motion.sources.MotionSource` (polled, never waited on);
* it learns the IMU-to-camera rotation, the clock offset and the gyro bias from the vision poses
  it is given (:meth:`GyroFusion.add_vision_pose`) with
  :func:`~mpar_addon.motion.imu_align.estimate_alignment`: first over the whole offset range,
  then every ``realign_every_s`` over the last ``window_s`` around the current offset, which
  also tracks a drifting bias; the estimate runs on a background thread so the loop never waits;
* :meth:`GyroFusion.rotation` (``fn(t0_s, t1_s) -> camera0_from_camera1 (3, 3) | None``, the
  rotation source of :class:`mpar_addon.motion.predict.PosePredictor`) integrates the aligned,
  bias-corrected rates over ``[t0, t_last]`` (piecewise linear between samples, composed on
  SO(3)) and continues the rates over ``(t_last, t1]`` with an autoregressive model fitted to
  the last second of rates (hand tremor is narrow-band: a straight-line extension of a 7-10 Hz
  tremor over 30-50 ms overshoots it by about its own amplitude).

:meth:`GyroFusion.rotation` falls back to vision while the alignment has not converged (it
returns ``None``: the predictor's own filter), when the source is stalled (no sample for
100 ms) or disconnected, when samples are missing in the interval (a gap longer than
``max_gap_s``), or when more than ``max_extrapolation_s`` would have to be extrapolated;
:meth:`GyroFusion.diagnostics` says which (``"vision only: stalled"``...) and counts each.  The
fallback never jumps: it extrapolates at an angular velocity that starts from the gyro's last
smoothed rate and is then corrected by the vision rotations (the vision-only predictor's
alpha-beta filter), instead of switching to a lagging vision estimate; when the gyro comes back
its rotation is blended in over ``ramp_s`` (0.2 s).  Translation likewise (below).

Translation: :meth:`GyroFusion.translation` (the predictor's translation source) predicts the
camera centre's move from a velocity filtered with the accelerometer: an alpha-beta filter
whose motion model between two camera frames is the measured acceleration (rotated into the wall
frame with the camera's attitude, gravity removed along the wall frame's -y, which must be
vertical) and whose correction is the vision position, with a third gain learning the
accelerometer's bias in the wall frame.  A walker's 1.5-2 Hz bob and changes of speed then do
not lag as a constant-velocity extrapolation does, and the double integration only spans the
latency (an uncorrected bias of 0.05 m/s^2 moves the picture by 0.1 mm over 67 ms).  Without
accelerometer samples, or when they stall, the predictor's own velocity is used.

Conventions: times in s on the camera frames' clock (gyro times are mapped with the estimated
offset), rates in rad/s, rotations 3x3.
"""

from __future__ import annotations

import collections
import math
import threading

import numpy as np

from .imu_align import (
    ImuAlignment,
    estimate_alignment,
    gyro_interval_means,
    matrix_from_rotvec,
    rotvec_from_matrix,
    visual_rates,
)
from .sources import MotionSource

GRAVITY_M_S2 = 9.81

__all__ = ["GyroFusion", "integrate_rates"]


def _double_integral(t: np.ndarray, acc: np.ndarray, t0: float, t1: float) -> tuple[np.ndarray, np.ndarray]:
    """``(dv, dp)``: the velocity change ``int a`` and the displacement ``int int a`` (with zero
    start velocity) over ``[t0, t1]`` of accelerations ``(N, 3)`` linear between times ``(N,)``."""
    inside = (t > t0) & (t < t1)
    tb = np.concatenate([[t0], t[inside], [t1]])
    ab = np.stack([np.interp(tb, t, acc[:, i]) for i in range(3)], axis=1)
    h = np.diff(tb)[:, None]
    dv_steps = 0.5 * (ab[1:] + ab[:-1]) * h
    v_before = np.vstack([np.zeros(3), np.cumsum(dv_steps, axis=0)[:-1]])
    dp = np.sum(v_before * h + (ab[:-1] / 3.0 + ab[1:] / 6.0) * h * h, axis=0)  # exact for linear a
    return dv_steps.sum(axis=0), dp


def integrate_rates(t_s: np.ndarray, omega_rad_s: np.ndarray, t0_s: float, t1_s: float) -> np.ndarray:
    """``camera0_from_camera1`` (3x3): body rates ``(N, 3)`` at times ``(N,)`` integrated over
    ``[t0_s, t1_s]`` (inside the samples' span), linear between samples, composed on SO(3)."""
    t = np.asarray(t_s, dtype=np.float64)
    w = np.asarray(omega_rad_s, dtype=np.float64)
    if w.ndim != 2 or w.shape[1] != 3 or len(w) != len(t):
        raise ValueError(f"omega_rad_s must have shape (N, 3) with N = {len(t)}, got {w.shape}")
    if t1_s <= t0_s:
        return np.eye(3)
    # breakpoints: t0, the samples strictly inside, t1; rates interpolated at each
    inside = (t > t0_s) & (t < t1_s)
    tb = np.concatenate([[t0_s], t[inside], [t1_s]])
    wb = np.stack([np.interp(tb, t, w[:, i]) for i in range(3)], axis=1)
    steps = 0.5 * (wb[1:] + wb[:-1]) * np.diff(tb)[:, None]
    r = np.eye(3)
    for m in matrix_from_rotvec(steps):
        r = r @ m
    return r


class GyroFusion:
    """The gyro as the rotation source of the display-time predictor (see the module docstring).

    Args:
        source: the motion source.
        alignment: a known alignment (skips the estimation; it is still refined unless
            ``realign_every_s`` is 0).
        window_s: how much history the alignment uses (s).
        min_align_s: the first alignment is tried once this much vision and gyro history exists.
        realign_every_s: re-estimate this often (s; 0: never after the first success).
        max_gap_s: a longer gap between two gyro samples in an interval: vision only.
        max_extrapolation_s: extrapolating the gyro further than this: vision only.
        rate_window_s: without a rate model, the extrapolated rate is the mean over this last span.
        ar_order, ar_step_s, ar_history_s: the rate model beyond the last sample (see
            :meth:`_extrapolate`; ``ar_order=0``: hold the mean rate).
        stride: visual rates are taken between poses this many frames apart (noise / stride).
        background: run the alignment on a thread (``False``: inline, reproducible; for tests
            and benches).
        use_accel: predict translation with the accelerometer (:meth:`translation`).
        accel_gains: ``(alpha, beta, gamma)`` of the velocity filter: position, velocity and
            accelerometer-bias gains.
        ramp_s: when the sensor comes back, its terms are blended in over this long (s).
        fallback_rate_s: the rate a stall continues with is a line fitted to the gyro over this
            last span, taken at its end.
    """

    def __init__(
        self,
        source: MotionSource,
        alignment: ImuAlignment | None = None,
        window_s: float = 20.0,
        min_align_s: float = 6.0,
        realign_every_s: float = 5.0,
        max_gap_s: float = 0.02,
        max_extrapolation_s: float = 0.08,
        rate_window_s: float = 0.008,
        ar_order: int = 32,
        ar_step_s: float = 0.004,
        ar_history_s: float = 1.0,
        stride: int = 3,
        background: bool = True,
        use_accel: bool = True,
        accel_gains: tuple[float, float, float] = (0.5, 0.1, 0.005),
        ramp_s: float = 0.2,
        fallback_rate_s: float = 0.25,
    ):
        self.source = source
        self.alignment = alignment if alignment is not None and alignment.converged else None
        self._seed_alignment = alignment
        self.window_s = float(window_s)
        self.min_align_s = float(min_align_s)
        self.realign_every_s = float(realign_every_s)
        self.max_gap_s = float(max_gap_s)
        self.max_extrapolation_s = float(max_extrapolation_s)
        self.rate_window_s = float(rate_window_s)
        self.ar_order, self.ar_step_s, self.ar_history_s = (
            int(ar_order),
            float(ar_step_s),
            float(ar_history_s),
        )
        self.stride = int(stride)
        self.background = bool(background)
        self._gyro: collections.deque = collections.deque()  # (t_sensor_s, gyro (3,)), increasing t
        self._poses: collections.deque = collections.deque()  # (t_s, R (3,3))
        self._last_align_t: float | None = None
        self._job: threading.Thread | None = None
        self._lock = threading.Lock()
        self.last_attempt: ImuAlignment | None = None
        self.counts = collections.Counter()
        self.state = "aligning"
        self.use_accel = bool(use_accel)
        self.accel_gains = tuple(float(g) for g in accel_gains)
        self._vel: dict | None = None  # the accelerometer-aided velocity filter's state
        self._rate: dict | None = None  # the fallback's angular-velocity filter (see _update_rate)
        self.ramp_s = float(ramp_s)
        self.fallback_rate_s = float(fallback_rate_s)
        self.fallback_gains = (0.6, 0.4)  # the vision-only predictor's defaults (PosePredictor)
        self._fused_since: float | None = None
        self._fallback_shown = False
        self._accel_since: float | None = None
        self.translation_state = "vision"

    # -- inputs

    def poll(self) -> None:
        """Take the samples that arrived from the source (called by :meth:`rotation` too)."""
        for s in self.source.read_new():
            self._gyro.append((s.t_s, s.gyro_rad_s, s.accel_m_s2))
        if self._gyro:
            horizon = self._gyro[-1][0] - self.window_s - 1.0
            while self._gyro and self._gyro[0][0] < horizon:
                self._gyro.popleft()

    def add_vision_pose(self, t_s: float, wall3d_from_camera3d: np.ndarray) -> None:
        """A pose measured by vision (capture time ``t_s``, camera clock; 4x4 or 3x3): feeds the
        alignment, which is re-estimated when due."""
        m = np.asarray(wall3d_from_camera3d, dtype=np.float64)
        if m.shape not in ((4, 4), (3, 3)):
            raise ValueError(f"wall3d_from_camera3d must be (4, 4) or (3, 3), got {m.shape}")
        if not np.all(np.isfinite(m)) or (self._poses and t_s <= self._poses[-1][0]):
            return
        self._poses.append((float(t_s), m[:3, :3].copy()))
        while self._poses and self._poses[0][0] < t_s - self.window_s:
            self._poses.popleft()
        self.poll()
        try:
            self._maybe_align(float(t_s))
            self._update_rate(float(t_s), m[:3, :3])
            if m.shape == (4, 4):
                self._update_velocity(float(t_s), m)
        except (ValueError, np.linalg.LinAlgError):  # never into the loop: vision goes on
            self.counts["error"] += 1
            self._vel = None

    def _maybe_align(self, t_s: float) -> None:
        if self._job is not None and self._job.is_alive():
            return
        if self._poses[-1][0] - self._poses[0][0] < self.min_align_s or len(self._gyro) < 20:
            return
        if self._last_align_t is not None:
            every = self.realign_every_s if self.alignment is not None else 1.0
            if every <= 0 or t_s - self._last_align_t < every:
                return
        self._last_align_t = t_s
        poses = list(self._poses)
        gyro = list(self._gyro)
        guess = self.alignment or self._seed_alignment
        if self.background:
            self._job = threading.Thread(target=self._align, args=(poses, gyro, guess), daemon=True)
            self._job.start()
        else:
            self._align(poses, gyro, guess)

    def _align(self, poses, gyro, guess: ImuAlignment | None) -> None:
        t = np.array([p[0] for p in poses])
        r = np.array([p[1] for p in poses])
        t0, t1, w = visual_rates(t, r, stride=self.stride)
        keep = (t1 - t0) < 1.5 * self.stride * np.median(np.diff(t))  # no pairs across a gap
        gt = np.array([g[0] for g in gyro])
        g = np.array([g[1] for g in gyro])
        kw = {}
        if guess is not None:  # narrow search around the known offset: cheap
            kw = {"offset_guess_s": guess.time_offset_s, "max_offset_s": 0.01}
        try:
            est = estimate_alignment(t0[keep], t1[keep], w[keep], gt, g, **kw)
        except ValueError:
            self.counts["alignment_failed"] += 1
            return
        with self._lock:
            self.last_attempt = est
            if est.converged:
                self.alignment = est
                self.counts["alignments"] += 1

    # -- the rotation source

    def rotation(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """``camera0_from_camera1`` (3x3) between camera-clock times ``t0_s`` and ``t1_s``, or
        ``None`` when the gyro cannot cover the interval (see the module docstring)."""
        self.poll()
        t0, t1 = float(t0_s), float(t1_s)
        with self._lock:
            a = self.alignment
        st = self.source.stats()
        reason = None
        if a is None:
            reason = "aligning"
        elif st.get("disconnected"):
            reason = "disconnected"
        elif st.get("stalled"):
            reason = "stalled"
        else:
            try:
                r, reason = self._integrate(a, t0, t1)
            except (ValueError, np.linalg.LinAlgError):  # never into the loop: vision goes on
                r, reason = None, "error"
            if r is not None:
                self.state = "fused"
                self.counts["fused"] += 1
                fallback = self._rate_increment(t0, t1)
                if self._fused_since is None:
                    # blend only from a fallback that was shown (not from the predictor's own)
                    self._fused_since = t0 if self._fallback_shown and fallback is not None else -math.inf
                w = self._ramp(t0, self._fused_since)
                if fallback is None or w >= 1.0:
                    return r
                # back from a fallback: slide from the rate filter's rotation to the gyro's
                return fallback @ matrix_from_rotvec(w * rotvec_from_matrix(fallback.T @ r))
        self._fused_since = None
        self.state = f"vision only: {reason}"
        self.counts[reason] += 1
        out = None if a is None else self._rate_increment(t0, t1)
        self._fallback_shown = out is not None
        return out

    def _rate_increment(self, t0: float, t1: float) -> np.ndarray | None:
        """The rotation over ``[t0, t1]`` at the rate filter's angular velocity (``None`` when it
        does not hold the pose at ``t0``)."""
        f = self._rate
        if f is None or abs(f["t"] - t0) > 1e-6:
            return None
        return matrix_from_rotvec(f["w"] * (t1 - t0))

    def _update_rate(self, t_s: float, wall_from_camera: np.ndarray) -> None:
        """The angular velocity the fallback extrapolates with: while the gyro covers the frames,
        a line fitted to its rates over the last ``fallback_rate_s`` (a few tremor periods: the
        tremor averages out, the aim's turning stays), taken at the frame's time; without the gyro, the same alpha-beta correction
        from the vision rotations as the vision-only predictor's, starting from that rate, so a
        stall continues from the motion the gyro last saw instead of a lagging vision estimate."""
        a, f = self.alignment, self._rate
        if f is None or not (0.0 < t_s - f["t"] <= 0.25):
            self._rate = {"t": t_s, "r": wall_from_camera.copy(), "w": np.zeros(3), "n": 0}
            return
        dt = t_s - f["t"]
        w = None
        st = self.source.stats()
        if a is not None and not st.get("stalled") and not st.get("disconnected") and self._gyro:
            items = self._samples_between(t_s - self.fallback_rate_s + a.time_offset_s)
            tc = np.array([x[0] for x in items]) - a.time_offset_s
            if (
                len(tc) > 1
                and tc[0] <= t_s - self.fallback_rate_s + self.max_gap_s
                and tc[-1] >= t_s - self.max_gap_s
            ):
                if np.max(np.diff(tc)) <= self.max_gap_s:
                    # a straight line through the last fallback_rate_s of rates, taken at its end:
                    # the tremor averages out, and the aim's turning is not a half-window late
                    rates = a.camera_rates(np.array([x[1] for x in items]))
                    keep = tc >= t_s - self.fallback_rate_s
                    tk, rk = tc[keep] - t_s, rates[keep]
                    design = np.stack([np.ones_like(tk), tk], axis=1)
                    w = np.linalg.lstsq(design, rk, rcond=None)[0][0]
        if w is not None:
            f.update(t=t_s, r=wall_from_camera.copy(), w=w, n=0)
            return
        r_pred = f["r"] @ matrix_from_rotvec(f["w"] * dt)
        res = rotvec_from_matrix(r_pred.T @ wall_from_camera)
        alpha, beta = self.fallback_gains
        f["r"] = r_pred @ matrix_from_rotvec(alpha * res)
        f["w"] = f["w"] + (beta / dt) * res
        f["t"], f["n"] = t_s, f["n"] + 1

    def _integrate(self, a: ImuAlignment, t0: float, t1: float) -> tuple[np.ndarray | None, str]:
        if not self._gyro:
            return None, "no samples"
        # the samples from just before t0 on, and the history the extrapolation models
        # (camera clock = sensor clock - offset)
        t_sensor0 = t0 + a.time_offset_s
        recent = self._samples_between(min(t_sensor0, self._gyro[-1][0] - self.ar_history_s))
        tc_all = np.array([x[0] for x in recent]) - a.time_offset_s
        w_all = a.camera_rates(np.array([x[1] for x in recent]))
        i0 = max(int(np.searchsorted(tc_all, t0, side="right")) - 1, 0)
        tc, w = tc_all[i0:], w_all[i0:]
        if tc[0] > t0 + self.max_gap_s:
            return None, "gap"  # nothing near the capture time
        if len(tc) > 1 and np.max(np.diff(tc)) > self.max_gap_s:
            return None, "gap"
        t_last = float(tc[-1])
        if t1 - t_last > self.max_extrapolation_s:
            return None, "too old"
        if t_last >= t1:
            return integrate_rates(tc, w, t0, t1), ""
        r = integrate_rates(tc, w, t0, t_last) if t_last > t0 else np.eye(3)
        start = max(t_last, t0)
        inc = self._extrapolate(tc_all, w_all, t_last, start, t1)
        return r @ matrix_from_rotvec(inc), ""

    def _extrapolate(
        self, tc: np.ndarray, w: np.ndarray, t_last: float, start: float, t1: float
    ) -> np.ndarray:
        """The rotation vector (rad) over ``[start, t1]`` after the last sample (``start >=
        t_last``): an autoregressive model of each rate axis (``ar_order`` terms on a
        ``ar_step_s`` grid, fitted over the last ``ar_history_s``) continues the rate, which
        follows hand tremor (7-10 Hz, narrow-band) instead of extending it in a straight line;
        where the history is short, has gaps, or the model runs away, the mean rate of the last
        ``rate_window_s`` is held."""
        mean_rate = w[tc >= t_last - self.rate_window_s].mean(axis=0)
        fallback = mean_rate * (t1 - start)
        p, dt = self.ar_order, self.ar_step_s
        span = tc >= t_last - self.ar_history_s
        ts, ws = tc[span], w[span]
        gaps = np.nonzero(np.diff(ts) > self.max_gap_s)[0]
        if len(gaps):  # the model is fitted on the stretch since the last gap
            ts, ws = ts[gaps[-1] + 1 :], ws[gaps[-1] + 1 :]
        if p <= 0 or len(ts) < 2 or ts[-1] - ts[0] < 3 * p * dt:
            return fallback
        # the rates averaged over consecutive ar_step_s bins ending at the last sample (an
        # average, not a point sample: at 1 kHz single samples carry 2.5x the noise of 400 Hz)
        n_bins = int((ts[-1] - ts[0]) / dt)
        centres = t_last - dt / 2.0 - dt * np.arange(n_bins)[::-1]
        x = gyro_interval_means(ts, ws, centres - dt / 2.0, centres + dt / 2.0)
        ok = np.all(np.isfinite(x), axis=1)
        centres, x = centres[ok], x[ok]
        if len(x) < 2 * p:
            return fallback
        mu = x.mean(axis=0)
        x0 = x - mu
        n_steps = int(math.ceil((t1 - centres[-1]) / dt - 1e-9))
        # one least-squares fit per axis: x[n] = sum_j c_j x[n - p + j]
        rows = np.lib.stride_tricks.sliding_window_view(x0[:-1], p, axis=0)  # (M, 3, p)
        y = x0[p:]
        pred = np.empty((n_steps, 3))
        peak = np.max(np.abs(x0), axis=0)
        for i in range(3):
            a_mat = rows[:, i, :]
            gram = a_mat.T @ a_mat
            if peak[i] < 1e-9:  # a constant rate: nothing to model
                pred[:, i] = 0.0
                continue
            gram += (1e-6 * np.trace(gram) / p + 1e-18) * np.eye(p)  # ridge: noise must not ring
            try:
                coef = np.linalg.solve(gram, a_mat.T @ y[:, i])
            except np.linalg.LinAlgError:
                return fallback
            hist = list(x0[-p:, i])
            for k in range(n_steps):
                hist.append(float(np.dot(coef, hist[-p:])))
                pred[k, i] = hist[-1]
            if np.any(np.abs(pred[:, i]) > 2.0 * peak[i] + 1e-9):
                return fallback  # an unstable model: hold the rate instead
        tt = centres[-1] + dt * np.arange(0, n_steps + 1)
        vals = np.vstack([x[-1], pred + mu])
        inc = np.zeros(3)
        for i in range(3):
            tq = np.concatenate([[start], tt[(tt > start) & (tt < t1)], [t1]])
            vq = np.interp(tq, tt, vals[:, i])
            inc[i] = float(np.sum(0.5 * (vq[1:] + vq[:-1]) * np.diff(tq)))
        return inc

    # -- translation: the accelerometer-aided velocity

    def _accel_wall(
        self, a: ImuAlignment, items, wall_from_camera: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Sample times (camera clock) and accelerations in the wall frame (mm/s^2, gravity
        removed) of gyro items ``(t, g, accel)``, with the camera's attitude held."""
        t = np.array([x[0] for x in items]) - a.time_offset_s
        f = np.array([x[2] for x in items], dtype=np.float64)  # IMU frame, m/s^2
        acc = 1000.0 * (f @ a.imu_from_camera3d) @ wall_from_camera.T  # camera -> wall, mm/s^2
        acc[:, 1] -= 1000.0 * GRAVITY_M_S2  # the wall frame's y is up: gravity is -y
        return t, acc

    def _samples_between(self, t_sensor0: float) -> list:
        """The samples from the last one at or before sensor time ``t_sensor0`` to the newest
        (walked from the newest end: only the samples needed are touched)."""
        out = []
        for item in reversed(self._gyro):
            out.append(item)
            if item[0] <= t_sensor0:
                break
        out.reverse()
        return out

    def _update_velocity(self, t_s: float, wall3d_from_camera3d: np.ndarray) -> None:
        """Advance the velocity filter to the pose measured at ``t_s``: the accelerometer carries
        position and velocity from the last pose, the measured position corrects them (an
        alpha-beta filter whose motion model is the measured acceleration, so a change of speed
        does not lag; gamma learns the accelerometer's bias in the wall frame)."""
        a = self.alignment
        p_meas = wall3d_from_camera3d[:3, 3]
        if a is None or not self.use_accel:
            self._vel = None
            return
        v = self._vel
        if v is None or not (0.0 < t_s - v["t"] <= 0.25):
            self._vel = {
                "t": t_s,
                "p": p_meas.copy(),
                "v": None,
                "b": np.zeros(3),
                "r": wall3d_from_camera3d[:3, :3],
            }
            return
        dt = t_s - v["t"]
        items = self._samples_between(v["t"] + a.time_offset_s)
        covered = len(items) >= 2 and all(x[2] is not None for x in items)
        if covered:
            ts, acc = self._accel_wall(a, items, v["r"])
            covered = not (
                ts[0] > v["t"] + self.max_gap_s
                or ts[-1] < t_s - self.max_gap_s
                or np.max(np.diff(ts)) > self.max_gap_s
            )
        if v["v"] is None:  # the second pose: the first velocity is the finite difference
            v.update(t=t_s, p=p_meas.copy(), v=(p_meas - v["p"]) / dt, r=wall3d_from_camera3d[:3, :3])
            return
        if covered:
            dv, dp = _double_integral(ts, acc - v["b"], v["t"], t_s)
        else:  # the accelerometer missed the interval: carry on at constant velocity, vision corrects
            dv, dp = np.zeros(3), np.zeros(3)
        p_pred = v["p"] + v["v"] * dt + dp
        v_pred = v["v"] + dv
        res = p_meas - p_pred
        alpha, beta, gamma = self.accel_gains
        v["p"] = p_pred + alpha * res
        v["v"] = v_pred + (beta / dt) * res
        if covered:
            v["b"] = v["b"] - (gamma / (dt * dt)) * res
        v["t"], v["r"] = t_s, wall3d_from_camera3d[:3, :3]

    def translation(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """The camera centre's displacement (3,) in wall mm from ``t0_s`` to ``t1_s``, or ``None``
        (see :meth:`_translation`)."""
        try:
            return self._translation(float(t0_s), float(t1_s))
        except (ValueError, np.linalg.LinAlgError):  # never into the loop: vision goes on
            self.counts["error"] += 1
            self.translation_state = "vision"
            return None

    def _translation(self, t0_s: float, t1_s: float) -> np.ndarray | None:
        """The camera centre's displacement (3,) in wall mm from ``t0_s`` (the latest pose given
        to :meth:`add_vision_pose`) to ``t1_s``: the filtered velocity times the horizon plus the
        measured acceleration, double-integrated up to the last sample and held beyond it (blended
        in over ``ramp_s`` when the accelerometer comes back).  Without accelerometer coverage
        (stalled, gap) the filtered velocity alone, which vision keeps correcting; ``None`` (the
        predictor then uses its own velocity) before the filter runs."""
        v = self._vel
        a = self.alignment
        t0, t1 = float(t0_s), float(t1_s)
        if v is None or v["v"] is None or a is None or abs(v["t"] - t0) > 1e-6:
            self.translation_state = "vision"
            return None
        coast = v["v"] * (t1 - t0)  # the filtered velocity alone (vision-corrected)
        st = self.source.stats()
        items = (
            [] if st.get("stalled") or st.get("disconnected") else self._samples_between(t0 + a.time_offset_s)
        )
        if len(items) < 2 or any(x[2] is None for x in items):
            return self._coast(coast, t0)
        ts, acc = self._accel_wall(a, items, v["r"])
        acc = acc - v["b"]
        t_last = float(ts[-1])
        if (
            ts[0] > t0 + self.max_gap_s
            or t1 - t_last > self.max_extrapolation_s
            or np.max(np.diff(ts)) > self.max_gap_s
        ):
            return self._coast(coast, t0)
        end = min(t1, t_last)
        dp = np.zeros(3)
        if end > t0:
            dv, dpi = _double_integral(ts, acc, t0, end)
            dp = dpi + dv * (t1 - end)
        if t1 > end:  # beyond the last sample: the recent acceleration held
            a_hold = acc[ts >= t_last - self.rate_window_s].mean(axis=0)
            dp = dp + 0.5 * a_hold * (t1 - end) ** 2
        if self._accel_since is None:
            self._accel_since = t0 if self.translation_state == "velocity" else -math.inf
        w = self._ramp(t0, self._accel_since)
        self.translation_state = "accel"
        return coast + w * dp

    def _coast(self, coast: np.ndarray, t0: float) -> np.ndarray:
        self._accel_since = None
        self.translation_state = "velocity"
        return coast

    def _ramp(self, t0: float, since: float) -> float:
        """The weight of a sensor's term that came back at ``since``: 0 -> 1 over ``ramp_s``."""
        return 1.0 if self.ramp_s <= 0 else min(1.0, max(0.0, (t0 - since) / self.ramp_s))

    # -- reporting

    def diagnostics(self) -> dict:
        """``state`` ("fused", "aligning", "vision only: stalled" ...), the alignment, counts of
        each outcome, and the source's own stats."""
        with self._lock:
            a, last = self.alignment, self.last_attempt
        d = {"state": self.state, "counts": dict(self.counts), "source": self.source.stats()}
        if a is not None:
            d["alignment"] = {
                "imu_from_camera3d": a.imu_from_camera3d.tolist(),
                "time_offset_ms": 1000.0 * a.time_offset_s,
                "gyro_bias_deg_s": np.degrees(a.gyro_bias_rad_s).tolist(),
                "residual_deg_s": math.degrees(a.residual_rad_s),
            }
        elif last is not None:
            d["missing"] = last.missing
        return d

    def close(self) -> None:
        if self._job is not None:
            self._job.join(timeout=2.0)
        self.source.close()
