"""Motion sources: timestamped gyroscope (and accelerometer) samples from a sensor on the rig.

Conventions:

* A :class:`MotionSample` is ``(t_s, gyro_rad_s, accel_m_s2)``: the time the sensor measured it,
  in seconds on the host's :func:`time.monotonic` clock (the same clock as the camera frames'
  timestamps) as far as the source knows it; the angular velocity ``(3,)`` float64 in rad/s and
  the specific force ``(3,)`` float64 in m/s^2 (or ``None``), both in the sensor's own frame (the
  IMU frame, whose rotation to the camera :mod:`mpar_addon.motion.imu_align` estimates).  The
  constant offset left between the sensor's clock and the camera's is estimated there too.
* A :class:`MotionSource` is polled, never waited on: ``read_new()`` returns the samples that
  arrived since the last call, oldest first, possibly none.  It never raises into the loop: a
  sensor that sends garbage, stalls or disconnects gives no samples, and says so in ``stats()``.
* Every source passes its samples through a :class:`SampleGate` at the boundary, which drops
  (and counts) samples that are not finite, go back in time or repeat a timestamp, and reports
  ``stalled`` when no sample has arrived for more than ``stall_s`` (100 ms by default).
* Sources: :class:`CsvMotionSource` (a recording, released against a clock it is given, so it
  runs on the simulator's virtual clock), :class:`LineMotionSource` (the line protocol of
  ``docs/IO.md`` over UDP or a serial port, read on a background thread into a bounded buffer),
  and the simulated IMU (:class:`mpar_addon.sim.imu.SimImu`).  :func:`open_motion_source` turns a
  spec string into one.

``python -m mpar_addon.motion.sources SPEC`` shows what a source delivers (rate, counts).
"""

from __future__ import annotations

import collections
import contextlib
import math
import os
import socket
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from ..errors import MparError, SourceError

__all__ = [
    "MotionSample",
    "MotionSource",
    "SampleGate",
    "BaseMotionSource",
    "CsvMotionSource",
    "LineMotionSource",
    "parse_line",
    "open_motion_source",
    "STALL_S",
]

STALL_S = 0.1  # no sample for longer than this: the source is stalled (fusion falls back to vision)
_BUFFER = 8192  # samples a background reader keeps before it drops the oldest (> 8 s at 1 kHz)


@dataclass(frozen=True)
class MotionSample:
    """One IMU sample: ``t_s`` (host monotonic s), ``gyro_rad_s`` (3,) and ``accel_m_s2`` (3,) or None."""

    t_s: float
    gyro_rad_s: np.ndarray
    accel_m_s2: np.ndarray | None = None

    def is_finite(self) -> bool:
        if not math.isfinite(self.t_s) or not np.all(np.isfinite(self.gyro_rad_s)):
            return False
        return self.accel_m_s2 is None or bool(np.all(np.isfinite(self.accel_m_s2)))


def make_sample(t_s, gyro, accel=None) -> MotionSample:
    """A :class:`MotionSample` from numbers; raises ``ValueError`` naming a wrong shape."""
    g = np.asarray(gyro, dtype=np.float64).reshape(-1)
    if g.shape != (3,):
        raise ValueError(f"gyro_rad_s must have shape (3,), got {np.shape(gyro)}")
    a = None
    if accel is not None:
        a = np.asarray(accel, dtype=np.float64).reshape(-1)
        if a.shape != (3,):
            raise ValueError(f"accel_m_s2 must have shape (3,), got {np.shape(accel)}")
    return MotionSample(float(t_s), g, a)


@runtime_checkable
class MotionSource(Protocol):
    """What the fusion needs from a motion source (see the module docstring)."""

    def read_new(self) -> list[MotionSample]:
        """The samples that arrived since the last call, oldest first (never blocks, never raises)."""
        ...

    def stats(self) -> dict:
        """Counts (``accepted``, ``non_finite``, ``out_of_order``, ``duplicate``, ...) and
        ``stalled`` / ``disconnected`` flags."""
        ...

    def close(self) -> None: ...


class SampleGate:
    """The boundary check every source applies: drops and counts what the fusion must not see.

    A sample is dropped when a value is NaN or infinite (``non_finite``), when its time is before
    the last accepted one (``out_of_order``) or equal to it (``duplicate``).  ``stalled`` is true
    when no sample was accepted for more than ``stall_s`` on ``clock``.
    """

    def __init__(self, clock: Callable[[], float], stall_s: float = STALL_S):
        self.clock = clock
        self.stall_s = float(stall_s)
        self.counts = {"accepted": 0, "non_finite": 0, "out_of_order": 0, "duplicate": 0}
        self.last_t_s: float | None = None
        self._last_arrival_s: float | None = None
        self._started_s = clock()

    def filter(self, samples) -> list[MotionSample]:
        out = []
        for s in samples:
            if not s.is_finite():
                self.counts["non_finite"] += 1
            elif self.last_t_s is not None and s.t_s < self.last_t_s:
                self.counts["out_of_order"] += 1
            elif self.last_t_s is not None and s.t_s == self.last_t_s:
                self.counts["duplicate"] += 1
            else:
                self.last_t_s = s.t_s
                out.append(s)
        if out:
            self.counts["accepted"] += len(out)
            self._last_arrival_s = self.clock()
        return out

    def stalled(self) -> bool:
        ref = self._last_arrival_s if self._last_arrival_s is not None else self._started_s
        return self.clock() - ref > self.stall_s

    def stats(self) -> dict:
        d = dict(self.counts)
        d["dropped"] = d["non_finite"] + d["out_of_order"] + d["duplicate"]
        d["stalled"] = self.stalled()
        d["last_t_s"] = self.last_t_s
        return d


class BaseMotionSource:
    """A source built on :meth:`_pull` (raw samples since the last call) and a :class:`SampleGate`."""

    name = "motion source"

    def __init__(self, clock: Callable[[], float] | None = None, stall_s: float = STALL_S):
        self.clock = clock or time.monotonic
        self.gate = SampleGate(self.clock, stall_s)
        self.disconnected = False

    def _pull(self) -> list[MotionSample]:
        raise NotImplementedError

    def read_new(self) -> list[MotionSample]:
        try:
            raw = self._pull()
        except Exception:  # a source must never raise into the loop; stats() tells
            self.disconnected = True
            raw = []
        return self.gate.filter(raw)

    def stats(self) -> dict:
        d = self.gate.stats()
        d["disconnected"] = self.disconnected
        d["name"] = self.name
        return d

    def close(self) -> None:
        pass

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------------------------------
# Replay of a CSV recording


class CsvMotionSource(BaseMotionSource):
    """Replay of a CSV file ``t_s,gx,gy,gz[,ax,ay,az]`` (s, rad/s, m/s^2; an optional header line).

    A sample is released once ``clock() >= t_s + time_shift_s``, with that shifted time, so a
    recording made with a camera recording replays in step with it (on the simulator's virtual
    clock too).  Lines that are not numbers or have the wrong number of fields are skipped and
    counted (``malformed``); NaN values are read and left for the gate to drop.

    Raises :class:`SourceError` when the file cannot be read or holds no sample.
    """

    def __init__(
        self,
        path,
        clock: Callable[[], float] | None = None,
        time_shift_s: float = 0.0,
        stall_s: float = STALL_S,
    ):
        super().__init__(clock, stall_s)
        self.path = Path(path)
        self.name = f"csv {self.path}"
        try:
            text = self.path.read_text(encoding="ascii", errors="replace")
        except OSError as exc:
            raise SourceError(f"cannot read motion recording {self.path}: {exc.strerror or exc}") from None
        self.malformed = 0
        self._samples: list[MotionSample] = []
        first = True
        for line in text.splitlines():
            line = line.strip()
            if not line or line.startswith("#"):
                continue
            fields = [f.strip() for f in line.split(",")]
            header, first = first and fields[0][:1].isalpha(), False  # only the first line may be one
            try:
                values = [float(f) for f in fields]
            except ValueError:
                self.malformed += 0 if header else 1
                continue
            if len(values) not in (4, 7):
                self.malformed += 1
                continue
            t = values[0] + float(time_shift_s)
            self._samples.append(make_sample(t, values[1:4], values[4:7] if len(values) == 7 else None))
        if not self._samples:
            raise SourceError(f"motion recording {self.path} holds no sample (t_s,gx,gy,gz[,ax,ay,az])")
        self._next = 0
        self._order = np.array([s.t_s for s in self._samples])
        # file order is kept (so a file that goes back in time is caught by the gate); a sample
        # is due when the clock passes it, and the release stops at the first that is not due
        self._due = np.maximum.accumulate(np.where(np.isfinite(self._order), self._order, -np.inf))

    @property
    def ended(self) -> bool:
        return self._next >= len(self._samples)

    def _pull(self) -> list[MotionSample]:
        now = self.clock()
        end = int(np.searchsorted(self._due, now, side="right"))
        out = self._samples[self._next : end] if end > self._next else []
        self._next = max(self._next, end)
        return out

    def stats(self) -> dict:
        d = super().stats()
        d["malformed"] = self.malformed
        d["ended"] = self.ended
        return d


def write_csv(path, samples) -> None:
    """Write samples as the CSV :class:`CsvMotionSource` reads (with a header line)."""
    with open(path, "w", encoding="ascii") as f:
        has_accel = any(s.accel_m_s2 is not None for s in samples)
        f.write("t_s,gx,gy,gz" + (",ax,ay,az" if has_accel else "") + "\n")
        for s in samples:
            vals = [s.t_s, *s.gyro_rad_s]
            if has_accel:
                vals += list(s.accel_m_s2 if s.accel_m_s2 is not None else (math.nan,) * 3)
            f.write(",".join(repr(float(v)) for v in vals) + "\n")


# ---------------------------------------------------------------------------------------------
# The line protocol (docs/IO.md, "Motion sensors"), over UDP or a serial port


def parse_line(line: str) -> tuple[float, np.ndarray, np.ndarray | None] | None:
    """``(t_s, gyro, accel)`` from one protocol line, or ``None`` when it is not a sample line.

    ``G t gx gy gz`` (gyro only) or ``I t gx gy gz ax ay az`` (gyro and accelerometer); fields
    separated by spaces, tabs or commas; ``#`` starts a comment line.
    """
    parts = line.replace(",", " ").split()
    if not parts or parts[0].startswith("#"):
        return None
    kind = parts[0].upper()
    n = {"G": 5, "I": 8}.get(kind)
    if n is None or len(parts) != n:
        raise ValueError(f"not a motion line: {line[:60]!r}")
    v = np.array([float(p) for p in parts[1:]], dtype=np.float64)
    return float(v[0]), v[1:4], (v[4:7] if kind == "I" else None)


class LineMotionSource(BaseMotionSource):
    """The line protocol read on a background thread, from UDP datagrams or a serial port.

    Each line's time is the sensor's own clock.  With ``host_clock=False`` (the default) it is
    mapped onto the host's monotonic clock by the smallest ``arrival - t`` seen over the last
    ``sync_window_s`` (a sender's clock origin is arbitrary; transport delay is what stays, and
    the alignment estimates the constant part); with ``host_clock=True`` the sender is trusted to
    stamp on this host's monotonic clock (a sender on the same machine).  At most ``buffer``
    samples wait between two ``read_new`` calls; older ones are dropped and counted
    (``overflow``), as are lines that are not protocol lines (``malformed``).

    ``kind`` is ``"udp"`` (``address`` = ``(host, port)``, bound by this side, loopback by
    default) or ``"serial"`` (``address`` = ``(device, baud)``, opened raw with termios; reopened
    with back-off after an error, meanwhile ``disconnected`` is true).
    """

    def __init__(
        self,
        kind: str,
        address: tuple,
        host_clock: bool = False,
        sync_window_s: float = 10.0,
        buffer: int = _BUFFER,
        stall_s: float = STALL_S,
    ):
        super().__init__(time.monotonic, stall_s)  # arrival times are real by nature
        self.kind = kind
        self.address = address
        self.host_clock = bool(host_clock)
        self.sync_window_s = float(sync_window_s)
        self.malformed = 0
        self.overflow = 0
        self.reopens = 0
        self._buffer: collections.deque = collections.deque()
        self._max = int(buffer)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._sync: list[float] = []  # [min of the current window, min of the previous, window start]
        self._sock: socket.socket | None = None
        self._fd: int | None = None
        if kind == "udp":
            host, port = address
            self.name = f"udp://{host}:{port}"
            try:
                self._sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                self._sock.bind((host, int(port)))
                self._sock.settimeout(0.05)
            except OSError as exc:
                if self._sock is not None:
                    self._sock.close()
                raise SourceError(f"cannot listen on {self.name}: {exc.strerror or exc}") from None
        elif kind == "serial":
            device, baud = address
            self.name = f"serial:{device}:{baud}"
            self._fd = self._open_serial()  # raises SourceError: a first open must work
        else:
            raise SourceError(f"unknown line transport {kind!r} (udp or serial)")
        self._thread = threading.Thread(target=self._run, name=f"mpar-motion-{kind}", daemon=True)
        self._thread.start()

    # -- transports

    def _open_serial(self) -> int:
        import termios
        import tty

        device, baud = self.address
        try:
            fd = os.open(device, os.O_RDWR | os.O_NOCTTY | os.O_NONBLOCK)
        except OSError as exc:
            raise SourceError(f"cannot open serial port {device}: {exc.strerror or exc}") from None
        try:
            tty.setraw(fd)
            attrs = termios.tcgetattr(fd)
            speed = getattr(termios, f"B{int(baud)}", None)
            if speed is None:
                raise SourceError(f"serial port {device}: unsupported baud rate {baud}")
            attrs[4] = attrs[5] = speed
            attrs[2] |= termios.CLOCAL | termios.CREAD
            termios.tcsetattr(fd, termios.TCSANOW, attrs)
        except termios.error as exc:
            os.close(fd)
            raise SourceError(f"serial port {device} is not a terminal: {exc}") from None
        except SourceError:
            os.close(fd)
            raise
        return fd

    def _run(self) -> None:
        pending = b""
        backoff = 0.25
        while not self._stop.is_set():
            if self.kind == "udp":
                try:
                    data = self._sock.recv(65536)
                except TimeoutError:
                    continue
                except OSError:
                    if self._stop.is_set():
                        return
                    self.disconnected = True
                    self._stop.wait(0.1)
                    continue
                self._lines(data.split(b"\n"))
                continue
            # serial: poll the fd, reopen after an error (unplugged adapter)
            if self._fd is None:
                if self._stop.wait(backoff):
                    return
                try:
                    self._fd = self._open_serial()
                    self.reopens += 1
                    self.disconnected = False
                    backoff = 0.25
                except SourceError:
                    backoff = min(backoff * 2.0, 4.0)
                continue
            import select

            try:
                ready, _, _ = select.select([self._fd], [], [], 0.05)
                if not ready:
                    continue
                data = os.read(self._fd, 4096)
                if not data:
                    raise OSError("end of file")
            except OSError:
                self.disconnected = True
                with contextlib.suppress(OSError):
                    os.close(self._fd)
                self._fd = None
                pending = b""
                continue
            pending += data
            *lines, pending = pending.split(b"\n")
            self._lines(lines)
            if len(pending) > 4096:  # no newline in sight: a wrong baud rate or not our protocol
                self.malformed += 1
                pending = b""

    def _lines(self, lines) -> None:
        arrival = time.monotonic()
        parsed = []
        for raw in lines:
            line = raw.decode("ascii", errors="replace").strip()
            if not line:
                continue
            try:
                p = parse_line(line)
            except ValueError:
                self.malformed += 1
                continue
            if p is not None:
                parsed.append(p)
        if not parsed:
            return
        with self._lock:
            for p in parsed:
                if len(self._buffer) >= self._max:
                    self._buffer.popleft()
                    self.overflow += 1
                self._buffer.append((arrival, p))

    # -- clock mapping and the polled side

    def _host_time(self, arrival_s: float, t_s: float) -> float:
        if self.host_clock or not math.isfinite(t_s):
            return t_s
        d = arrival_s - t_s
        if not self._sync:
            self._sync = [d, d, arrival_s]
        if arrival_s - self._sync[2] > self.sync_window_s:
            self._sync = [d, self._sync[0], arrival_s]  # slide: lets a drifting clock follow
        self._sync[0] = min(self._sync[0], d)
        return t_s + min(self._sync[0], self._sync[1])

    def _pull(self) -> list[MotionSample]:
        with self._lock:
            items = list(self._buffer)
            self._buffer.clear()
        out = []
        for arrival, (t, g, a) in items:
            out.append(MotionSample(self._host_time(arrival, t), g, a))
        return out

    def stats(self) -> dict:
        d = super().stats()
        d.update(malformed=self.malformed, overflow=self.overflow, reopens=self.reopens)
        return d

    def close(self) -> None:
        self._stop.set()
        if self._sock is not None:
            self._sock.close()
        self._thread.join(timeout=1.0)
        if self._fd is not None:
            with contextlib.suppress(OSError):
                os.close(self._fd)
            self._fd = None


# ---------------------------------------------------------------------------------------------
# Specs

_SPECS = "udp://HOST:PORT, serial:DEVICE[:BAUD], a .csv recording, or sim"


def open_motion_source(spec: str, clock: Callable[[], float] | None = None, **opts: Any) -> MotionSource:
    """Turn a motion-source spec into a source.

    * ``udp://HOST:PORT`` (``udp://:5005`` = ``udp://127.0.0.1:5005``): the line protocol on UDP.
    * ``serial:/dev/ttyUSB0`` or ``serial:/dev/ttyUSB0:460800`` (default 115200 baud).
    * ``PATH.csv`` or ``csv:PATH``: a recording, released against ``clock``.
    * ``sim`` is the simulated IMU of the simulated rig: the worker opens it
      (:class:`mpar_addon.sim.imu.SimImu` sits above this module), so it is refused here.

    Raises :class:`SourceError` with one line for an unknown or unopenable spec.
    """
    spec = str(spec).strip()
    if spec.startswith("udp://"):
        rest = spec[len("udp://") :]
        host, sep, port = rest.rpartition(":")
        if not sep or not port.isdigit() or not 0 < int(port) < 65536:
            raise SourceError(f"motion source {spec!r}: expected udp://HOST:PORT with a port 1-65535")
        return LineMotionSource("udp", (host or "127.0.0.1", int(port)), **opts)
    if spec.startswith("serial:"):
        rest = spec[len("serial:") :]
        device, sep, baud = rest.rpartition(":")
        if not sep or not baud.isdigit():
            device, baud = rest, "115200"
        if not device:
            raise SourceError(f"motion source {spec!r}: expected serial:DEVICE[:BAUD]")
        return LineMotionSource("serial", (device, int(baud)), **opts)
    if spec.startswith("csv:") or spec.lower().endswith(".csv"):
        path = spec[4:] if spec.startswith("csv:") else spec
        return CsvMotionSource(path, clock=clock, **opts)
    if spec == "sim":
        raise SourceError("motion source 'sim' is the simulated rig's IMU: only with --source sim")
    raise SourceError(f"unknown motion source {spec!r}; use {_SPECS}")


def main(argv: list[str] | None = None) -> int:
    """Show what a motion source delivers: ``python -m mpar_addon.motion.sources SPEC [SECONDS]``."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv or argv[0] in ("-h", "--help"):
        print(f"usage: python -m mpar_addon.motion.sources SPEC [SECONDS]  (SPEC: {_SPECS})")
        return 0 if argv else 2
    try:
        seconds = float(argv[1]) if len(argv) > 1 else 5.0
        src = open_motion_source(argv[0])
    except ValueError:
        print(f"error: SECONDS must be a number, got {argv[1]!r}", file=sys.stderr)
        return 2
    except MparError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    t_end = time.monotonic() + seconds
    n, last = 0, None
    try:
        while time.monotonic() < t_end:
            got = src.read_new()
            n += len(got)
            last = got[-1] if got else last
            time.sleep(0.05)
    except KeyboardInterrupt:
        pass
    finally:
        src.close()
    st = src.stats()
    print(
        f"{src.name}: {n} samples ({n / max(seconds, 1e-9):.0f}/s), "
        + ", ".join(
            f"{k} {st[k]}"
            for k in ("non_finite", "out_of_order", "duplicate", "malformed", "overflow")
            if k in st
        )
    )
    if last is not None:
        print(f"last: t {last.t_s:.4f} s, gyro {np.round(last.gyro_rad_s, 4).tolist()} rad/s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
