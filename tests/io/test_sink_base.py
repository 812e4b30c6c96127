"""The sink base (mpar_addon.io.sink_base): frame check, the one-frame mailbox, latency record,
the output thread's drop-not-queue policy, flush and close."""

from __future__ import annotations

import os
import signal
import threading
import time

import numpy as np
import pytest

from mpar_addon.io.sink_base import LatencyStats, LatestSlot, ThreadedSink, check_frame


def _frame(value: int = 0, size: tuple[int, int] = (64, 48)) -> np.ndarray:
    return np.full((size[1], size[0], 3), value % 256, np.uint8)


class SlowSink(ThreadedSink):
    """Output takes ``delay_s``; records what it output."""

    kind = "slow"

    def __init__(self, delay_s: float, fail_on: int | None = None, **kw) -> None:
        super().__init__(**kw)
        self.delay_s = delay_s
        self.fail_on = fail_on
        self.seen: list[int] = []
        self._start_thread("slow")

    def _output(self, frame_bgr, meta) -> None:
        time.sleep(self.delay_s)
        if meta["seq"] == self.fail_on:
            raise OSError("disk full")
        self.seen.append(int(meta["seq"]))
        self._record_output(meta)


def test_check_frame_shapes() -> None:
    check_frame(_frame())
    for bad in (np.zeros((4, 4), np.uint8), np.zeros((4, 4, 3), np.float32), np.zeros((0, 4, 3), np.uint8)):
        with pytest.raises(ValueError, match=r"\(.*\)"):
            check_frame(bad)
    with pytest.raises(ValueError, match="numpy array"):
        check_frame([[1, 2, 3]])  # type: ignore[arg-type]


def test_latest_slot_replaces_never_queues() -> None:
    slot = LatestSlot()
    assert slot.put(1) == (True, False)
    assert slot.put(2) == (True, True)
    assert slot.take(0.1) == (True, 2)
    assert slot.take(0.01) == (False, None)
    assert not slot.wait_idle(0.01)  # taken but not done
    slot.done()
    assert slot.wait_idle(0.01)
    slot.close()
    assert slot.put(3) == (False, False)


def test_latency_stats_summary() -> None:
    st = LatencyStats(window=10)
    assert st.summary()["median_ms"] is None
    for i in range(20):
        st.record(0.001 * i, t_out_s=100 + i * 0.01)
    s = st.summary()
    assert s["n"] == 10 and s["median_ms"] == pytest.approx(14.5)
    assert s["fps"] == pytest.approx(100.0)
    st.record(float("nan"))
    assert st.summary()["n"] == 10


def test_push_never_blocks_and_drops_when_output_is_slow() -> None:
    sink = SlowSink(0.1)
    durations = []
    for i in range(20):
        t = time.perf_counter()
        assert sink.push(_frame(i), {"t_capture_s": time.monotonic()})
        durations.append(time.perf_counter() - t)
        time.sleep(0.005)
    # never waits for the 0.1 s output (a loaded machine may still delay a push by a few ms)
    assert max(durations) < 0.05 and float(np.median(durations)) < 0.01
    sink.close()
    st = sink.stats()
    assert st["pushed"] == 20 and st["output"] + st["dropped"] == 20
    assert st["dropped"] >= 15
    assert sink.seen[-1] == 20  # close flushed the newest frame
    assert sink.seen == sorted(sink.seen)


def test_drop_false_gives_back_pressure_and_every_frame() -> None:
    sink = SlowSink(0.01, drop=False)
    for i in range(10):
        sink.push(_frame(i))
    sink.close()
    assert sink.seen == list(range(1, 11))
    assert sink.stats()["dropped"] == 0


def test_output_error_does_not_stop_the_sink() -> None:
    sink = SlowSink(0.0, fail_on=2)
    for i in range(4):
        sink.push(_frame(i))
        time.sleep(0.03)
    sink.close()
    st = sink.stats()
    assert st["errors"] == 1 and "disk full" in st["last_error"]
    assert sink.seen == [1, 3, 4]


def test_push_copies_by_default() -> None:
    sink = SlowSink(0.05)
    got = []
    sink._output = lambda f, m: got.append(int(f[0, 0, 0]))  # type: ignore[method-assign]
    frame = _frame(7)
    sink.push(frame)
    frame[:] = 99  # the caller reuses its buffer at once
    sink.close()
    assert got == [7]


def test_threaded_sink_close_is_idempotent_and_refuses_after() -> None:
    sink = SlowSink(0.0)
    sink.close()
    sink.close()
    assert not sink.push(_frame())
    assert sink.stats()["closed"]


def test_many_pushers_are_safe() -> None:
    sink = SlowSink(0.001)
    threads = [threading.Thread(target=lambda: [sink.push(_frame(i)) for i in range(50)]) for _ in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(5)
    sink.close()
    st = sink.stats()
    assert st["pushed"] == 200 and st["output"] + st["dropped"] == 200


def test_signal_handler_style_close_from_main_thread() -> None:
    """close() may run from a signal handler on the main thread while the worker is mid-output."""
    sink = SlowSink(0.05)
    sink.push(_frame(1))
    time.sleep(0.01)
    old = signal.signal(signal.SIGUSR1, lambda *a: sink.close())
    try:
        os.kill(os.getpid(), signal.SIGUSR1)
        time.sleep(0.01)
    finally:
        signal.signal(signal.SIGUSR1, old)
    assert sink.seen == [1] and sink.stats()["closed"]
