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

Sinks: :class:`NullSink`, :class:`FolderSink`, :class:`TeeSink` here; :class:`mpar_addon.io.http.HttpSink`
and :class:`mpar_addon.io.window.WindowSink` in their own modules (imported when a spec names
them: pygame is only needed for the window).  What they share (the :class:`~mpar_addon.io.sink_base.Sink`
protocol, the one-frame mailbox, the output thread) is :mod:`mpar_addon.io.sink_base`; their
options are declared in :mod:`mpar_addon.io.options`.  :func:`open_sink` turns the ``--sink``
string into a sink.
"""

from __future__ import annotations

import difflib
import json
import logging
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SinkError
from ..fileio import atomic_write_image
from .options import HTTP_MODES, HTTP_OPTIONS, HTTP_SPEC, filter_kwargs
from .sink_base import LatencyStats, Sink, ThreadedSink, check_frame

log = logging.getLogger(__name__)

__all__ = [
    "NullSink",
    "FolderSink",
    "TeeSink",
    "open_sink",
    "close_all",
    "leaves",
    "format_stats",
]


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


_IMAGE_EXTS = (".png", ".jpg", ".jpeg")
_MAX_LOST_LISTED = 20  # lost frame numbers kept for the report


class FolderSink(ThreadedSink):
    """Writes frames as numbered image files (``frame_000000.png``, ...), each written atomically.

    Frame numbers are ``meta["seq"]`` (or the push count), so gaps show dropped frames.  Beside
    the images, ``frames.jsonl`` gets one line per written frame with the JSON-scalar meta and
    the write time; it is flushed per line and closed by :meth:`close`.

    A folder that already holds a run (``frames.jsonl`` or ``<prefix>*`` images) is never mixed
    with this one: the frames go to a new run folder beside it, ``PATH-2``, ``PATH-3``, ... (the
    first that holds no run), named by :attr:`folder` and ``stats()["folder"]``.

    A frame that cannot be written (full disk, the folder gone) is counted
    (``stats()["write_failed"]``, its number in ``stats()["lost_frames"]``, the first
    :data:`_MAX_LOST_LISTED`) and logged in ``frames.jsonl`` with its error; the worker reports
    them and exits with status 3.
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
        if ext.lower() not in _IMAGE_EXTS:
            raise SinkError(f"folder sink: unsupported image type '{ext}' (use .png or .jpg)")
        self._prefix = prefix
        self.requested_folder = Path(folder)
        try:
            self.folder = self._run_folder(self.requested_folder)
        except OSError as exc:  # a name too long, a path through a file...
            name = str(folder)
            shown = name if len(name) <= 80 else name[:80] + f"... ({len(name)} characters)"
            raise SinkError(f"folder sink: cannot use '{shown}': {exc.strerror or exc}") from exc
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            name = str(self.folder)
            shown = name if len(name) <= 80 else name[:80] + f"... ({len(name)} characters)"
            raise SinkError(f"folder sink: cannot create '{shown}': {exc.strerror or exc}") from exc
        self._ext = ext.lower()
        self._params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if self._ext != ".png" else []
        self._log = None
        self._write_failed = 0
        self._lost: list[int] = []
        self._write_error: str | None = None
        if log_meta:
            try:
                self._log = open(self.folder / "frames.jsonl", "w", encoding="utf-8")  # noqa: SIM115
            except OSError as exc:
                raise SinkError(f"folder sink: cannot write in '{self.folder}': {exc.strerror}") from exc
        self.last_path: Path | None = None
        self._start_thread(f"mpar-folder-sink:{self.folder.name}")

    def _holds_run(self, folder: Path) -> bool:
        """``True`` if ``folder`` holds a run's files (``frames.jsonl`` or numbered frames)."""
        try:
            for i, p in enumerate(folder.iterdir()):
                if p.name == "frames.jsonl" or (
                    p.name.startswith(self._prefix) and p.suffix.lower() in _IMAGE_EXTS
                ):
                    return True
                if i > 100_000:  # a huge folder of other things: treat it as taken
                    return True
        except (FileNotFoundError, NotADirectoryError):
            return False  # nothing there yet (creating it says what is wrong, if anything)
        except OSError as exc:
            raise SinkError(f"folder sink: cannot read '{folder}': {exc.strerror or exc}") from exc
        return False

    def _run_folder(self, folder: Path) -> Path:
        """``folder`` itself, or the first ``folder-N`` (N >= 2) that holds no run."""
        for n in range(1, 10_000):
            candidate = folder if n == 1 else folder.with_name(f"{folder.name}-{n}")
            if candidate.exists() and not candidate.is_dir():
                if n == 1:
                    raise SinkError(f"folder sink: '{folder}' is not a folder")
                continue
            if not self._holds_run(candidate):
                if n > 1:
                    log.info("folder sink: %s holds another run; writing to %s", folder, candidate)
                return candidate
        raise SinkError(f"folder sink: '{folder}' and 9,999 run folders beside it hold runs already")

    def path_for(self, seq: int) -> Path:
        """The file a frame numbered ``seq`` is written to."""
        return self.folder / f"{self._prefix}{seq:06d}{self._ext}"

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        with self._lock:
            out.update(
                folder=str(self.folder),
                write_failed=self._write_failed,
                lost_frames=list(self._lost),
                write_error=self._write_error,
            )
        return out

    def _output(self, frame_bgr: np.ndarray, meta: dict[str, Any]) -> None:
        seq = int(meta["seq"])
        path = self.path_for(seq)
        try:
            atomic_write_image(path, frame_bgr, self._params)
        except OSError as exc:
            why = exc.strerror or str(exc)
            with self._lock:
                self._write_failed += 1
                if len(self._lost) < _MAX_LOST_LISTED:
                    self._lost.append(seq)
                self._write_error = why
            self._log_line({"seq": seq, "file": path.name, "error": why})
            # one message for all (the warning is logged when it changes): the count is in stats()
            raise SinkError(f"frames not written to {self.folder}: {why}") from exc
        t = self._record_output(meta)
        self.last_path = path
        line = {k: v for k, v in meta.items() if isinstance(v, _JSON_SCALARS)}
        line.update(file=path.name, t_written_s=t)
        self._log_line(line)

    def _log_line(self, line: dict[str, Any]) -> None:
        if self._log is None:
            return
        try:
            self._log.write(json.dumps(line) + "\n")
            self._log.flush()
        except OSError:
            pass  # the frames' own count says what was lost; the log is the same disk

    def _thread_stop(self) -> None:
        if self._log is not None:
            try:
                self._log.close()
            except OSError:
                pass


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


def leaves(sink: Sink) -> list[Sink]:
    """A sink and, for a tee, the sinks inside it (depth first)."""
    if isinstance(sink, TeeSink):
        return [x for s in sink.sinks for x in leaves(s)]
    return [sink]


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
        if part.lower() in HTTP_MODES and mode is None:
            mode = part.lower()
        elif port_v is None:
            port_v = _parse_port(part, spec)
        else:
            raise SinkError(f"sink '{spec}': use {HTTP_SPEC}")
    return None, port_v, mode


def _parse_port(text: str, spec: str) -> int:
    try:
        port = int(text)
    except ValueError:
        raise SinkError(f"sink '{spec}': port '{text}' is not a number") from None
    why = HTTP_OPTIONS["port"].problem("port", port)
    if why is not None:
        raise SinkError(f"sink '{spec}': {why}")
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
    if len(spec) > 4096:  # no path or address is this long; and the message must not echo it
        raise SinkError(f"sink spec is {len(spec)} characters long (at most 4096): {spec[:40]!r}...")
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
