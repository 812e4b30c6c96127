import numpy as np
import pytest

from mpar_addon.motion.latency import LatencyMeter


def simulate(
    latency_s, exposure_s=0.012, jitter_s=0.0, assumed_exposure_s="true", frames=200, seed=0, fps=30.0
):
    """A loop with a known latency: output i (from camera frame i) is shown from t_i + latency +
    jitter; a camera frame's tile contrast is the share of its exposure the tile was shown."""
    rng = np.random.default_rng(seed)
    meter = LatencyMeter(exposure_s=exposure_s if assumed_exposure_s == "true" else assumed_exposure_s)
    tiles = [540, 541, 542, 543]
    starts, hidden = [], []  # per output: display start, tile left out

    def contrast_at(t, tid):
        lo, hi = t - exposure_s / 2, t + exposure_s / 2
        grid = np.linspace(lo, hi, 41)
        shown = []
        for x in grid:
            i = int(np.searchsorted(starts, x, side="right")) - 1
            shown.append(i < 0 or hidden[i] != tid)
        return 0.4 * float(np.mean(shown)) + float(rng.normal(0, 0.004))

    for j in range(frames):
        t = j / fps
        meter.observe(t, lambda tid, t=t: contrast_at(t, tid))
        leave = meter.plan(t, tiles, lambda tid, t=t: contrast_at(t, tid))
        s = t + latency_s + rng.uniform(-jitter_s, jitter_s)
        starts.append(max(s, starts[-1] + 1e-4) if starts else s)
        hidden.append(leave)
    return meter


@pytest.mark.parametrize("latency_s", [1 / 30, 2 / 30, 0.1, 0.05, 0.0833])
def test_latency_is_measured_within_a_millisecond_or_two(latency_s):
    m = simulate(latency_s)
    assert m.latency_s is not None and m.probes_used >= 2
    assert abs(m.latency_s - latency_s) < 0.002


@pytest.mark.parametrize("latency_s", [1 / 30, 2 / 30, 0.1])
def test_with_jitter_and_an_assumed_exposure(latency_s):
    m = simulate(latency_s, jitter_s=0.003, assumed_exposure_s=None, exposure_s=0.012, seed=3)
    assert abs(m.latency_s - latency_s) < 0.004


def test_a_switch_between_exposures_gives_the_middle_of_the_interval():
    # 1 ms exposures: every switch misses them, so only an interval of ~a frame is known
    m = simulate(0.05, exposure_s=0.001)
    assert abs(m.latency_s - 0.05) <= 1 / 60 + 0.001


def test_nothing_measured_without_probes_seen():
    m = LatencyMeter()
    for j in range(100):
        m.observe(j / 30, lambda tid: None)
        m.plan(j / 30, [540, 541], lambda tid: None)
    assert m.latency_s is None
    m2 = LatencyMeter()
    for j in range(100):  # no tiles to probe
        m2.observe(j / 30, lambda tid: 0.4)
        assert m2.plan(j / 30, []) is None
    assert m2.latency_s is None


def test_measure_loop_latency_on_the_timed_simulator():
    from mpar_addon.motion.latency import measure_loop_latency
    from mpar_addon.session import ProjectionSession, SessionConfig
    from mpar_addon.sim.rig import default_layout
    from mpar_addon.sim.timing import TimedSimSource
    from mpar_addon.sim.trajectories import make_trajectory

    layout = default_layout()
    src = TimedSimSource(make_trajectory("still"), frames=60, latency_s=0.08, seed=2)
    session = ProjectionSession(layout, (1920, 1080), src.rig.camera)
    pushed = []

    class Sink:
        def push(self, frame, meta):
            pushed.append(meta["latency_source"])

    lat, probes, frames = measure_loop_latency(session, src, Sink(), max_frames=60, min_probes=2)
    assert lat is not None and abs(lat - 0.08) < 0.004 and probes >= 2 and frames == len(pushed) < 60
    fixed = ProjectionSession(
        layout, (1920, 1080), src.rig.camera, config=SessionConfig(display_latency_s=0.05)
    )
    with pytest.raises(ValueError, match="fixed"):
        measure_loop_latency(fixed, src)
