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

It returns ``None`` (the predictor then uses vision alone) while the alignment has not converged,
when the source is stalled (no sample for 100 ms) or disconnected, when samples are missing in
the interval (a gap longer than ``max_gap_s``), or when more than ``max_extrapolation_s`` would
have to be extrapolated; :meth:`GyroFusion.diagnostics` says which, and counts each.  Switching
between gyro and vision changes only the extrapolated rotation (both start from the same
measured pose), so a fallback never makes the projection jump.

Translation stays with vision (constant velocity): at 2 m a hand-held rig's few-mm/s hand
shake is mostly rotation, and double-integrating an accelerometer over 100 ms with an
uncalibrated bias of ~0.05 m/s^2 alone would move the picture by ~0.25 mm while its gravity
compensation needs the attitude to 0.1 deg; the accelerometer is read but not used.

Conventions: times in s on the camera frames' clock (gyro times are mapped with the estimated
offset), rates in rad/s, rotations 3x3.
"""

from __future__ import annotations

import collections
import math
import threading

import numpy as np

from .imu_align import ImuAlignment, estimate_alignment, matrix_from_rotvec, visual_rates
from .sources import MotionSource

__all__ = ["GyroFusion", "integrate_rates"]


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

    # -- inputs

    def poll(self) -> None:
        """Take the samples that arrived from the source (called by :meth:`rotation` too)."""
        for s in self.source.read_new():
            self._gyro.append((s.t_s, s.gyro_rad_s))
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
        self._maybe_align(float(t_s))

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
                r, reason = self._integrate(a, float(t0_s), float(t1_s))
            except (ValueError, np.linalg.LinAlgError):  # never into the loop: vision goes on
                r, reason = None, "error"
            if r is not None:
                self.state = "fused"
                self.counts["fused"] += 1
                return r
        self.state = f"vision only: {reason}"
        self.counts[reason] += 1
        return None

    def _integrate(self, a: ImuAlignment, t0: float, t1: float) -> tuple[np.ndarray | None, str]:
        if not self._gyro:
            return None, "no samples"
        # the samples from just before t0 on, and the history the extrapolation models
        # (camera clock = sensor clock - offset)
        t_sensor0 = t0 + a.time_offset_s
        t_oldest = min(t_sensor0, self._gyro[-1][0] - self.ar_history_s)
        recent = []
        for item in reversed(self._gyro):  # newest first: only the samples needed are touched
            recent.append(item)
            if item[0] <= t_oldest:
                break
        recent.reverse()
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
        if p <= 0 or ts[-1] - ts[0] < 4 * p * dt or np.max(np.diff(ts)) > self.max_gap_s:
            return fallback
        grid = np.arange(t_last - (ts[-1] - ts[0]), t_last + 0.5 * dt, dt)
        grid = grid[(grid >= ts[0]) & (grid <= t_last + 1e-12)]
        x = np.stack([np.interp(grid, ts, ws[:, i]) for i in range(3)], axis=1)
        mu = x.mean(axis=0)
        x0 = x - mu
        n_steps = int(math.ceil((t1 - t_last) / dt - 1e-9))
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
        tt = t_last + dt * np.arange(0, n_steps + 1)
        vals = np.vstack([x[-1], pred + mu])
        inc = np.zeros(3)
        for i in range(3):
            tq = np.concatenate([[start], tt[(tt > start) & (tt < t1)], [t1]])
            vq = np.interp(tq, tt, vals[:, i])
            inc[i] = float(np.sum(0.5 * (vq[1:] + vq[:-1]) * np.diff(tq)))
        return inc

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
