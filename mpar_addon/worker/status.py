"""The worker's one-line status: what an operator at the wall needs to see at a glance.

One line, refreshed at a steady rate (``interval_s``, default 1 s)::

    fresh  59.8 fps | rms 0.21 px | tags 6 markers 9 | held 0 blank 0 | http: 59.8 fps, lat 9.1 ms (p95 12.0), paint 31.0 ms (p95 40.2), 1 client(s), dropped 0

* the projection state of the last frame (``fresh`` / ``held`` / ``blank`` / ``no camera``),
* frames per second the loop handled over the last interval,
* registration quality: the median reprojection RMS of the wall tags' fit over the interval,
* wall tags and projected markers the last pose rests on,
* how many frames of the interval were held or blank, and how many stale camera frames the
  source dropped so far (a live camera keeps only the newest frame),
* the sink's part (:func:`mpar_addon.io.sinks.format_stats`): output rate, capture -> output
  latency (median and p95), paint latency for the browser page, clients, dropped frames.

On a terminal the line is rewritten in place (``\\r``); otherwise (a log file, a service
journal) one line is written every interval.  Nothing here touches the frame path: the worker
calls :meth:`StatusLine.record` per frame (cheap) and :meth:`StatusLine.tick` once per loop.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Callable, Mapping
from typing import Any, TextIO

from ..io.sinks import format_stats

__all__ = ["StatusLine", "leaves_stats", "lost_frames_message", "outputs_of"]


class StatusLine:
    """Collects per-frame facts and writes one status line every ``interval_s`` seconds.

    Args:
        interval_s: seconds between lines; ``0`` or less disables output (``line()`` still works).
        stream: where to write (default ``sys.stderr``).
        sink_stats: a callable returning the sink's ``stats()`` dict (or ``None``).
        total: frames the run will take, when known (shown as ``n/total``).
        source_dropped: a callable returning how many stale camera frames the source dropped
            (shown as ``camera dropped N`` once there are any).
        clock: the time source (tests pass a fake one).
    """

    def __init__(
        self,
        interval_s: float = 1.0,
        stream: TextIO | None = None,
        sink_stats: Callable[[], Mapping[str, Any] | None] | None = None,
        total: int | None = None,
        clock: Callable[[], float] = time.monotonic,
        source_dropped: Callable[[], int] | None = None,
    ) -> None:
        self.interval_s = float(interval_s) if math.isfinite(interval_s) else 0.0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._sink_stats = sink_stats
        self._source_dropped = source_dropped
        self.total = total
        self._clock = clock
        self._t_last = clock()
        self._written = False
        self.lines = 0
        self.frames = 0
        self.state = "starting"
        self.tags = 0
        self.markers = 0
        self.latency_s: float | None = None  # the session's display latency, last reported
        self.motion = ""
        self._reset_interval()
        self.last_line = ""

    def _reset_interval(self) -> None:
        self._n = 0
        self._held = 0
        self._blank = 0
        self._rms: list[float] = []

    def record(
        self,
        state: str,
        rms_px: float = math.nan,
        tags: int = 0,
        markers: int = 0,
        latency_s: float | None = None,
        motion: str = "",
    ) -> None:
        """One frame handled by the loop: its state, registration figures, the session's display
        latency (``None``: not measured yet) and the motion sensor's state (``""``: none)."""
        if latency_s is not None:
            self.latency_s = float(latency_s)
        self.motion = motion
        self.frames += 1
        self._n += 1
        self.state = state
        if state == "held":
            self._held += 1
        elif state in ("blank", "no camera"):
            self._blank += 1
        if math.isfinite(rms_px):
            self._rms.append(float(rms_px))
        if state == "fresh":
            self.tags, self.markers = int(tags), int(markers)
        elif state in ("blank", "no camera"):
            self.tags = self.markers = 0

    def line(self, elapsed_s: float | None = None) -> str:
        """The status line for the current interval (``elapsed_s``: its length, for the rate)."""
        dt = self._clock() - self._t_last if elapsed_s is None else elapsed_s
        fps = self._n / dt if dt > 0 else 0.0
        parts = [f"{self.state:<9} {fps:5.1f} fps"]
        if self.total:
            parts[0] += f" {self.frames}/{self.total}"
        if self._rms:
            rms = sorted(self._rms)[len(self._rms) // 2]
            parts.append(f"rms {rms:.2f} px")
        else:
            parts.append("rms   -  ")
        parts.append(f"tags {self.tags} markers {self.markers}")
        loop = "loop latency " + ("-" if self.latency_s is None else f"{self.latency_s * 1e3:.0f} ms")
        parts.append(loop + (f", motion {self.motion}" if self.motion else ""))
        held = f"held {self._held} blank {self._blank}"
        if self._source_dropped is not None:
            try:
                dropped = int(self._source_dropped())
            except Exception as exc:  # a status line must never stop the worker
                held += f" (camera stats failed: {exc})"
            else:
                if dropped:
                    held += f" camera dropped {dropped}"
        parts.append(held)
        stats = None
        if self._sink_stats is not None:
            try:
                stats = self._sink_stats()
            except Exception as exc:  # a status line must never stop the worker
                parts.append(f"sink stats failed: {exc}")
        if stats:
            parts.append(format_stats(stats))
        return " | ".join(parts)

    def tick(self, force: bool = False) -> str | None:
        """Write the line if ``interval_s`` has passed (or ``force``); return it when written."""
        now = self._clock()
        dt = now - self._t_last
        if not force and (self.interval_s <= 0 or dt < self.interval_s):
            return None
        text = self.line(dt)
        self.last_line = text
        self._t_last = now
        self._reset_interval()
        if self.interval_s > 0:
            self._write(text)
        return text

    def _write(self, text: str) -> None:
        try:
            if self.tty:
                self.stream.write("\r" + text + "\x1b[K")
            else:
                self.stream.write(text + "\n")
            self.stream.flush()
            self._written = True
            self.lines += 1
        except (OSError, ValueError):  # a closed or broken stderr must not stop the projection
            pass

    def message(self, text: str) -> None:
        """Write a line of its own (a warning) without garbling the in-place status line."""
        try:
            if self.tty and self._written:
                self.stream.write("\r\x1b[K")
            self.stream.write(text + "\n")
            self.stream.flush()
        except (OSError, ValueError):
            pass

    def close(self) -> None:
        """End the in-place line with a newline."""
        if self.tty and self._written:
            try:
                self.stream.write("\n")
                self.stream.flush()
            except (OSError, ValueError):
                pass


# -- what the outputs did, for the summary and the exit status ------------------------------
def leaves_stats(stats: dict) -> list[dict]:
    if stats.get("kind") == "tee":
        return [x for s in stats.get("sinks", []) for x in leaves_stats(s)]
    return [stats] if stats else []


def outputs_of(stats: dict) -> list[dict[str, Any]]:
    """Per output sink: what it took, output, dropped (superseded) and could not write."""
    keys = (
        "kind",
        "pushed",
        "output",
        "dropped",
        "errors",
        "folder",
        "write_failed",
        "lost_frames",
        "write_error",
    )
    return [{k: s[k] for k in keys if k in s} for s in leaves_stats(stats)]


def lost_frames_message(outputs: list[dict[str, Any]]) -> str | None:
    """One line naming the frames an output could not write, or ``None`` when none was lost."""
    parts = []
    for o in outputs:
        n = int(o.get("write_failed") or 0)
        if n:
            listed = ", ".join(str(x) for x in o.get("lost_frames") or [])
            more = "" if n <= len(o.get("lost_frames") or []) else ", ..."
            parts.append(
                f"{o.get('kind')} sink: {n} of {o.get('pushed', '?')} frames could not be written to "
                f"{o.get('folder')} ({o.get('write_error')}; frames {listed}{more})"
            )
    return "; ".join(parts) if parts else None
