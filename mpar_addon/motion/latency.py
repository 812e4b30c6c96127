"""The loop's own latency, measured from what the camera sees of the projector's markers.

The loop is projector -> wall -> camera -> session -> projector.  Its latency ``L`` is the time
from a camera frame's timestamp (taken as the middle of its exposure) to the moment the
projector starts to show the frame computed from it.  It is measured with *probes*: now and then
one projected marker tile is left out of ``blink_frames`` consecutive output frames.  The camera
frames that follow see the tile's contrast (its white quiet zone against its black border, linear
light) drop and return.  With ``L`` the model of what each camera frame sees is exact:

    output frame i (computed from the camera frame stamped tau_i) is shown over
        [tau_i + L, tau_{i+1} + L)
    camera frame j sees the tile's share of its exposure [t_j - e/2, t_j + e/2] during which
        the tile was shown

so ``L`` is the value whose modelled contrast sequence matches the observed one best (a search
over 0..``max_latency_s`` in 0.5 ms steps, all recent probes together).  A switch that falls
inside an exposure shows as a partial contrast, which places it within the frame; a switch
between two exposures only bounds ``L`` to an interval (the middle is taken), so the
resolution is the frame interval minus the exposure where the switch misses every exposure, and
~1 ms where it falls inside one.  The exposure ``e`` is a setting (the camera's exposure time);
unknown, half the frame interval is assumed.

The session calls :meth:`LatencyMeter.plan` before drawing each output frame (which tile to leave
out), :meth:`LatencyMeter.observe` with each camera frame's timestamp and a function measuring a
tile's contrast in it, and reads :attr:`LatencyMeter.latency_s`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

#: probes are fitted over latencies 0..this (s)
MAX_LATENCY_S = 0.4
_GRID_STEP_S = 0.0005


@dataclass
class _Probe:
    tile_id: int
    first_out: int  # index of the first output frame without the tile
    n_out: int  # how many output frames leave it out
    t_frames: list = field(default_factory=list)  # camera frame timestamps (s)
    contrast: list = field(default_factory=list)  # the tile's contrast in each (None: not measured)
    valid: bool = True


class LatencyMeter:
    """Measures the loop latency with marker probes (see the module docstring).

    Args:
        probe_every: output frames between probes once measured (a tile blinks once per probe).
        warmup_probes: this many probes first, every ``warmup_every`` frames.
        blink_frames: output frames a probed tile is left out of.
        exposure_s: the camera's exposure (``None``: half the frame interval).
        keep_probes: the fit uses this many of the latest probes.
    """

    def __init__(
        self,
        probe_every: int = 30,
        warmup_probes: int = 4,
        warmup_every: int = 6,
        blink_frames: int = 3,
        exposure_s: float | None = None,
        keep_probes: int = 12,
        max_latency_s: float = MAX_LATENCY_S,
    ):
        self.probe_every = int(probe_every)
        self.warmup_probes, self.warmup_every = int(warmup_probes), int(warmup_every)
        self.blink_frames = int(blink_frames)
        self.exposure_s = exposure_s
        self.keep_probes = int(keep_probes)
        self.max_latency_s = float(max_latency_s)
        self._grid = np.arange(0.0, self.max_latency_s + 1e-9, _GRID_STEP_S)
        self._out_t: list[float] = []  # capture timestamp of each output frame
        self._n_out = 0
        self._active: list[_Probe] = []
        self._done: list[_Probe] = []
        self._last_probe_out = -(1 << 30)
        self._tile_since: dict[int, int] = {}  # tile id -> output index since which it is shown
        self._next_tile = 0
        self.latency_s: float | None = None
        self.probes_used = 0
        self.fit_rms = float("nan")

    # -- per frame ----------------------------------------------------------------------------

    def observe(self, t_s: float, contrast_of: Callable[[int], float | None]) -> None:
        """Camera frame stamped ``t_s``: measure the probed tiles' contrast in it."""
        for p in self._active:
            p.t_frames.append(float(t_s))
            p.contrast.append(contrast_of(p.tile_id))
        self._finish()

    def plan(
        self,
        t_capture_s: float,
        tile_ids: list[int],
        contrast_of: Callable[[int], float | None] | None = None,
        may_probe: bool = True,
        eligible: Callable[[], set[int]] | None = None,
    ) -> int | None:
        """The output frame computed from the camera frame stamped ``t_capture_s`` is about to be
        drawn with ``tile_ids``; returns the tile to leave out of it, or ``None``.  A new probe
        takes its tile's contrast in that camera frame (shown throughout it) from ``contrast_of``,
        and only a tile in ``eligible()`` (e.g. one the registration can spare) when given."""
        i = self._n_out
        self._n_out += 1
        self._out_t.append(float(t_capture_s))
        if len(self._out_t) > 4096:  # probes look back a few frames only; keep indices valid
            self._trim()
        shown = set(tile_ids)
        for tid in list(self._tile_since):
            if tid not in shown:
                del self._tile_since[tid]
        for tid in shown:
            self._tile_since.setdefault(tid, i)
        leave_out = None
        for p in self._active:
            if p.tile_id not in shown:
                p.valid = False  # the tile moved: its contrast no longer follows the blink
            elif p.first_out <= i < p.first_out + p.n_out:
                leave_out = p.tile_id
        if leave_out is not None or not may_probe:
            return leave_out
        every = self.warmup_every if len(self._done) < self.warmup_probes else self.probe_every
        if i - self._last_probe_out < every or any(p.first_out + p.n_out > i for p in self._active):
            return None
        busy = {p.tile_id for p in self._active}
        allowed = eligible() if eligible is not None else set(self._tile_since)
        steady = sorted(
            t for t, since in self._tile_since.items() if i - since >= 4 and t not in busy and t in allowed
        )
        if not steady:
            return None
        tid = steady[self._next_tile % len(steady)]
        self._next_tile += 1
        probe = _Probe(tid, i, self.blink_frames)
        probe.t_frames.append(float(t_capture_s))
        probe.contrast.append(None if contrast_of is None else contrast_of(tid))
        self._active.append(probe)
        self._last_probe_out = i
        return tid

    def _trim(self) -> None:
        drop = len(self._out_t) - 1024
        self._out_t = self._out_t[drop:]
        self._n_out -= drop
        self._last_probe_out -= drop
        for p in self._active + self._done:
            p.first_out -= drop
        self._tile_since = {k: v - drop for k, v in self._tile_since.items()}

    def abort(self) -> None:
        """The loop was broken (no frame, a stage failed): drop the probes in flight."""
        self._active = []

    # -- the fit ------------------------------------------------------------------------------

    def _window_frames(self) -> int:
        dt = self._frame_interval()
        return self.blink_frames + int(math.ceil(self.max_latency_s / dt)) + 3

    def _frame_interval(self) -> float:
        t = self._out_t[-17:]
        d = sorted(b - a for a, b in zip(t, t[1:], strict=False) if b > a)  # plain floats: cheap per frame
        return d[len(d) // 2] if d else 1.0 / 30.0

    def _finish(self) -> None:
        n_win = self._window_frames()
        still = []
        new = False
        for p in self._active:
            if not p.valid:
                continue
            if len(p.t_frames) >= n_win:
                self._done.append(p)
                new = True
            else:
                still.append(p)
        self._active = still
        if new:
            self._done = self._done[-self.keep_probes :]
            self._fit()

    def _model(self, p: _Probe, e: float) -> tuple[np.ndarray, np.ndarray] | None:
        """Observed normalised contrast ``(F,)`` and the model ``(F, G)`` over the latency grid."""
        t = np.array(p.t_frames)
        c = np.array([np.nan if v is None else v for v in p.contrast], float)
        ok = np.isfinite(c)
        if ok.sum() < 0.6 * len(c):
            return None
        # the tile is shown before the blink and after it: its contrast then is the reference
        ref = np.concatenate([c[:1], c[-3:]])
        ref = ref[np.isfinite(ref)]
        if ref.size == 0 or np.median(ref) <= 0.02:
            return None
        v = c / float(np.median(ref))
        k0 = p.first_out
        k1 = k0 + p.n_out
        if k0 < 0 or k1 >= len(self._out_t):
            return None
        off0 = self._out_t[k0] + self._grid  # (G,) the tile goes off
        off1 = self._out_t[k1] + self._grid  # and comes back
        if e > 0:
            lo = np.maximum(t[:, None] - e / 2, off0[None])
            hi = np.minimum(t[:, None] + e / 2, off1[None])
            model = 1.0 - np.clip(hi - lo, 0.0, None) / e
        else:
            model = 1.0 - ((t[:, None] >= off0[None]) & (t[:, None] < off1[None]))
        return v[ok], model[ok]

    def _fit(self) -> None:
        e = self.exposure_s if self.exposure_s is not None else 0.5 * self._frame_interval()
        cost = np.zeros_like(self._grid)
        used = 0
        for p in self._done:
            m = self._model(p, e)
            if m is None:
                continue
            v, model = m
            cost += np.sum((np.clip(v, -0.5, 1.5)[:, None] - model) ** 2, axis=0)
            used += 1
        if used < 2:
            return
        best = float(cost.min())
        # the middle of the region within a hair of the minimum (flat where switches miss exposures)
        near = self._grid[cost <= best + 0.02 * used]
        i0 = int(np.argmin(cost))
        run = near[np.abs(near - self._grid[i0]) <= _contiguous_halfwidth(near, self._grid[i0])]
        self.latency_s = float(0.5 * (run.min() + run.max()))
        self.probes_used = used
        self.fit_rms = math.sqrt(best / max(1, sum(len(p.t_frames) for p in self._done)))


def _contiguous_halfwidth(values: np.ndarray, centre: float) -> float:
    """Half-width of the contiguous run of grid ``values`` (sorted, 0.5 ms apart) around ``centre``."""
    i = int(np.argmin(np.abs(values - centre)))
    lo = hi = i
    while lo > 0 and values[lo] - values[lo - 1] <= 1.5 * _GRID_STEP_S:
        lo -= 1
    while hi < len(values) - 1 and values[hi + 1] - values[hi] <= 1.5 * _GRID_STEP_S:
        hi += 1
    return max(centre - values[lo], values[hi] - centre)


def measure_loop_latency(session, source, sink=None, max_frames: int = 300, min_probes: int = 6, clock=None):
    """Run the loop until the session has measured its latency on ``min_probes`` probes (site
    set-up: the worker prints the result), at most ``max_frames`` frames.

    ``session``: a :class:`~mpar_addon.session.ProjectionSession` whose ``display_latency_s`` is
    ``None``; ``source``: ``read() -> Frame | None`` (and ``observe_output`` when closed-loop, as
    the simulators); ``sink``: ``push(frame, meta)`` or ``None``.  Returns ``(latency_s or None,
    probes used, frames run)``.
    """
    meter = session._latency_meter
    if meter is None:
        raise ValueError("the session's latency is fixed (display_latency_s): nothing to measure")
    frames = 0
    while frames < max_frames:
        f = source.read()
        if f is None:
            break
        r = session.step(f.image, f.timestamp_s)
        frames += 1
        if hasattr(source, "observe_output"):
            source.observe_output(r.projector_frame)
        if sink is not None:
            sink.push(r.projector_frame, r.diag.as_dict())
        if meter.latency_s is not None and meter.probes_used >= min_probes:
            break
    return meter.latency_s, meter.probes_used, frames
