"""Frame sources: where the worker gets camera frames.

Conventions:

* A frame is a :class:`Frame` ``(image, timestamp_s)``: an OpenCV BGR ``uint8`` array
  ``(H, W, 3)`` and its capture time in seconds on the :func:`time.monotonic` clock (for a live
  camera, right after the driver handed the frame over; for files, when it was read).  The same
  clock is used by the sinks to measure capture-to-output latency (``meta["t_capture_s"]``).
* ``read(timeout_s)`` returns the next **new** frame, or ``None``: when ``source.ended`` is then
  true the stream is over (end of file, last image), otherwise no new frame came within
  ``timeout_s`` (a camera that dropped out and is being reopened).  ``timeout_s=None`` waits
  until a frame comes or the stream ends.
* Live sources (camera index, device path, stream URL; a video file with ``realtime=True``) are
  read on a capture thread that keeps only the newest frame, so processing never works through
  a backlog; ``stats()["dropped"]`` counts frames that were replaced before anyone read them.
  When a live camera stops giving frames it is reopened with exponential back-off while
  ``read`` keeps returning ``None``: the session holds, then blanks, the projection meanwhile.
* Video files and image folders are read synchronously: every frame, in order (offline runs
  are reproducible).
* Sources are iterable (``for frame, t in source``; stops at the end, skips timeouts) and are
  context managers.  A source may also see the projector output (:class:`OutputObserver`) and
  be simulated (:class:`SimulatedSource`: its own clock, ground truth), as the simulator is.
* A source that cannot be opened, or opens but gives no frame, raises
  :class:`mpar_addon.errors.SourceError` with one line naming the problem.

:func:`open_source` turns the ``--source`` string into a source.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import cv2
import numpy as np

from ..errors import SourceError
from ..frames import Frame  # (image, timestamp_s), shared with the simulator
from .options import filter_kwargs

__all__ = [
    "Frame",
    "Source",
    "BaseSource",
    "CaptureSource",
    "FolderSource",
    "OutputObserver",
    "SimulatedSource",
    "TimedSource",
    "CountingSource",
    "open_source",
    "IMAGE_EXTENSIONS",
]

log = logging.getLogger(__name__)

# FFmpeg prints every failed reconnect attempt on stderr; the capture thread reports dropouts
# itself.  Set OPENCV_FFMPEG_LOGLEVEL (e.g. 24 = warnings) before the first capture to see them.
os.environ.setdefault("OPENCV_FFMPEG_LOGLEVEL", "-8")

IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".bmp", ".tif", ".tiff", ".webp")
_STREAM_SCHEMES = ("rtsp", "rtsps", "rtmp", "http", "https", "udp", "tcp", "srt", "rtp")


@runtime_checkable
class Source(Protocol):
    """What the worker needs from a frame source (see the module docstring)."""

    @property
    def ended(self) -> bool:
        """``True`` once no frame will ever come again."""
        ...

    def read(self, timeout_s: float | None = None) -> Frame | None:
        """The next new frame, or ``None`` (ended, or nothing new within ``timeout_s``)."""
        ...

    def close(self) -> None:
        """Release the device or file; further reads return ``None``."""
        ...


@runtime_checkable
class OutputObserver(Protocol):
    """A source that sees what is projected (the simulator renders the wall lit by it)."""

    def observe_output(self, projector_frame: np.ndarray) -> None:
        """The projector frame just output, BGR ``(H, W, 3)`` uint8 (the source may keep it)."""
        ...


@runtime_checkable
class SimulatedSource(Protocol):
    """A source that renders its frames: its timestamps are on its own clock (``virtual_clock``),
    and it knows the true pose of the frame it gave last (``truth()``, for the registration error)."""

    virtual_clock: bool

    def truth(self) -> Any:
        """The ground truth of the last frame read (``projector_from_wall``...), or ``None``."""
        ...


@runtime_checkable
class TimedSource(SimulatedSource, Protocol):
    """A simulated source that also shows time: when each computed projector frame started to be
    shown (``displayed()``: ``[(camera frame index, display start s), ...]``) and the truth at any
    time (``truth_at(t_s)``), for the motion-to-photon error (:class:`mpar_addon.sim.timing.TimedSimSource`)."""

    def displayed(self) -> list[tuple[int, float]]: ...

    def truth_at(self, t_s: float) -> Any: ...


@runtime_checkable
class CountingSource(Protocol):
    """A source that reports its counters: ``stats()["dropped"]`` is the number of frames that
    were replaced by a newer one before anyone read them (a live camera keeps only the newest)."""

    def stats(self) -> dict[str, Any]: ...


class BaseSource:
    """Iteration, context management and ``ended`` for sources; subclasses implement ``read``."""

    _ended = False

    @property
    def ended(self) -> bool:
        return self._ended

    def read(self, timeout_s: float | None = None) -> Frame | None:
        raise NotImplementedError

    def close(self) -> None:
        self._ended = True

    def stats(self) -> dict[str, Any]:
        return {"ended": self.ended}

    def __iter__(self) -> Iterator[Frame]:
        while True:
            frame = self.read(1.0)
            if frame is not None:
                yield frame
            elif self.ended:
                return

    def __enter__(self) -> BaseSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _as_bgr(image: np.ndarray) -> np.ndarray:
    """Grey or BGRA camera output as BGR uint8."""
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.ndim == 3 and image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(float(np.iinfo(image.dtype).max), 1.0))
    return image


def _is_stream_url(target: str) -> bool:
    m = re.match(r"^([a-zA-Z][a-zA-Z0-9+.-]*)://", target)
    return bool(m) and m.group(1).lower() in _STREAM_SCHEMES


def _describe(target: int | str) -> str:
    if isinstance(target, int):
        return f"camera {target}"
    if _is_stream_url(target):
        return "stream " + re.sub(r"(token=)[^&]+", r"\1***", target)  # keep tokens out of logs
    if target.startswith("/dev/"):
        return f"camera {target}"
    return f"video file {target}"


@contextlib.contextmanager
def _quiet_opencv() -> Iterator[None]:
    """Silence OpenCV's own log while probing backends: the caller reports one clear line.

    Left alone when this module's logger is at DEBUG, to see what each backend said.
    """
    if log.isEnabledFor(logging.DEBUG):
        yield
        return
    previous = cv2.getLogLevel()
    cv2.setLogLevel(0)  # cv::utils::logging::LOG_LEVEL_SILENT
    try:
        yield
    finally:
        cv2.setLogLevel(previous)


def _lock_auto(cap: Any, auto_prop: int, manual: float, value_prop: int, value: float | None) -> bool:
    """Switch an automatic control off (and set its value); ``True`` if the camera took it."""
    ok = bool(cap.set(auto_prop, manual)) and cap.get(auto_prop) == manual
    if ok and value is not None:
        ok = bool(cap.set(value_prop, float(value)))
    return ok


# Manual / automatic values of CAP_PROP_AUTO_EXPOSURE differ between backends.
_MANUAL_EXPOSURE = {"V4L2": 1.0, "DSHOW": 0.25, "MSMF": 0.25}


class CaptureSource(BaseSource):
    """A ``cv2.VideoCapture``: camera index or device path, stream URL, or video file.

    Args:
        target: camera index (``0``), device path (``/dev/video2``), stream URL
            (``rtsp://...``, ``http://.../stream``) or video file / image-sequence pattern.
        live: read on a capture thread keeping the newest frame and reopen on dropout; default
            ``True`` for cameras and URLs, ``False`` for files.
        realtime: for a file, pace reads at the file's frame rate (implies the capture thread,
            frames dropped when the consumer is slower, like a camera) and end at end of file.
        width, height, fps: requested format; the camera may give another one (warned).
        fourcc: e.g. ``"MJPG"``, which many USB cameras need for 1080p at 30 fps.
        lock_focus: turn autofocus off (a focus change moves the optics under a calibration);
            ``focus`` sets a fixed value.  Warns when the backend does not allow it.
        lock_exposure: turn auto exposure off; ``exposure`` sets a fixed value (backend units).
        api_preference: a ``cv2.CAP_*`` backend, default any.
        first_frame_timeout_s: opening fails if no frame came within this time.
        stall_timeout_s: a live source without a frame for this long is reopened.
        backoff_initial_s, backoff_max_s: reopen delays double from initial up to max.
        open_timeout_s, read_timeout_s: passed to backends that honour them (FFmpeg).
        capture_factory: ``(target, api_preference, params) -> VideoCapture-like``; tests use it to
            simulate a camera that drops out.
    """

    def __init__(
        self,
        target: int | str,
        *,
        live: bool | None = None,
        realtime: bool = False,
        width: int | None = None,
        height: int | None = None,
        fps: float | None = None,
        fourcc: str | None = None,
        lock_focus: bool = True,
        focus: float | None = None,
        lock_exposure: bool = True,
        exposure: float | None = None,
        api_preference: int = cv2.CAP_ANY,
        first_frame_timeout_s: float = 5.0,
        stall_timeout_s: float = 2.0,
        backoff_initial_s: float = 0.25,
        backoff_max_s: float = 4.0,
        open_timeout_s: float = 5.0,
        read_timeout_s: float = 2.0,
        capture_factory: Callable[[int | str, int, list[int]], Any] | None = None,
    ) -> None:
        self.target = target
        self.name = _describe(target)
        is_device = isinstance(target, int) or str(target).startswith("/dev/")
        self._is_device = is_device
        self._is_file = not is_device and not _is_stream_url(str(target))
        self.live = (not self._is_file) if live is None else bool(live)
        self.realtime = bool(realtime) and self._is_file
        self._threaded = self.live or self.realtime
        self._reopen = self.live and not self._is_file
        self._req = {"width": width, "height": height, "fps": fps, "fourcc": fourcc}
        self._lock_focus, self._focus = lock_focus, focus
        self._lock_exposure, self._exposure = lock_exposure, exposure
        self._api = api_preference
        # Only FFmpeg (files, URLs) honours these; some camera backends refuse to open with them.
        self._params = (
            []
            if is_device
            else [
                cv2.CAP_PROP_OPEN_TIMEOUT_MSEC,
                int(open_timeout_s * 1000),
                cv2.CAP_PROP_READ_TIMEOUT_MSEC,
                int(read_timeout_s * 1000),
            ]
        )
        self._factory = capture_factory or (lambda t, api, params: cv2.VideoCapture(t, api, params))
        self._stall_s = stall_timeout_s
        self._backoff0, self._backoff_max = backoff_initial_s, backoff_max_s
        self.warnings: list[str] = []
        self._cond = threading.Condition()
        self._latest: Frame | None = None
        self._latest_seq = 0
        self._read_seq = 0
        self._dropped = 0
        self._reopens = 0
        self._state = "opening"
        self._last_error: str | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._file_fps = 0.0
        self.backend = ""

        self._cap = self._open_once()
        if self._cap is None:
            raise SourceError(
                f"cannot open {self.name}" + (f" ({self._last_error})" if self._last_error else "")
            )
        if not self._threaded:
            first = self._grab()
            if first is None:
                self._release()
                raise SourceError(f"{self.name} opened but gave no frame")
            self._pending: Frame | None = first
            self._state = "ok"
            return
        self._thread = threading.Thread(target=self._run, name=f"mpar-capture:{self.name}", daemon=True)
        self._thread.start()
        with self._cond:
            got = self._cond.wait_for(lambda: self._latest is not None or self._ended, first_frame_timeout_s)
        if not got or self._latest is None:
            self.close()
            raise SourceError(f"{self.name} opened but gave no frame within {first_frame_timeout_s:.1f} s")

    # -- public ----------------------------------------------------------------------------------
    def read(self, timeout_s: float | None = None) -> Frame | None:
        """The next new frame (see the module docstring); never a frame returned before."""
        if not self._threaded:
            return self._read_sync()
        with self._cond:
            self._cond.wait_for(lambda: self._latest_seq > self._read_seq or self._ended, timeout_s)
            if self._latest_seq > self._read_seq and self._latest is not None:
                self._dropped += self._latest_seq - self._read_seq - 1
                self._read_seq = self._latest_seq
                return self._latest
            return None

    @property
    def state(self) -> str:
        """``"ok"``, ``"reopening"``, ``"ended"`` (or ``"opening"`` at start)."""
        return "ended" if self._ended else self._state

    @property
    def last_frame_age_s(self) -> float | None:
        """Seconds since the newest frame was captured."""
        latest = self._latest if self._threaded else None
        return None if latest is None else time.monotonic() - latest.timestamp_s

    def stats(self) -> dict[str, Any]:
        return {
            "name": self.name,
            "state": self.state,
            "frames": self._latest_seq,
            "dropped": self._dropped,
            "reopens": self._reopens,
            "backend": self.backend,
            "last_error": self._last_error,
            "ended": self.ended,
        }

    def close(self) -> None:
        """Stop the capture thread and release the device (idempotent)."""
        self._stop.set()
        with self._cond:
            self._ended = True
            self._cond.notify_all()
        if self._thread is not None and self._thread is not threading.current_thread():
            self._thread.join(5.0)
            if self._thread.is_alive():
                log.warning("%s: capture thread did not stop (a driver call is stuck)", self.name)
                return
        self._release()

    # -- opening ---------------------------------------------------------------------------------
    def _warn(self, message: str) -> None:
        if message not in self.warnings:
            self.warnings.append(message)
            log.warning("%s", message)

    def _open_once(self) -> Any:
        """Open and configure the capture; ``None`` (with ``_last_error``) when it fails."""
        try:
            with _quiet_opencv():
                cap = self._factory(self.target, self._api, self._params)
        except (cv2.error, OSError, ValueError) as exc:
            self._last_error = str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__
            return None
        if cap is None or not cap.isOpened():
            if self._is_device:
                self._last_error = "no such camera, or it is in use"
            elif self._is_file:
                self._last_error = "not a readable video"
            else:
                self._last_error = "cannot connect, or not a video stream"
            if self._is_file and not Path(str(self.target)).exists() and "%" not in str(self.target):
                self._last_error = "no such file"
            return None
        try:
            self.backend = cap.getBackendName()
        except (cv2.error, AttributeError):
            self.backend = "?"
        if self._is_device:
            self._configure(cap)
        if self._is_file:
            self._file_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        return cap

    def _configure(self, cap: Any) -> None:
        """Ask for format, rate, fixed focus and exposure; warn where the camera refuses."""
        req = self._req
        if req["fourcc"]:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*req["fourcc"][:4].ljust(4)))
        if req["width"]:
            cap.set(cv2.CAP_PROP_FRAME_WIDTH, float(req["width"]))
        if req["height"]:
            cap.set(cv2.CAP_PROP_FRAME_HEIGHT, float(req["height"]))
        if req["fps"]:
            cap.set(cv2.CAP_PROP_FPS, float(req["fps"]))
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # fewer stale frames queued in the driver, where honoured
        got_w, got_h = int(cap.get(cv2.CAP_PROP_FRAME_WIDTH)), int(cap.get(cv2.CAP_PROP_FRAME_HEIGHT))
        if (req["width"] and got_w != req["width"]) or (req["height"] and got_h != req["height"]):
            self._warn(
                f"{self.name}: asked for {req['width']}x{req['height']}, the camera gives {got_w}x{got_h}"
            )
        got_fps = float(cap.get(cv2.CAP_PROP_FPS) or 0.0)
        if req["fps"] and got_fps and abs(got_fps - float(req["fps"])) > 0.5:
            self._warn(f"{self.name}: asked for {req['fps']} fps, the camera gives {got_fps:g}")
        if self._lock_focus and not _lock_auto(
            cap, cv2.CAP_PROP_AUTOFOCUS, 0.0, cv2.CAP_PROP_FOCUS, self._focus
        ):
            self._warn(
                f"{self.name}: cannot lock focus ({self.backend}); if the camera refocuses, the "
                "calibration no longer holds (lock it in the camera's settings, e.g. v4l2-ctl)"
            )
        manual = _MANUAL_EXPOSURE.get(self.backend, 0.25)
        if self._lock_exposure and not _lock_auto(
            cap, cv2.CAP_PROP_AUTO_EXPOSURE, manual, cv2.CAP_PROP_EXPOSURE, self._exposure
        ):
            self._warn(
                f"{self.name}: cannot lock exposure ({self.backend}); auto exposure may fight the "
                "projector's own light"
            )

    def _release(self) -> None:
        cap, self._cap = self._cap, None
        if cap is not None:
            try:
                cap.release()
            except cv2.error:
                pass

    def _grab(self) -> Frame | None:
        """One frame from the open capture, stamped right after the driver handed it over."""
        cap = self._cap
        if cap is None:
            return None
        try:
            if not cap.grab():
                return None
            t = time.monotonic()
            ok, image = cap.retrieve()
        except cv2.error as exc:
            self._last_error = str(exc).strip().splitlines()[-1]
            return None
        if not ok or image is None or image.size == 0:
            return None
        return Frame(_as_bgr(image), t)

    # -- synchronous files -----------------------------------------------------------------------
    def _read_sync(self) -> Frame | None:
        if self._ended:
            return None
        frame, self._pending = self._pending, None
        if frame is None:
            frame = self._grab()
        if frame is None:
            self._ended = True
            self._release()
            return None
        self._latest_seq += 1
        self._read_seq = self._latest_seq
        return frame

    # -- capture thread --------------------------------------------------------------------------
    def _publish(self, frame: Frame) -> None:
        with self._cond:
            self._latest = frame
            self._latest_seq += 1
            self._state = "ok"
            self._cond.notify_all()

    def _run(self) -> None:
        backoff = self._backoff0
        last_ok = time.monotonic()
        period = 1.0 / self._file_fps if self.realtime and self._file_fps > 0 else 0.0
        next_due = time.monotonic()
        while not self._stop.is_set():
            if self._cap is None:
                with self._cond:
                    self._state = "reopening"
                if self._stop.wait(backoff):
                    break
                backoff = min(backoff * 2.0, self._backoff_max)
                self._reopens += 1
                self._cap = self._open_once()
                if self._cap is not None:
                    log.info("%s: reopened (%s)", self.name, self.backend)
                    self._last_error = None
                    last_ok = time.monotonic()
                else:
                    log.debug("%s: reopen failed: %s", self.name, self._last_error)
                continue
            frame = self._grab()
            if frame is not None:
                last_ok = frame.timestamp_s
                backoff = self._backoff0
                self._publish(frame)
                if period:
                    next_due = max(next_due + period, time.monotonic() - period)
                    self._stop.wait(max(0.0, next_due - time.monotonic()))
                continue
            if not self._reopen:  # end of a realtime file
                with self._cond:
                    self._ended = True
                    self._cond.notify_all()
                break
            if time.monotonic() - last_ok > self._stall_s:
                self._last_error = self._last_error or "no frames"
                log.warning("%s: no frame for %.1f s, reopening", self.name, self._stall_s)
                self._release()
                with self._cond:
                    self._state = "reopening"
            else:
                self._stop.wait(0.005)  # a dead device often fails at once: do not spin
        self._release()


def _natural_key(path: Path) -> list[Any]:
    """Sort ``frame_2`` before ``frame_10``."""
    return [int(t) if t.isdigit() else t.lower() for t in re.split(r"(\d+)", path.name)]


class FolderSource(BaseSource):
    """The images of a folder, in natural name order (``2.png`` before ``10.png``).

    Unreadable images are skipped with a warning.  ``loop=True`` starts over at the end;
    ``fps`` paces reads (default: as fast as they are asked for).
    """

    def __init__(self, folder: str | Path, *, loop: bool = False, fps: float | None = None) -> None:
        self.folder = Path(folder)
        if not self.folder.is_dir():
            raise SourceError(f"image folder {self.folder} does not exist")
        self.files = sorted(
            (p for p in self.folder.iterdir() if p.suffix.lower() in IMAGE_EXTENSIONS and p.is_file()),
            key=_natural_key,
        )
        if not self.files:
            raise SourceError(f"image folder {self.folder} has no images ({', '.join(IMAGE_EXTENSIONS)})")
        self.loop = loop
        self._period = 1.0 / fps if fps else 0.0
        self._next_due = time.monotonic()
        self._index = 0
        self._frames = 0
        self._skipped = 0
        self.warnings: list[str] = []
        if cv2.imread(str(self.files[0]), cv2.IMREAD_COLOR) is None:
            raise SourceError(f"image folder {self.folder}: cannot read {self.files[0].name}")

    def read(self, timeout_s: float | None = None) -> Frame | None:
        """The next readable image; ``None`` at the end (``ended`` is then true)."""
        while not self._ended:
            if self._index >= len(self.files):
                if not self.loop or self._frames == 0:
                    self._ended = True
                    return None
                self._index = 0
            path = self.files[self._index]
            self._index += 1
            image = cv2.imread(str(path), cv2.IMREAD_COLOR)
            if image is None:
                self._skipped += 1
                msg = f"image folder {self.folder}: skipping unreadable {path.name}"
                self.warnings.append(msg)
                log.warning("%s", msg)
                continue
            if self._period:
                now = time.monotonic()
                wait = self._next_due - now
                if timeout_s is not None and wait > timeout_s:
                    self._index -= 1
                    time.sleep(timeout_s)
                    return None
                if wait > 0:
                    time.sleep(wait)
                self._next_due = max(self._next_due + self._period, time.monotonic() - self._period)
            self._frames += 1
            return Frame(image, time.monotonic())
        return None

    def stats(self) -> dict[str, Any]:
        return {
            "name": f"image folder {self.folder}",
            "state": "ended" if self.ended else "ok",
            "frames": self._frames,
            "skipped": self._skipped,
            "files": len(self.files),
            "ended": self.ended,
        }


def open_source(spec: str, **opts: Any) -> Source:
    """Turn a ``--source`` string into a source.

    * ``sim`` (or ``sim:...``): the simulated rig, :class:`mpar_addon.sim.rig.SimSource` (``opts`` go
      to it, the part after ``sim:`` as ``spec``); with ``surfaces`` (a scene's), the rig in front
      of all of them, :class:`mpar_addon.sim.corner.CornerSimSource`.
    * ``0``, ``1``...: a camera index; ``/dev/videoN``: a camera device.
    * ``rtsp://``, ``http(s)://``, ``udp://``...: a stream URL (live).
    * a folder: :class:`FolderSource` of its images.
    * a file, or an image-sequence pattern such as ``img_%04d.png``: a video file.

    Options a source does not take are ignored (``width``/``fps`` mean nothing to a folder).
    Raises :class:`SourceError` with a one-line message for an unknown, unopenable or empty source.
    """
    spec = str(spec).strip()
    if not spec:
        raise SourceError(
            "empty source; use 'sim', a camera index, a stream URL, a video file or an image folder"
        )
    if spec == "sim" or spec.startswith("sim:"):
        try:
            from ..sim.corner import CornerSimSource
            from ..sim.rig import SimSource
        except ImportError as exc:
            raise SourceError(f"the 'sim' source is not available: {exc}") from exc
        if opts.get("surfaces"):  # a scene of several surfaces: the rig in front of all of them
            kw = filter_kwargs(CornerSimSource, opts)
            kw["surfaces"] = [s.surface for s in opts["surfaces"]]
            if spec.startswith("sim:"):
                kw["spec"] = spec[4:]
            return CornerSimSource(**kw)
        kw = filter_kwargs(SimSource, opts)
        if spec.startswith("sim:"):
            kw["spec"] = spec[4:]
        return SimSource(**kw)
    if spec.isdigit():
        return CaptureSource(int(spec), **filter_kwargs(CaptureSource, opts))
    if _is_stream_url(spec) or spec.startswith("/dev/"):
        return CaptureSource(spec, **filter_kwargs(CaptureSource, opts))
    path = Path(spec).expanduser()
    if path.is_dir():
        return FolderSource(path, **filter_kwargs(FolderSource, opts))
    if path.is_file() or ("%" in spec and path.parent.is_dir()):
        return CaptureSource(str(path), **filter_kwargs(CaptureSource, opts))
    if "://" in spec:
        raise SourceError(
            f"unknown source '{spec}': unsupported URL scheme (use {', '.join(_STREAM_SCHEMES)})"
        )
    raise SourceError(
        f"unknown source '{spec}': not 'sim', a camera index, a device, a stream URL, "
        "an existing video file or an image folder"
    )
