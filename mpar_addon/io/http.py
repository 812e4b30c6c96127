"""The http sink: a fullscreen page for a browser on the projector's machine, its vector stream,
and an MJPEG stream.

Endpoints (nothing else is served; no path from a request ever touches the file system):

* ``GET /`` — the page (``http_page.html`` with ``http_page.js`` inline, both beside this module;
  no external resources).  It fills the screen with a
  canvas, asks for fullscreen (browsers allow that only after a click or a key, or when started
  with ``--kiosk``/``--start-fullscreen``), reconnects with back-off when its stream drops, goes
  black when no new frame came for ``?hold=`` ms (default 2000: a stale overlay must not stay on
  the wall when the worker stops), and reports when each frame was painted.  Its mode is the
  sink's ``mode`` unless ``?mode=`` says otherwise:

  - ``vector`` (default): it reads ``/vector`` and draws each frame's display list on a 2D canvas
    (markers as cached per-id bitmaps at integer pixels with smoothing off, so they are the
    session's pixels exactly);
  - ``mjpeg``: it reads ``/stream``, decodes frames off the main thread (``createImageBitmap``)
    and hands them to a ``bitmaprenderer`` canvas without a copy (``?canvas=2d`` uses a 2D
    context's ``drawImage``).
* ``GET /vector`` — the display lists, one long response of length-prefixed binary messages
  (:func:`encode_display`; docs/IO.md): frames (``MPF1``: a JSON header, Int32 point counts,
  Float32 canvas coordinates) and raster patches (``MPP1``: PNG, sent once per connection while
  consecutive frames use it).  A frame pushed without ``meta["display"]`` goes whole, as JPEG.
* ``GET /stream`` — ``multipart/x-mixed-replace; boundary=mparframe`` of JPEG parts.  Each part
  carries ``X-Frame-Seq`` (the sink's own increasing frame number) and ``X-Capture-Timestamp``
  (the frame's capture time, seconds on the worker's :func:`time.monotonic` clock).  Plain MJPEG
  clients (VLC, ffmpeg, OpenCV) can read it.
* ``GET /clock`` — ``{"t": <worker monotonic seconds>}``; the page estimates its clock offset
  from the lowest round trip, so paint times are converted to the worker's clock even when the
  browser runs on another machine.
* ``POST /paint`` — ``{"reports": [[seq, t_paint_s], ...]}`` with paint times on the worker's
  clock; the sink turns them into capture-to-paint latency (``stats()["paint_latency"]``).

Security model: binds 127.0.0.1 by default and then checks the ``Host`` header (a DNS-rebinding
page cannot read the stream).  Another address needs ``allow_remote=True`` and then always a
token (random, 128 bits, unless given) that every request must carry as ``?token=``; compare is
constant-time.  A gate thread (:class:`~mpar_addon.io.http_gate.Gate`) reads each request whole before a handler thread
is spent on it: the request within ``request_timeout_s`` (else 408), the token checked on the
request line, pending connections capped per pool and per client address with the oldest pushed
out.  Stream clients are limited (``max_clients``, then 503; the page's ``?sid=`` keeps its
slot across reconnects), handler threads too; a stream client that does not read is dropped
(``socket_timeout_s``).  ``POST /paint`` is refused from another origin.  Packing and JPEG
encoding run on the sink's own thread, newest frame only, and only for the kind of stream someone
watches (JPEG at most ``max_fps`` times a second); every client thread sends the newest frame of
its kind and skips what it missed, so a slow client never blocks ``push``.
Malformed requests get a 4xx from the handler (the stdlib's 501/505 are mapped to 405/400) and
never a traceback.
"""

from __future__ import annotations

import base64
import functools
import hashlib
import hmac
import ipaddress
import json
import logging
import math
import secrets
import select
import socket
import struct
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from importlib import resources
from io import BytesIO
from typing import Any
from urllib.parse import parse_qs, urlencode, urlsplit

import cv2
import numpy as np

from ..errors import SinkError
from ..overlay import color_hex
from ..tags import tag_cells
from .http_gate import Gate, reply_bytes
from .options import HTTP_MODES, HTTP_OPTIONS
from .sink_base import LatencyStats, ThreadedSink

__all__ = ["HttpSink", "MODES", "PAGE_HTML", "encode_display", "is_loopback_host", "page_html"]

log = logging.getLogger(__name__)

BOUNDARY = "mparframe"
VECTOR_CONTENT_TYPE = "application/x-mpar-display"
_MAX_BODY = 64 * 1024
_FRESH_S = 2.0  # a new client gets the last frame only if it is this recent
_RESERVE_S = 10.0  # a page's stream slot stays its own this long after its stream ended
_MAX_REPORTS = 4096  # paint reports in one POST

MODES = HTTP_MODES  # what the page at / can show


def _page_file(name: str) -> str:
    """A file of the page, shipped beside this module (``http_page.js``, ``http_page.html``)."""
    return resources.files(__package__).joinpath(name).read_text(encoding="utf-8")


_PAGE_SCRIPT = _page_file("http_page.js")
_PAGE_TEMPLATE = _page_file("http_page.html")


def page_html(mode: str) -> str:
    """The page; ``mode`` (``"vector"``/``"mjpeg"``) is what it shows unless ``?mode=`` says otherwise."""
    if mode not in MODES:
        raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
    # The script goes in inline: the page needs no other request, and the CSP names its hash.
    return _PAGE_TEMPLATE.replace("__MPAR_MODE__", mode).replace("__MPAR_SCRIPT__", _PAGE_SCRIPT)


PAGE_HTML = page_html("vector")
_SCRIPT_HASH = base64.b64encode(hashlib.sha256(_PAGE_SCRIPT.encode()).digest()).decode()
_CSP = (
    f"default-src 'none'; script-src 'sha256-{_SCRIPT_HASH}'; style-src 'unsafe-inline'; "
    "connect-src 'self'; img-src 'self' blob:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
_PAGE_BYTES = {m: page_html(m).encode() for m in MODES}


def is_loopback_host(host: str) -> bool:
    """``True`` if ``host`` (a name or an address) only reaches this machine."""
    if host.lower() == "localhost":
        return True
    try:
        return ipaddress.ip_address(host.strip("[]")).is_loopback
    except ValueError:
        pass
    try:
        infos = socket.getaddrinfo(host, None)
    except OSError:
        return False
    return bool(infos) and all(ipaddress.ip_address(i[4][0]).is_loopback for i in infos)


# ---------------------------------------------------------------------------------------------
# The vector stream's messages


@functools.lru_cache(maxsize=1024)
def _cells_hex(tag_id: int) -> str:
    """A marker's 8x8 cells, row by row, 1 = white, as 16 hex digits (the page's tile cache key)."""
    bits = (tag_cells(tag_id) > 127).astype(np.uint8).reshape(-1)
    return f"{int(''.join(map(str, bits)), 2):016x}"


def _stroke_px(thickness_px: int) -> float:
    """The canvas line width that covers what ``cv2.polylines(..., thickness, LINE_AA)`` lights:
    OpenCV's anti-aliased thick lines come out about one pixel wider than ``thickness``."""
    t = int(thickness_px)
    return float(t) if t <= 1 else t + 1.0


class _PatchCache:
    """Raster patches by content: a patch is PNG-encoded once, and gets an id the page keeps."""

    def __init__(self, keep: int = 64) -> None:
        self._by_digest: OrderedDict[bytes, tuple[int, bytes]] = OrderedDict()
        self._keep = keep
        self._next_id = 1

    def get(self, patch: np.ndarray, alpha: np.ndarray) -> tuple[int, bytes]:
        """``(id, message)`` for a BGR ``patch`` with its ``alpha`` (``MPP1`` message, length first)."""
        h = hashlib.blake2b(digest_size=16)
        h.update(np.asarray(patch.shape, np.int64).tobytes())
        h.update(np.ascontiguousarray(patch).data)
        h.update(np.ascontiguousarray(alpha).data)
        key = h.digest()
        hit = self._by_digest.get(key)
        if hit is not None:
            self._by_digest.move_to_end(key)
            return hit
        bgra = np.dstack([patch, alpha])
        ok, png = cv2.imencode(".png", bgra, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:
            raise SinkError("PNG encoding of a raster patch failed")
        pid = self._next_id
        self._next_id += 1
        body = b"MPP1" + struct.pack("<I", pid) + png.tobytes()
        entry = (pid, struct.pack("<I", len(body)) + body)
        self._by_digest[key] = entry
        while len(self._by_digest) > self._keep:
            self._by_digest.popitem(last=False)
        return entry


def encode_display(
    display: Any,
    seq: int,
    t_capture_s: float | None,
    patches: _PatchCache,
    frame_jpeg: bytes | None = None,
    frame_size: tuple[int, int] | None = None,
) -> tuple[bytes, list[tuple[int, bytes]]]:
    """One ``MPF1`` message (length first) for a :class:`mpar_addon.session.DisplayList`.

    Layout after the u32 length: ``b"MPF1"``, u32 JSON length, u32 point-count entries, u32 float
    entries, the JSON header (``seq``, ``cap``, ``w``, ``h``, ``q`` quiet px, ``tiles``, ``ops``,
    ``nd`` dark polygons, ``jpeg`` bytes), zero padding to 4, Int32 point counts (one per path,
    in drawing order), Float32 ``x, y`` in canvas coordinates (OpenCV's pixel coordinates + 0.5:
    a canvas pixel's centre is at +0.5), then the JPEG when ``frame_jpeg`` is given (a frame with
    no display list: drawn whole).  ``display`` may be ``None`` only with ``frame_jpeg`` and
    its ``frame_size`` ``(width, height)``.

    Returns the message and the ``(id, MPP1 message)`` of every raster patch it uses.
    """
    counts: list[int] = []
    coords: list[np.ndarray] = []
    ops: list[list[Any]] = []
    used: list[tuple[int, bytes]] = []
    tiles: list[list[Any]] = []
    n_dark, quiet = 0, 0
    if display is None and (frame_jpeg is None or frame_size is None):
        raise ValueError("encode_display: no display list, and no whole frame with its size either")
    w, h = (int(v) for v in (frame_size if display is None else display.size))

    def add(points: Any) -> bool:
        p = np.asarray(points, np.float64).reshape(-1, 2)
        if len(p) < 2 or not np.all(np.isfinite(p)):
            return False
        counts.append(len(p))
        coords.append(p)
        return True

    if display is not None:
        quiet = int(display.quiet_px)
        for op in display.ops:
            colour = color_hex(op.color)
            if op.kind == "polyline":
                n = sum(add(p) for p in op.paths_px)
                if n:
                    ops.append(["L", colour, _stroke_px(op.thickness_px), int(bool(op.closed)), n])
            elif op.kind == "polygon":
                if op.paths_px and add(op.paths_px[0]):
                    outline = None if op.outline is None else color_hex(op.outline)
                    ops.append(["G", colour, outline, _stroke_px(op.outline_px)])
            elif op.kind == "text":
                (tw, _th), _base = cv2.getTextSize(
                    op.text, cv2.FONT_HERSHEY_SIMPLEX, op.font_scale, op.thickness_px
                )
                ox, oy = op.org_px
                ops.append(
                    [
                        "T",
                        colour,
                        op.text,
                        ox + 0.5,
                        oy + 0.5,
                        round(float(op.height_px), 2),
                        int(tw),
                        int(op.thickness_px),
                    ]
                )
            elif op.kind == "raster" and op.patch is not None and op.alpha is not None:
                pid, pmsg = patches.get(op.patch, op.alpha)
                used.append((pid, pmsg))
                ops.append(["R", pid, int(op.bbox[0]), int(op.bbox[1])])
        for q in display.dark_px:
            n_dark += add(q)
        tiles = [
            [int(t.id), int(t.x0), int(t.y0), int(t.cell_px), _cells_hex(int(t.id))] for t in display.tiles
        ]
    header = {
        "seq": int(seq),
        "cap": t_capture_s,
        "w": w,
        "h": h,
        "q": quiet,
        "tiles": tiles,
        "ops": ops,
        "nd": n_dark,
        "jpeg": len(frame_jpeg) if frame_jpeg else 0,
    }
    js = json.dumps(header, separators=(",", ":")).encode()
    xy = (np.concatenate(coords) + 0.5).astype("<f4") if coords else np.zeros((0, 2), "<f4")
    head = b"MPF1" + struct.pack("<III", len(js), len(counts), xy.size) + js
    head += b"\0" * (-len(head) % 4)
    body = b"".join((head, np.asarray(counts, "<i4").tobytes(), xy.tobytes(), frame_jpeg or b""))
    return struct.pack("<I", len(body)) + body, used


@dataclass(frozen=True)
class _Encoded:
    """A frame ready for the clients of one kind of stream."""

    seq: int
    data: bytes  # JPEG (mjpeg) or the length-prefixed MPF1 message (vector)
    t_capture_s: float | None
    t_encoded_s: float
    patches: tuple[tuple[int, bytes], ...] = ()  # vector: raster patches the frame uses


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 64

    def __init__(self, address: tuple[str, int], sink: HttpSink, family: socket.AddressFamily) -> None:
        self.address_family = family
        self.sink = sink
        self._heads: dict[socket.socket, bytes] = {}
        self._heads_lock = threading.Lock()
        super().__init__(address, _Handler)
        self.gate = Gate(self, sink.request_timeout_s, max_body=_MAX_BODY)

    def process_request(self, request: Any, client_address: Any) -> None:
        # Called on the accept thread: the gate reads the request, then calls dispatch.
        self.gate.admit(request, str(client_address[0]))

    def dispatch(self, request: socket.socket, addr: str, data: bytes) -> None:
        """Hand a complete request (``data``: its bytes) to a handler thread."""
        if not self.sink._conn_acquire():
            try:
                request.sendall(reply_bytes(503, "Service Unavailable", "Retry-After: 2\r\n"))
            except OSError:
                pass
            self.shutdown_request(request)
            return
        with self._heads_lock:
            self._heads[request] = data
        try:
            super().process_request(request, (addr, 0))
        except BaseException:
            with self._heads_lock:
                self._heads.pop(request, None)
            self.sink._conn_release()
            raise

    def take_head(self, request: socket.socket) -> bytes:
        with self._heads_lock:
            return self._heads.pop(request, b"")

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.sink._conn_release()

    def server_close(self) -> None:
        gate = getattr(self, "gate", None)  # None when the bind in __init__ failed
        if gate is not None:
            gate.close()
        super().server_close()

    def handle_error(self, request: Any, client_address: Any) -> None:
        import sys

        exc = sys.exc_info()[1]
        log.debug("http sink: connection from %s ended: %r", client_address, exc)


class _Handler(BaseHTTPRequestHandler):
    server: _Server
    server_version = "MPAR"
    sys_version = ""
    # The stdlib's default, HTTP/0.9, answers a garbled request line with a bare body and no
    # status line; every answer here has one.
    default_request_version = "HTTP/1.0"

    def setup(self) -> None:
        self.timeout = self.server.sink.socket_timeout_s
        super().setup()
        # The gate read the whole request already (line, headers, a small body): parse that.
        self.rfile = BytesIO(self.server.take_head(self.request))

    def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - stdlib signature
        log.debug("http sink: %s %s", self.address_string(), format % args)

    def send_error(self, code: int, message: str | None = None, explain: str | None = None) -> None:
        # The stdlib answers an unknown method with 501 and a bad version with 505: both are the
        # client's fault, so they get a 4xx here.
        if code == HTTPStatus.NOT_IMPLEMENTED:
            code, message = HTTPStatus.METHOD_NOT_ALLOWED, "method not allowed"
        elif code == HTTPStatus.HTTP_VERSION_NOT_SUPPORTED:
            code = HTTPStatus.BAD_REQUEST
        try:
            super().send_error(code, message, explain)
        except OSError:
            pass

    # -- routing -------------------------------------------------------------------------------
    def _route(self) -> tuple[str, dict[str, list[str]]] | None:
        """Parse the target and check host and token; ``None`` when an error was sent."""
        sink = self.server.sink
        try:
            parts = urlsplit(self.path)
            query = parse_qs(parts.query, max_num_fields=8)
        except ValueError:
            self.send_error(HTTPStatus.BAD_REQUEST, "bad request target")
            return None
        # An absolute-form target ("GET http://host/ HTTP/1.1") names the host itself.
        if not sink._host_ok(parts.netloc or self.headers.get("Host")):
            self.send_error(HTTPStatus.FORBIDDEN, "unexpected Host header")
            return None
        if sink.token is not None:
            given = (query.get("token") or [""])[0]
            if not hmac.compare_digest(given.encode(), sink.token.encode()):
                self.send_error(HTTPStatus.FORBIDDEN, "missing or wrong token")
                return None
        return parts.path, query

    def do_GET(self) -> None:  # noqa: N802 - stdlib naming
        routed = self._route()
        if routed is None:
            return
        path, query = routed
        if path in ("/", "/index.html"):
            mode = (query.get("mode") or [self.server.sink.mode])[0]
            if mode not in MODES:
                self.send_error(HTTPStatus.BAD_REQUEST, f"mode must be one of {', '.join(MODES)}")
                return
            self._send_bytes(
                _PAGE_BYTES[mode],
                "text/html; charset=utf-8",
                {
                    "Content-Security-Policy": _CSP,
                    "X-Frame-Options": "DENY",
                    "Referrer-Policy": "no-referrer",
                },
            )
        elif path == "/stream":
            self._stream("mjpeg", query)
        elif path == "/vector":
            self._stream("vector", query)
        elif path == "/clock":
            self._send_bytes(json.dumps({"t": time.monotonic()}).encode(), "application/json")
        elif path == "/favicon.ico":  # browsers ask for it; an empty answer keeps their console clean
            self.send_response(HTTPStatus.NO_CONTENT)
            self.end_headers()
        else:
            self.send_error(HTTPStatus.NOT_FOUND, "not found")

    def do_POST(self) -> None:  # noqa: N802 - stdlib naming
        routed = self._route()
        if routed is None:
            return
        if routed[0] != "/paint":
            self.send_error(HTTPStatus.NOT_FOUND, "not found")
            return
        # A browser names the page that sends a POST: only the sink's own page may report paints
        # (a cross-origin "simple" text/plain POST needs no preflight, so CORS alone does not stop it).
        origin = self.headers.get("Origin")
        if origin is not None and not self._same_origin(origin):
            self.send_error(HTTPStatus.FORBIDDEN, "cross-origin POST refused")
            return
        if (self.headers.get("Sec-Fetch-Site") or "same-origin") not in ("same-origin", "none"):
            self.send_error(HTTPStatus.FORBIDDEN, "cross-site POST refused")
            return
        length_text = self.headers.get("Content-Length")
        if length_text is None:
            self.send_error(HTTPStatus.LENGTH_REQUIRED, "Content-Length required")
            return
        length_text = length_text.strip()
        if not length_text.isdigit() or not length_text.isascii() or len(length_text) > 12:
            self.send_error(HTTPStatus.BAD_REQUEST, "bad Content-Length")
            return
        length = int(length_text)
        if length > _MAX_BODY:
            self.send_error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "body too large")
            return
        ctype = self.headers.get("Content-Type")
        if ctype is not None and ctype.split(";")[0].strip().lower() != "application/json":
            self.send_error(HTTPStatus.UNSUPPORTED_MEDIA_TYPE, "Content-Type must be application/json")
            return
        body = self.rfile.read(length)
        parsed = _paint_reports(body)
        if parsed is None:
            self.send_error(HTTPStatus.BAD_REQUEST, 'expected {"reports": [[seq, t_paint_s], ...]}')
            return
        self.server.sink._on_paint(parsed)
        self.send_response(HTTPStatus.NO_CONTENT)
        self.send_header("Cache-Control", "no-store")
        self.end_headers()

    def _same_origin(self, origin: str) -> bool:
        """``True`` if ``origin`` (an ``Origin`` header) is this server as the client reached it."""
        host = (self.headers.get("Host") or "").strip().lower()
        try:
            parts = urlsplit(origin.strip())
        except ValueError:
            return False
        return bool(host) and parts.scheme == "http" and parts.netloc.lower() == host and not parts.path

    # -- responses -----------------------------------------------------------------------------
    def _send_bytes(self, data: bytes, ctype: str, extra: dict[str, str] | None = None) -> None:
        self.send_response(HTTPStatus.OK)
        self.send_header("Content-Type", ctype)
        self.send_header("Content-Length", str(len(data)))
        self.send_header("Cache-Control", "no-store")
        self.send_header("X-Content-Type-Options", "nosniff")
        for k, v in (extra or {}).items():
            self.send_header(k, v)
        self.end_headers()
        self.wfile.write(data)

    def _stream(self, kind: str, query: dict[str, list[str]]) -> None:
        sink = self.server.sink
        sid = (query.get("sid") or [""])[0]
        if sid and not (len(sid) <= 64 and sid.replace("-", "").replace("_", "").isalnum() and sid.isascii()):
            self.send_error(HTTPStatus.BAD_REQUEST, "sid must be up to 64 letters, digits, - or _")
            return
        if not sink._stream_acquire(self.connection, kind, sid or None):
            self.send_response(HTTPStatus.SERVICE_UNAVAILABLE, "too many stream clients")
            self.send_header("Retry-After", "2")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        try:
            self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.send_response(HTTPStatus.OK)
            if kind == "mjpeg":
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            else:
                self.send_header("Content-Type", VECTOR_CONTENT_TYPE)
            self.send_header("Cache-Control", "no-store, no-cache, must-revalidate")
            self.send_header("Pragma", "no-cache")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            last = sink._initial_seq(kind)
            has: set[int] = set()  # vector: the patch ids the page holds (those of the last frame)
            while True:
                enc = sink._wait_frame(kind, last, 0.5)
                if sink._closing:
                    if kind == "mjpeg":
                        self.wfile.write(f"--{BOUNDARY}--\r\n".encode())
                    break
                if enc is None:
                    if self._client_gone():  # no frames to write, so check the socket itself
                        break
                    continue
                if kind == "mjpeg":
                    head = (
                        f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(enc.data)}\r\n"
                        f"X-Frame-Seq: {enc.seq}\r\n"
                        f"X-Capture-Timestamp: {'' if enc.t_capture_s is None else f'{enc.t_capture_s:.6f}'}\r\n"
                        f"X-Encode-Timestamp: {enc.t_encoded_s:.6f}\r\n\r\n"
                    ).encode()
                    self.wfile.write(b"".join((head, enc.data, b"\r\n")))
                else:
                    new = [m for pid, m in enc.patches if pid not in has]
                    self.wfile.write(b"".join((*new, enc.data)))
                    has = {pid for pid, _ in enc.patches}
                sink._on_sent(enc)
                last = enc.seq
        except OSError as exc:  # the client went away or stalled past the socket timeout
            log.debug("http sink: stream client %s gone: %r", self.client_address, exc)
        finally:
            sink._stream_release(self.connection)
        self.close_connection = True

    def _client_gone(self) -> bool:
        """``True`` if the stream client hung up (a stream client sends nothing after its request)."""
        try:
            readable, _, _ = select.select([self.connection], [], [], 0)
            return bool(readable) and self.connection.recv(1, socket.MSG_PEEK) == b""
        except (OSError, ValueError):
            return True


class HttpSink(ThreadedSink):
    """MJPEG and vector streams and the fullscreen page; see the module docstring.

    Args:
        host: address to bind; loopback by default.  Any other address needs ``allow_remote``.
        port: TCP port, 0 for one chosen by the OS (see :attr:`port`).
        mode: what the page at ``/`` shows: ``"vector"`` (default: the page draws the display
            list the worker pushes with each frame, ``meta["display"]``) or ``"mjpeg"`` (the JPEG
            stream).  Both streams are always served (``/vector``, ``/stream``); ``/?mode=``
            overrides per page.
        allow_remote: the explicit opt-in to bind a non-loopback address.
        token: the URL token; generated when binding remotely and not given.  When given with a
            loopback bind, it is required there too.
        max_clients: concurrent stream clients (both kinds together); more get 503.
        jpeg_quality: 1..100.
        max_fps: the MJPEG encoder starts a frame no sooner than ``1 / max_fps`` after the previous
            start (newest frame wins, nothing is queued): no projector shows more than its refresh
            rate, and a 1080p encode takes ~10 ms of a core.  0 = no cap.
        socket_timeout_s: a stream client that does not read for this long is dropped.
        request_timeout_s: the whole request (line, headers, body) must arrive within this long
            of the connection's accept, else 408 (slow clients cannot hold the server; see
            :class:`~mpar_addon.io.http_gate.Gate`).
        copy: copy frames on push (the caller may then reuse its buffer).
    """

    kind = "http"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        mode: str = "vector",
        allow_remote: bool = False,
        token: str | None = None,
        max_clients: int = 4,
        jpeg_quality: int = 85,
        max_fps: float = 60.0,
        socket_timeout_s: float = 5.0,
        request_timeout_s: float = 3.0,
        copy: bool = True,
    ) -> None:
        super().__init__(copy=copy, drop=True)
        why = HTTP_OPTIONS.problem(
            {"host": host, "port": port, "mode": mode, "max_clients": max_clients, "token": token}
            | {"jpeg_quality": jpeg_quality, "max_fps": max_fps}
        )
        if why is not None:
            raise SinkError(f"http sink: {why}")
        host = host.strip("[]")
        self.loopback = is_loopback_host(host)
        if not self.loopback and not allow_remote:
            raise SinkError(
                f"http sink: binding {host} would expose the projector stream to the network; "
                "pass allow_remote (--allow-remote) to do it, a token is then required"
            )
        self.token: str | None = token if token else (None if self.loopback else secrets.token_urlsafe(16))
        self.host = host
        self.mode = mode
        self.max_clients = int(max_clients)
        self.max_fps = float(max_fps)
        self.socket_timeout_s = float(socket_timeout_s)
        if not (isinstance(request_timeout_s, int | float) and 0.1 <= request_timeout_s <= 60.0):
            raise SinkError(
                f"http sink: request_timeout_s must be within 0.1..60 s, got {request_timeout_s!r}"
            )
        self.request_timeout_s = float(request_timeout_s)
        self._reserved: dict[str, float] = {}  # page id -> until when its stream slot stays its own
        self._stream_sid: dict[socket.socket, str] = {}
        self._params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        self._min_encode_period_s = 1.0 / self.max_fps if self.max_fps > 0 else 0.0
        self._last_encode_start = -1e9
        self._deferred: tuple[np.ndarray, dict[str, Any]] | None = None  # mjpeg, waiting for its slot
        self._max_connections = self.max_clients + 8
        self._connections = 0
        self._streams: dict[socket.socket, str] = {}
        self._clients_served = 0
        self._closing = False
        self._frame_cond = threading.Condition()
        self._latest: dict[str, _Encoded | None] = {k: None for k in MODES}
        self._last_raw: tuple[np.ndarray | None, dict[str, Any]] | None = None
        self._capture_by_seq: OrderedDict[int, float] = OrderedDict()
        self._patches = _PatchCache()
        self._last_sent_seq = -1
        self._last_output_seq = -1
        self._skipped_no_client = 0
        self._skipped_rate = 0
        self._jpeg_bytes = 0
        self._vector_bytes = 0
        self.encode_time = LatencyStats()
        self.vector_encode_time = LatencyStats()
        self.send_latency = LatencyStats()
        self.paint_latency = LatencyStats()
        family = socket.AF_INET6 if ":" in host else socket.AF_INET
        try:
            self._server = _Server((host, int(port)), self, family)
        except OSError as exc:
            raise SinkError(f"http sink: cannot listen on {host}:{port}: {exc.strerror or exc}") from exc
        self.port: int = self._server.server_address[1]
        self._allowed_hosts = self._loopback_host_names() if self.loopback else None
        self._serve_thread = threading.Thread(
            target=self._server.serve_forever,
            kwargs={"poll_interval": 0.1},
            name="mpar-http-serve",
            daemon=True,
        )
        self._serve_thread.start()
        try:
            self._start_thread("mpar-http-encode")
        except BaseException:
            self._server.shutdown()
            self._server.server_close()
            raise
        log.info("http sink: serving %s (%s page)", self.url, self.mode)

    # -- public ----------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        """The page's address, with the token when one is required: print it for the operator."""
        host = self.host
        if host in ("0.0.0.0", "::", ""):
            host = socket.gethostname()
        elif ":" in host:
            host = f"[{host}]"
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    @property
    def stream_url(self) -> str:
        """The bare MJPEG stream's address (for VLC, ffmpeg, OpenCV)."""
        base = self.url.split("?")[0] + "stream"
        return base + (f"?token={self.token}" if self.token else "")

    def page_url(self, mode: str | None = None, **params: Any) -> str:
        """The page's address for ``mode`` (default: the sink's) and extra query ``params``."""
        q = {"token": self.token} if self.token else {}
        if mode is not None:
            q["mode"] = mode
        q.update({k: str(v) for k, v in params.items()})
        return self.url.split("?")[0] + ("?" + urlencode(q) if q else "")

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        with self._frame_cond:
            kinds = list(self._streams.values())
        out.update(
            mode=self.mode,
            clients=len(kinds),
            mjpeg_clients=kinds.count("mjpeg"),
            vector_clients=kinds.count("vector"),
            clients_served=self._clients_served,
            skipped_no_client=self._skipped_no_client,
            skipped_rate_cap=self._skipped_rate,
            jpeg_bytes=self._jpeg_bytes,
            vector_bytes=self._vector_bytes,
            encode_ms=self.encode_time.summary(),
            vector_encode_ms=self.vector_encode_time.summary(),
            send_latency=self.send_latency.summary(),
            paint_latency=self.paint_latency.summary(),
            pending=self._server.gate.pending(),
            gate=dict(self._server.gate.counts),
            url=self.url,
        )
        return out

    def close(self, timeout_s: float = 5.0) -> None:
        """Encode and send the pending frame (clients get ~0.5 s), then stop serving."""
        if self._closing:
            return
        super().close(timeout_s)
        deadline = time.monotonic() + 0.5
        with self._frame_cond:
            latest = max((e.seq for e in self._latest.values() if e is not None), default=-1)
            while self._streams and self._last_sent_seq < latest and time.monotonic() < deadline:
                self._frame_cond.wait(0.05)
            self._closing = True
            self._frame_cond.notify_all()
            streams = list(self._streams)
        time.sleep(0.05)  # let stream threads write the closing boundary
        for sock in streams:  # unblock threads stuck sending to a stalled client
            try:
                sock.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        self._server.shutdown()
        self._server.server_close()
        self._serve_thread.join(timeout_s)

    # -- caller side -----------------------------------------------------------------------------
    def _prepare(self, frame_bgr: np.ndarray, meta: dict[str, Any]) -> np.ndarray | None:
        # A frame with a display list needs its pixels only for MJPEG clients: skip the copy
        # (~1 ms for 1080p) when none watches; a client that comes later starts with the next frame.
        if meta.get("display") is not None:
            with self._frame_cond:
                mjpeg = "mjpeg" in self._streams.values()
            if not mjpeg:
                return None
        return super()._prepare(frame_bgr, meta)

    # -- encoder thread --------------------------------------------------------------------------
    def _output(self, frame_bgr: np.ndarray | None, meta: dict[str, Any]) -> None:
        with self._frame_cond:
            kinds = set(self._streams.values())
            self._last_raw = (frame_bgr, meta)
        if not kinds:
            self._skipped_no_client += 1
            self._deferred = None
            return
        if "vector" in kinds:
            self._publish_vector(frame_bgr, meta)
        if "mjpeg" in kinds and frame_bgr is not None:
            if self._deferred is not None:
                self._skipped_rate += 1  # superseded while it waited for the encoder's slot
            self._deferred = (frame_bgr, meta)
            self._encode_due()

    def _tick(self) -> None:
        self._encode_due()

    def _thread_stop(self) -> None:
        self._encode_due(force=True)  # the last frame is sent on close, cap or not

    def _publish_vector(self, frame_bgr: np.ndarray | None, meta: dict[str, Any]) -> None:
        display = meta.get("display")
        t0 = time.monotonic()
        jpeg = None
        if display is None:  # a frame without a display list (raw frames): sent whole
            if frame_bgr is None:
                return
            ok, buf = cv2.imencode(".jpg", frame_bgr, self._params)
            if not ok:
                raise SinkError("JPEG encoding failed")
            jpeg = buf.tobytes()
        seq = int(meta["push_index"])
        t_cap = _capture_time(meta)
        size = None if frame_bgr is None else (frame_bgr.shape[1], frame_bgr.shape[0])
        data, used = encode_display(display, seq, t_cap, self._patches, jpeg, size)
        t1 = time.monotonic()
        self.vector_encode_time.record(t1 - t0, t1)
        self._vector_bytes = len(data)
        self._publish("vector", _Encoded(seq, data, t_cap, t1, tuple(used)), meta)

    def _encode_due(self, force: bool = False) -> None:
        """Encode the deferred MJPEG frame if the rate cap allows it now (or ``force``)."""
        if self._deferred is None:
            self._poll_s = 0.05
            return
        now = time.monotonic()
        due = self._last_encode_start + self._min_encode_period_s
        if now < due and not force:
            self._poll_s = max(due - now, 0.0005)  # the encoder thread wakes up when it is due
            return
        self._poll_s = 0.05
        frame_bgr, meta = self._deferred
        self._deferred = None
        self._last_encode_start = now
        ok, buf = cv2.imencode(".jpg", frame_bgr, self._params)
        if not ok:
            raise SinkError("JPEG encoding failed")
        t1 = time.monotonic()
        self.encode_time.record(t1 - now, t1)
        enc = _Encoded(int(meta["push_index"]), buf.tobytes(), _capture_time(meta), t1)
        self._jpeg_bytes = len(enc.data)
        self._publish("mjpeg", enc, meta)

    def _publish(self, kind: str, enc: _Encoded, meta: dict[str, Any]) -> None:
        with self._frame_cond:
            self._latest[kind] = enc
            if enc.t_capture_s is not None:
                self._capture_by_seq[enc.seq] = enc.t_capture_s
                while len(self._capture_by_seq) > 512:
                    self._capture_by_seq.popitem(last=False)
            first = enc.seq > self._last_output_seq
            if first:
                self._last_output_seq = enc.seq
            self._frame_cond.notify_all()
        if first:  # capture -> output counts the first stream a frame was published on
            self._record_output(meta, enc.t_encoded_s)

    # -- client threads --------------------------------------------------------------------------
    def _conn_acquire(self) -> bool:
        with self._frame_cond:
            if self._closing or self._connections >= self._max_connections:
                return False
            self._connections += 1
            return True

    def _conn_release(self) -> None:
        with self._frame_cond:
            self._connections -= 1

    def _stream_acquire(self, sock: socket.socket, kind: str, sid: str | None = None) -> bool:
        """Take a stream slot.  ``sid`` is the page's own id (``?sid=``): a page that reconnects
        takes over the slot its old stream holds (that stream is ended), and a slot a page's
        stream held stays that page's for :data:`_RESERVE_S` after it ended, so the page's
        reconnect gets in even when other clients wait for slots."""
        old: socket.socket | None = None
        with self._frame_cond:
            now = time.monotonic()
            self._reserved = {k: t for k, t in self._reserved.items() if t > now}
            if sid is not None:
                old = next((s for s, i in self._stream_sid.items() if i == sid), None)
            held = len(self._streams) - (old is not None)
            reserved = sum(1 for k in self._reserved if k != sid and k not in self._stream_sid.values())
            if self._closing or held + reserved >= self.max_clients:
                return False
            if old is not None:
                self._streams.pop(old, None)
                self._stream_sid.pop(old, None)
            if sid is not None:
                self._reserved.pop(sid, None)
            first = kind not in self._streams.values()
            self._streams[sock] = kind
            if sid is not None:
                self._stream_sid[sock] = sid
            self._clients_served += 1
            raw = self._last_raw
            latest = self._latest[kind]
        if old is not None:  # the page's previous stream: end it, its thread sees the error
            try:
                old.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        # Nobody watched this kind, so the newest frame was not encoded for it: do it now.
        if first and raw is not None and time.monotonic() - raw[1]["t_push_s"] < _FRESH_S:
            usable = raw[0] is not None or (kind == "vector" and raw[1].get("display") is not None)
            if usable and (latest is None or latest.seq < raw[1]["push_index"]):
                self._slot.put(raw)
        return True

    def _stream_release(self, sock: socket.socket) -> None:
        with self._frame_cond:
            self._streams.pop(sock, None)
            sid = self._stream_sid.pop(sock, None)
            if sid is not None and not self._closing:
                self._reserved[sid] = time.monotonic() + _RESERVE_S
            self._frame_cond.notify_all()

    def _initial_seq(self, kind: str = "mjpeg") -> int:
        """A new client starts with the latest frame if it is recent, else waits for the next."""
        with self._frame_cond:
            latest = self._latest[kind]
            if latest is not None and time.monotonic() - latest.t_encoded_s < _FRESH_S:
                return latest.seq - 1
            return latest.seq if latest is not None else -1

    def _wait_frame(self, kind: str, after_seq: int, timeout_s: float) -> _Encoded | None:
        with self._frame_cond:

            def newer() -> bool:
                e = self._latest[kind]
                return e is not None and e.seq > after_seq

            self._frame_cond.wait_for(lambda: self._closing or newer(), timeout_s)
            return self._latest[kind] if newer() else None

    def _on_sent(self, enc: _Encoded) -> None:
        t = time.monotonic()
        with self._frame_cond:
            first = enc.seq > self._last_sent_seq
            if first:
                self._last_sent_seq = enc.seq
            self._frame_cond.notify_all()
        if first:
            self.send_latency.record(None if enc.t_capture_s is None else t - enc.t_capture_s, t)

    def _on_paint(self, reports: list[tuple[int, float]]) -> None:
        for seq, t_paint in reports:
            with self._frame_cond:
                t_cap = self._capture_by_seq.get(seq)
            if t_cap is None:
                continue
            lat = t_paint - t_cap
            if -0.05 < lat < 60.0:  # a report from a badly synchronised clock is ignored
                self.paint_latency.record(max(lat, 0.0), t_paint)

    def _host_ok(self, host_header: str | None) -> bool:
        if self._allowed_hosts is None or host_header is None:
            return True
        return host_header.strip().lower() in self._allowed_hosts

    def _loopback_host_names(self) -> set[str]:
        names = {"localhost", "127.0.0.1", "[::1]", self.host.lower()}
        if ":" in self.host:
            names.add(f"[{self.host.lower()}]")
        return names | {f"{n}:{self.port}" for n in names}


def _paint_reports(body: bytes) -> list[tuple[int, float]] | None:
    """The ``[(seq, t_paint_s), ...]`` of a ``POST /paint`` body, or ``None`` if it is malformed
    (not JSON, nested too deep, a number out of range, not finite, the wrong shape)."""
    try:
        data = json.loads(body, parse_constant=lambda name: None)
    except (ValueError, RecursionError, UnicodeDecodeError):
        return None
    reports = data.get("reports") if isinstance(data, dict) else None
    if not isinstance(reports, list) or len(reports) > _MAX_REPORTS:
        return None
    out = []
    for r in reports:
        if not (isinstance(r, list) and len(r) == 2):
            return None
        seq, t = r
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**63:
            return None
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            return None
        out.append((seq, float(t)))
    return out


def _capture_time(meta: dict[str, Any]) -> float | None:
    t = meta.get("t_capture_s")
    return float(t) if isinstance(t, int | float) and not isinstance(t, bool) else None
