"""What every projector-output sink shares: the :class:`Sink` protocol, the one-frame mailbox,
the output thread and the latency record.

Conventions (for every sink, see :mod:`mpar_addon.io.sinks` for the ``meta`` keys):

* A frame is an OpenCV BGR ``uint8`` array ``(H, W, 3)`` (:func:`check_frame`).
* ``push()`` never blocks the caller (unless a sink was built with ``drop=False``): a sink holds
  at most **one** pending frame (:class:`LatestSlot`), a newer push replaces it and the replaced
  frame is counted in ``stats()["dropped"]``.
* Latency is recorded per frame from ``meta["t_capture_s"]`` (:func:`time.monotonic` clock) to
  the moment the frame was handed to the output (:class:`LatencyStats`).

The concrete sinks import this module: :mod:`mpar_addon.io.sinks` (null, folder, tee and
:func:`~mpar_addon.io.sinks.open_sink`), :mod:`mpar_addon.io.http`, :mod:`mpar_addon.io.window`.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from collections import deque
from collections.abc import Mapping
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import SinkError

__all__ = [
    "Sink",
    "QuitSink",
    "PageSink",
    "LatencyStats",
    "LatestSlot",
    "ThreadedSink",
    "check_frame",
]

log = logging.getLogger(__name__)


@runtime_checkable
class Sink(Protocol):
    """What the worker needs from an output."""

    def push(self, frame_bgr: np.ndarray, meta: Mapping[str, Any] | None = None) -> bool:
        """Offer a frame; never blocks; ``True`` if taken."""
        ...

    def close(self) -> None:
        """Flush the pending frame and release the output."""
        ...

    def stats(self) -> dict[str, Any]:
        """Counters and latency summary (see :meth:`ThreadedSink.stats`)."""
        ...


@runtime_checkable
class QuitSink(Protocol):
    """A sink whose output can ask the worker to stop (the projector window: closed, or Esc)."""

    @property
    def quit_requested(self) -> bool:
        """``True`` once the output asked to stop; the worker decides what to do."""
        ...


@runtime_checkable
class PageSink(Protocol):
    """A sink that serves a page the operator opens (the http sink): its address, token included."""

    @property
    def url(self) -> str: ...


def check_frame(frame_bgr: np.ndarray) -> np.ndarray:
    """Return ``frame_bgr`` if it is a ``(H, W, 3)`` uint8 array, else raise ``ValueError``."""
    if not isinstance(frame_bgr, np.ndarray):
        raise ValueError(f"frame must be a numpy array, got {type(frame_bgr).__name__}")
    if frame_bgr.ndim != 3 or frame_bgr.shape[2] != 3 or frame_bgr.dtype != np.uint8:
        raise ValueError(f"frame must be (H, W, 3) uint8 BGR, got {frame_bgr.shape} {frame_bgr.dtype}")
    if frame_bgr.shape[0] == 0 or frame_bgr.shape[1] == 0:
        raise ValueError(f"frame is empty: {frame_bgr.shape}")
    return frame_bgr


class LatencyStats:
    """Thread-safe rolling record of latencies (seconds) and output times, last ``window`` kept."""

    def __init__(self, window: int = 600) -> None:
        self._values: deque[float] = deque(maxlen=window)
        self._times: deque[float] = deque(maxlen=window)
        self._lock = threading.RLock()
        self.count = 0

    def record(self, latency_s: float | None, t_out_s: float | None = None) -> None:
        """Add one output event; ``latency_s`` may be ``None`` when the frame had no timestamp."""
        with self._lock:
            self.count += 1
            self._times.append(time.monotonic() if t_out_s is None else t_out_s)
            if latency_s is not None and math.isfinite(latency_s):
                self._values.append(latency_s)

    def values_s(self) -> np.ndarray:
        """The latencies kept, in seconds, oldest first."""
        with self._lock:
            return np.array(self._values, dtype=np.float64)

    def summary(self) -> dict[str, float | int | None]:
        """``{"n", "last_ms", "median_ms", "p95_ms", "fps"}`` over the kept window."""
        with self._lock:
            vals = np.array(self._values, dtype=np.float64)
            times = list(self._times)
        out: dict[str, float | int | None] = {"n": int(vals.size), "last_ms": None, "median_ms": None}
        out["p95_ms"] = None
        if vals.size:
            out["last_ms"] = float(vals[-1] * 1e3)
            out["median_ms"] = float(np.median(vals) * 1e3)
            out["p95_ms"] = float(np.percentile(vals, 95) * 1e3)
        out["fps"] = None
        if len(times) >= 2 and times[-1] > times[0]:
            out["fps"] = (len(times) - 1) / (times[-1] - times[0])
        return out


class LatestSlot:
    """A one-item mailbox: ``put`` replaces what is waiting, ``take`` waits for an item.

    This is the whole "drop, never queue" policy in one place.  The consumer calls
    :meth:`done` after handling a taken item, so :meth:`wait_idle` can tell when nothing is pending
    or in progress (used to flush on close and for back-pressure).
    """

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._item: Any = None
        self._has = False
        self._busy = False
        self._closed = False

    def put(self, item: Any) -> tuple[bool, bool]:
        """Store ``item``; return ``(accepted, replaced_one)``.  Refused once closed."""
        with self._cond:
            if self._closed:
                return False, False
            replaced = self._has
            self._item, self._has = item, True
            self._cond.notify_all()
            return True, replaced

    def take(self, timeout_s: float | None) -> tuple[bool, Any]:
        """Wait up to ``timeout_s`` for an item; ``(True, item)`` or ``(False, None)``."""
        with self._cond:
            if not self._has and not self._closed:
                self._cond.wait(timeout_s)
            if not self._has:
                return False, None
            item, self._item, self._has = self._item, None, False
            self._busy = True
            return True, item

    def done(self) -> None:
        """The consumer finished the item it took."""
        with self._cond:
            self._busy = False
            self._cond.notify_all()

    def wait_idle(self, timeout_s: float | None) -> bool:
        """Wait until nothing is pending or in progress; ``True`` if so."""
        with self._cond:
            return self._cond.wait_for(lambda: not self._has and not self._busy, timeout_s)

    def close(self) -> None:
        """Refuse further puts and wake every waiter (a pending item can still be taken)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def pending(self) -> bool:
        with self._cond:
            return self._has


class ThreadedSink:
    """Base of the sinks that output on their own thread through a :class:`LatestSlot`.

    Subclasses implement :meth:`_output` (runs on the worker thread, once per frame taken) and may
    override :meth:`_thread_start` (runs first on the worker thread; raise to fail the
    constructor), :meth:`_tick` (runs on the worker thread at least every ``poll_s``) and
    :meth:`_thread_stop`.  They call :meth:`_start_thread` at the end of their constructor.

    ``drop=False`` turns the drop policy into back-pressure for offline runs: ``push`` then waits
    until the previous frame is output, so every frame is written, still with no queue.
    """

    kind = "threaded"

    def __init__(self, *, copy: bool = True, drop: bool = True, poll_s: float = 0.05) -> None:
        self._slot = LatestSlot()
        self._copy = copy
        self._drop = drop
        self._poll_s = poll_s
        # Re-entrant: a signal handler may call close() while the main thread is inside push().
        self._lock = threading.RLock()
        self._pushed = 0
        self._accepted = 0
        self._dropped = 0
        self._errors = 0
        self._last_error: str | None = None
        self._closed = False
        self._stop = threading.Event()
        self._ready = threading.Event()
        self._start_error: BaseException | None = None
        self._thread: threading.Thread | None = None
        self.latency = LatencyStats()

    # -- caller side -----------------------------------------------------------------------------
    def push(self, frame_bgr: np.ndarray, meta: Mapping[str, Any] | None = None) -> bool:
        """Offer one frame; returns at once (see the module docstring for the policy)."""
        try:
            check_frame(frame_bgr)
        except ValueError as exc:
            self._note_error(f"push: {exc}")
            return False
        with self._lock:
            if self._closed:
                return False
            self._pushed += 1
            seq = self._pushed
        m = dict(meta) if meta else {}
        m.setdefault("seq", seq)
        m["push_index"] = seq  # the sink's own strictly increasing number, whatever "seq" says
        m["t_push_s"] = time.monotonic()
        if not self._drop:
            self._wait_idle(None)
        frame = self._prepare(frame_bgr, m)
        accepted, replaced = self._slot.put((frame, m))
        with self._lock:
            if accepted:
                self._accepted += 1
            if replaced:
                self._dropped += 1
        return accepted

    def close(self, timeout_s: float = 5.0) -> None:
        """Output the pending frame (waiting up to ``timeout_s``), stop the thread, release."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._slot.close()
        self._wait_idle(timeout_s)
        self._stop.set()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(timeout_s)
            if self._thread.is_alive():
                log.warning("%s: output thread did not stop within %.1f s", self.kind, timeout_s)

    def stats(self) -> dict[str, Any]:
        """Counters (pushed, accepted, dropped, output, errors) and the latency summary."""
        with self._lock:
            out: dict[str, Any] = {
                "kind": self.kind,
                "pushed": self._pushed,
                "accepted": self._accepted,
                "dropped": self._dropped,
                "output": self.latency.count,
                "errors": self._errors,
                "last_error": self._last_error,
                "closed": self._closed,
            }
        out["latency"] = self.latency.summary()
        return out

    def __enter__(self) -> ThreadedSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- worker side -----------------------------------------------------------------------------
    def _start_thread(self, name: str, start_timeout_s: float = 10.0) -> None:
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()
        if not self._ready.wait(start_timeout_s):
            self._stop.set()
            raise SinkError(f"{self.kind}: output did not start within {start_timeout_s:.0f} s")
        if self._start_error is not None:
            self._thread.join(2.0)
            err = self._start_error
            if isinstance(err, SinkError):
                raise err
            raise SinkError(f"{self.kind}: cannot start output: {err}") from err

    def _run(self) -> None:
        try:
            self._thread_start()
        except BaseException as exc:  # reported to the constructor, which raises it
            self._start_error = exc
            self._ready.set()
            return
        self._ready.set()
        try:
            while True:
                got, item = self._slot.take(self._poll_s)
                if got:
                    frame, meta = item
                    try:
                        self._output(frame, meta)
                    except Exception as exc:  # an output fault must not kill the worker loop
                        self._note_error(f"output: {exc}")
                    finally:
                        self._slot.done()
                try:
                    self._tick()
                except Exception as exc:
                    self._note_error(f"tick: {exc}")
                if self._stop.is_set() and not self._slot.pending:
                    break
        finally:
            try:
                self._thread_stop()
            except Exception as exc:
                self._note_error(f"stop: {exc}")

    def _wait_idle(self, timeout_s: float | None) -> bool:
        """Wait until no frame is pending or being output (gives up if the thread died)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while not self._slot.wait_idle(0.05):
            if self._thread is None or not self._thread.is_alive():
                return False
            if deadline is not None and time.monotonic() >= deadline:
                return False
        return True

    def _record_output(self, meta: Mapping[str, Any], t_out_s: float | None = None) -> float:
        """Record that ``meta``'s frame reached the output now; return the output time."""
        t = time.monotonic() if t_out_s is None else t_out_s
        t_cap = meta.get("t_capture_s")
        lat = (t - float(t_cap)) if isinstance(t_cap, int | float) else None
        self.latency.record(lat, t)
        return t

    def _note_error(self, message: str) -> None:
        with self._lock:
            self._errors += 1
            first = self._errors == 1 or message != self._last_error
            self._last_error = message
        if first:
            log.warning("%s: %s", self.kind, message)

    def _prepare(self, frame_bgr: np.ndarray, meta: dict[str, Any]) -> np.ndarray | None:
        """Hook (caller's thread): what of the frame to keep for :meth:`_output`; a copy by default."""
        return frame_bgr.copy() if self._copy else frame_bgr

    def _thread_start(self) -> None:
        """Hook: open the output on the worker thread."""

    def _tick(self) -> None:
        """Hook: periodic work on the worker thread (event pumping)."""

    def _thread_stop(self) -> None:
        """Hook: release the output on the worker thread."""

    def _output(self, frame_bgr: np.ndarray, meta: dict[str, Any]) -> None:
        raise NotImplementedError
