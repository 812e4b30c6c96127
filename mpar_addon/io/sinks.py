"""Projector-output sinks: where the worker hands each projector frame.

Conventions:

* A frame is an OpenCV BGR ``uint8`` array ``(H, W, 3)``.
* ``meta`` is a plain dict that travels with the frame.  Keys the sinks read:
  ``"t_capture_s"`` (float, the camera capture time on the :func:`time.monotonic` clock, the
  clock every MPAR source stamps frames with) and ``"seq"`` (int, the frame number; when absent
  the sink numbers pushes itself), and ``"display"`` (the frame as drawing operations, a
  :class:`mpar_addon.session.DisplayList`, for the http sink's vector page; the worker passes
  the session's, which is not changed after ``step`` returns).  Other JSON scalars are passed
  through (the folder sink logs them).
* ``push()`` never blocks the caller (unless a sink was built with ``drop=False``): every sink
  holds at most **one** pending frame.  A newer push replaces a pending frame that the output has
  not started on yet, so a slow output drops frames and never works through a backlog; the
  replaced frame is counted in ``stats()["dropped"]``.  ``push()`` returns ``True`` when the
  frame was taken (it may still be superseded later), ``False`` when the sink is closed or the
  frame is not a valid image.
* The sink copies the frame by default (``copy=True``, ~0.4 ms for 1080p), so the caller may
  reuse its buffer.
* Latency is measured per frame from ``meta["t_capture_s"]`` to the moment the frame was handed
  to the output (file renamed into place, window flipped, JPEG published to the stream clients).
* ``close()`` flushes: the pending frame is output before the sink stops (bounded by a timeout),
  files are closed.  Sinks are context managers.

Sinks: :class:`NullSink`, :class:`FolderSink` here; :class:`mpar_addon.io.http.HttpSink` and
:class:`mpar_addon.io.window.WindowSink` in their own modules (imported lazily, pygame is only
needed for the window).  :func:`open_sink` turns the ``--sink`` string into a sink.
"""

from __future__ import annotations

import difflib
import json
import logging
import math
import threading
import time
from collections import deque
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import SinkError
from ..fileio import atomic_write_image
from .sources import filter_kwargs

__all__ = [
    "Sink",
    "LatencyStats",
    "LatestSlot",
    "ThreadedSink",
    "NullSink",
    "FolderSink",
    "TeeSink",
    "open_sink",
    "close_all",
    "check_frame",
    "format_stats",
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


class NullSink:
    """Discards frames; counts them and records push latency.  For benchmarks and dry runs."""

    kind = "null"

    def __init__(self) -> None:
        self.latency = LatencyStats()
        self._pushed = 0
        self._closed = False

    def push(self, frame_bgr: np.ndarray, meta: Mapping[str, Any] | None = None) -> bool:
        """Accept any valid frame at once."""
        if self._closed:
            return False
        try:
            check_frame(frame_bgr)
        except ValueError:
            return False
        self._pushed += 1
        t = time.monotonic()
        t_cap = (meta or {}).get("t_capture_s")
        self.latency.record(t - float(t_cap) if isinstance(t_cap, int | float) else None, t)
        return True

    def close(self) -> None:
        self._closed = True

    def stats(self) -> dict[str, Any]:
        return {
            "kind": self.kind,
            "pushed": self._pushed,
            "accepted": self._pushed,
            "dropped": 0,
            "output": self._pushed,
            "errors": 0,
            "closed": self._closed,
            "latency": self.latency.summary(),
        }

    def __enter__(self) -> NullSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


_JSON_SCALARS = (str, int, float, bool, type(None))


class FolderSink(ThreadedSink):
    """Writes frames as numbered image files (``frame_000000.png``, ...), each written atomically.

    Frame numbers are ``meta["seq"]`` (or the push count), so gaps show dropped frames.  Beside
    the images, ``frames.jsonl`` gets one line per written frame with the JSON-scalar meta and
    the write time; it is flushed per line and closed by :meth:`close`.
    """

    kind = "folder"

    def __init__(
        self,
        folder: str | Path,
        *,
        ext: str = ".png",
        jpeg_quality: int = 90,
        prefix: str = "frame_",
        log_meta: bool = True,
        copy: bool = True,
        drop: bool = True,
    ) -> None:
        super().__init__(copy=copy, drop=drop)
        ext = ext if ext.startswith(".") else "." + ext
        if ext.lower() not in (".png", ".jpg", ".jpeg"):
            raise SinkError(f"folder sink: unsupported image type '{ext}' (use .png or .jpg)")
        self.folder = Path(folder)
        if self.folder.exists() and not self.folder.is_dir():
            raise SinkError(f"folder sink: '{self.folder}' is not a folder")
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise SinkError(f"folder sink: cannot create '{self.folder}': {exc.strerror or exc}") from exc
        self._ext = ext.lower()
        self._params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if self._ext != ".png" else []
        self._prefix = prefix
        self._log = None
        if log_meta:
            try:
                self._log = open(self.folder / "frames.jsonl", "a", encoding="utf-8")  # noqa: SIM115
            except OSError as exc:
                raise SinkError(f"folder sink: cannot write in '{self.folder}': {exc.strerror}") from exc
        self.last_path: Path | None = None
        self._start_thread(f"mpar-folder-sink:{self.folder.name}")

    def path_for(self, seq: int) -> Path:
        """The file a frame numbered ``seq`` is written to."""
        return self.folder / f"{self._prefix}{seq:06d}{self._ext}"

    def _output(self, frame_bgr: np.ndarray, meta: dict[str, Any]) -> None:
        path = self.path_for(int(meta["seq"]))
        atomic_write_image(path, frame_bgr, self._params)
        t = self._record_output(meta)
        self.last_path = path
        if self._log is not None:
            line = {k: v for k, v in meta.items() if isinstance(v, _JSON_SCALARS)}
            line.update(file=path.name, t_written_s=t)
            self._log.write(json.dumps(line) + "\n")
            self._log.flush()

    def _thread_stop(self) -> None:
        if self._log is not None:
            self._log.close()


class TeeSink:
    """Pushes every frame to several sinks (e.g. the projector window and an http preview)."""

    kind = "tee"

    def __init__(self, sinks: Sequence[Sink]) -> None:
        if not sinks:
            raise SinkError("tee sink: no sinks given")
        self.sinks = list(sinks)

    def push(self, frame_bgr: np.ndarray, meta: Mapping[str, Any] | None = None) -> bool:
        """``True`` if any sink took the frame."""
        results = [s.push(frame_bgr, meta) for s in self.sinks]
        return any(results)

    def close(self) -> None:
        close_all(self.sinks)

    def stats(self) -> dict[str, Any]:
        return {"kind": self.kind, "sinks": [s.stats() for s in self.sinks]}

    def __enter__(self) -> TeeSink:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def format_stats(stats: Mapping[str, Any]) -> str:
    """One short status-line fragment, e.g. ``http: 59.8 fps, lat 4.1 ms (p95 6.0), dropped 3``."""
    if stats.get("kind") == "tee":
        return " | ".join(format_stats(s) for s in stats.get("sinks", []))
    lat = stats.get("latency") or {}
    parts = [f"{stats.get('kind', '?')}:"]
    if lat.get("fps") is not None:
        parts.append(f"{lat['fps']:.1f} fps,")
    if lat.get("median_ms") is not None:
        parts.append(f"lat {lat['median_ms']:.1f} ms (p95 {lat['p95_ms']:.1f}),")
    paint = stats.get("paint_latency") or {}
    if paint.get("median_ms") is not None:
        parts.append(f"paint {paint['median_ms']:.1f} ms (p95 {paint['p95_ms']:.1f}),")
    if "clients" in stats:
        parts.append(f"{stats['clients']} client(s),")
    parts.append(f"dropped {stats.get('dropped', 0)}")
    if stats.get("errors"):
        parts.append(f", errors {stats['errors']}")
    return " ".join(parts).replace(" ,", ",")


_HTTP_MODES = ("vector", "mjpeg")


def _split_http_spec(spec: str) -> tuple[str | None, int | None, str | None]:
    """``http``, ``http:8080``, ``http:mjpeg``, ``http:vector:8080``, ``http://0.0.0.0:8080``
    -> (host, port, mode); None where not given."""
    rest = spec[4:]
    if rest.startswith("://"):
        rest = rest[3:].rstrip("/")
        if rest.startswith("["):  # [::1]:8080
            host, _, port = rest[1:].partition("]")
            port = port.lstrip(":")
        else:
            host, _, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
        return host or None, _parse_port(port, spec) if port else None, None
    if rest == "":
        return None, None, None
    if not rest.startswith(":"):
        raise SinkError(f"unknown sink '{spec}'")
    port_v: int | None = None
    mode: str | None = None
    for part in rest[1:].split(":"):
        if part.lower() in _HTTP_MODES and mode is None:
            mode = part.lower()
        elif port_v is None:
            port_v = _parse_port(part, spec)
        else:
            raise SinkError(f"sink '{spec}': use http[:PORT][:vector|:mjpeg]")
    return None, port_v, mode


def _parse_port(text: str, spec: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise SinkError(f"sink '{spec}': port '{text}' is not a number") from None
    if not 0 <= port <= 65535:
        raise SinkError(f"sink '{spec}': port {port} out of range")
    return port


_KINDS = ("http", "window", "null", "folder")


def open_sink(spec: str, **opts: Any) -> Sink:
    """Turn a ``--sink`` string into a sink.

    * ``null``: discard frames.
    * ``http``, ``http:PORT``, ``http://HOST:PORT``, with ``:vector`` or ``:mjpeg`` after
      ``http`` or the port: the server of the fullscreen page, its vector stream and the MJPEG
      stream (:class:`mpar_addon.io.http.HttpSink`; ``opts`` such as ``mode``,
      ``allow_remote``, ``token``, ``max_clients``, ``jpeg_quality``, ``max_fps``).
    * ``window``, ``window:INDEX``, ``window:NAME``: a borderless fullscreen window on a display
      (:class:`mpar_addon.io.window.WindowSink`).
    * ``a+b``: several sinks at once (:class:`TeeSink`), e.g. ``window:1+http``.
    * ``folder:PATH`` or any other string: a folder of numbered frames (:class:`FolderSink`;
      ``opts`` ``ext``, ``jpeg_quality``, ``drop``).

    Options a sink does not take are ignored.  Raises :class:`SinkError` with a one-line message.
    """
    spec = spec.strip()
    if not spec:
        raise SinkError("empty sink; use a folder, 'http', 'window' or 'null'")
    if "+" in spec and not Path(spec).exists():
        parts = [p for p in spec.split("+") if p.strip()]
        opened: list[Sink] = []
        try:
            for part in parts:
                opened.append(open_sink(part, **opts))
        except BaseException:
            for s in opened:
                s.close()
            raise
        return opened[0] if len(opened) == 1 else TeeSink(opened)
    lower = spec.lower()
    if lower == "null":
        return NullSink()
    if lower == "http" or lower.startswith(("http:", "http://")):
        from .http import HttpSink

        host, port, mode = _split_http_spec(spec)
        kw = filter_kwargs(HttpSink, opts)
        if host is not None:
            kw["host"] = host
        if port is not None:
            kw["port"] = port
        if mode is not None:
            kw["mode"] = mode
        return HttpSink(**kw)
    if lower == "window" or lower.startswith("window:"):
        from .window import WindowSink

        kw = filter_kwargs(WindowSink, opts)
        target = spec[7:] if lower.startswith("window:") else ""
        if target:
            kw["display"] = int(target) if target.isdigit() else target
        return WindowSink(**kw)
    if "://" in spec:
        raise SinkError(
            f"unknown sink '{spec}': use a folder, 'http', 'http://HOST:PORT', 'window' or 'null'"
        )
    if not lower.startswith("folder:"):
        # A typo of a sink's kind must not quietly become a folder of frames (on site the
        # projector would stay dark): refuse "word:..." and near-misses of the kinds' names.
        head = lower.split(":", 1)[0]
        is_drive = len(head) == 1 and lower[1:2] == ":"  # C:\frames
        if (":" in lower and not is_drive) or (
            "/" not in spec and "\\" not in spec and difflib.get_close_matches(head, _KINDS, n=1, cutoff=0.6)
        ):
            hint = difflib.get_close_matches(head, _KINDS, n=1, cutoff=0.6)
            raise SinkError(
                f"unknown sink '{spec}'"
                + (f" (did you mean '{hint[0]}'?)" if hint else "")
                + f": use http, window, null, or folder:{spec} for a folder of that name"
            )
    path = spec[7:] if lower.startswith("folder:") else spec
    return FolderSink(path, **filter_kwargs(FolderSink, opts))


def close_all(sinks: Iterable[Sink]) -> None:
    """Close every sink, even when one of them raises; re-raise the first error."""
    first: BaseException | None = None
    for s in sinks:
        try:
            s.close()
        except BaseException as exc:  # noqa: BLE001 - keep closing the others
            first = first or exc
    if first is not None:
        raise first
