"""The http sink: an MJPEG stream plus a fullscreen page for a browser on the projector's machine.

Endpoints (nothing else is served; no path from a request ever touches the file system):

* ``GET /`` — the page (HTML/JS inline, no external resources).  It draws the stream on a canvas
  that fills the screen, asks for fullscreen (browsers allow that only after a click or a key, or
  when started with ``--kiosk``/``--start-fullscreen``), reconnects with back-off when the stream
  drops, goes black when no new frame came for ``?hold=`` ms (default 2000: a stale overlay must
  not stay on the wall when the worker stops), and reports when each frame was painted.
  Frames are decoded off the main thread (``createImageBitmap``) and handed to a
  ``bitmaprenderer`` canvas without a copy (``?canvas=2d`` uses a 2D context's ``drawImage``).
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
constant-time.  Stream clients are limited (``max_clients``, then 503), total connections too;
sockets time out (slow or stuck clients are dropped, ``socket_timeout_s``).  JPEG encoding runs on
the sink's own thread, newest frame only, and only while someone watches; every client thread
sends the newest encoded frame and skips what it missed, so a slow client never blocks ``push``.
Malformed requests get a 4xx from the handler (the stdlib's 501/505 are mapped to 405/400) and
never a traceback.
"""

from __future__ import annotations

import base64
import hashlib
import hmac
import ipaddress
import json
import logging
import secrets
import select
import socket
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from http import HTTPStatus
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from typing import Any
from urllib.parse import parse_qs, urlsplit

import cv2
import numpy as np

from .errors import SinkError
from .sinks import LatencyStats, ThreadedSink

__all__ = ["HttpSink", "PAGE_HTML", "is_loopback_host"]

log = logging.getLogger(__name__)

BOUNDARY = "mparframe"
_MAX_BODY = 64 * 1024
_FRESH_S = 2.0  # a new client gets the last frame only if it is this recent

_PAGE_SCRIPT = r"""
"use strict";
(() => {
  const P = new URLSearchParams(location.search);
  const token = P.get("token") || "";
  const holdMs = Number(P.get("hold")) || 2000;
  const q = token ? "?token=" + encodeURIComponent(token) : "";
  const canvas = document.getElementById("c");
  // "bitmaprenderer" hands the decoded bitmap to the canvas without a copy; a 2D context's
  // drawImage copies 1920x1080 pixels per frame (several ms in software rendering).
  const bmr = P.get("canvas") === "2d" ? null : canvas.getContext("bitmaprenderer");
  const ctx = bmr ? null : canvas.getContext("2d", { alpha: false });
  const msg = document.getElementById("msg");
  const S = (window.mpar = {
    state: "connecting", connects: 0, received: 0, frames: 0, painted: 0, skipped: 0,
    lastSeq: -1, lastCaptureS: null, offsetMs: null, rttMs: null, blank: true, errors: 0,
    lastError: null, fullscreen: false, fullscreenRequested: false, fullscreenError: null,
    renderer: bmr ? "bitmaprenderer" : "2d", decodeMs: null, presentLagMs: null,
  });
  const ema = (old, v) => (old === null ? v : old + 0.05 * (v - old));
  let lastFrameAt = -1e9, reports = [], pending = null, decoding = false;
  let toDraw = null, rafPending = false, backoff = 250;
  const sleep = (ms) => new Promise((r) => setTimeout(r, ms));

  async function syncClock() {
    let best = null;
    for (let i = 0; i < 5; i++) {
      const t0 = performance.now();
      const r = await fetch("/clock" + q, { cache: "no-store" });
      if (!r.ok) throw new Error("clock HTTP " + r.status);
      const j = await r.json();
      const t1 = performance.now();
      if (!best || t1 - t0 < best.rtt) best = { rtt: t1 - t0, off: j.t * 1000 - (t0 + t1) / 2 };
    }
    S.offsetMs = best.off;
    S.rttMs = best.rtt;
  }

  class Buf {
    constructor() { this.a = new Uint8Array(1 << 20); this.s = 0; this.n = 0; }
    push(c) {
      if (this.n + c.length > this.a.length) {
        const live = this.n - this.s;
        if (live + c.length > this.a.length) {
          let cap = this.a.length * 2;
          while (cap < live + c.length) cap *= 2;
          const b = new Uint8Array(cap);
          b.set(this.a.subarray(this.s, this.n));
          this.a = b;
        } else {
          this.a.copyWithin(0, this.s, this.n);
        }
        this.n = live; this.s = 0;
      }
      this.a.set(c, this.n); this.n += c.length;
    }
    headerEnd() {
      const a = this.a;
      for (let i = this.s; i + 3 < this.n; i++) {
        if (a[i] === 13 && a[i + 1] === 10 && a[i + 2] === 13 && a[i + 3] === 10) return i;
      }
      return -1;
    }
  }

  function parseHeaders(text) {
    const h = {};
    for (const line of text.split("\r\n")) {
      const k = line.indexOf(":");
      if (k > 0 && !line.startsWith("--")) h[line.slice(0, k).trim().toLowerCase()] = line.slice(k + 1).trim();
    }
    return h;
  }

  async function readStream() {
    const r = await fetch("/stream" + q, { cache: "no-store" });
    if (!r.ok) throw new Error("stream HTTP " + r.status);
    S.state = "streaming"; S.connects++; backoff = 250;
    const rd = r.body.getReader();
    const B = new Buf();
    let need = null, hdr = null;
    for (;;) {
      const { value, done } = await rd.read();
      if (done) throw new Error("stream ended");
      B.push(value);
      for (;;) {
        if (need === null) {
          const e = B.headerEnd();
          if (e < 0) break;
          hdr = parseHeaders(new TextDecoder().decode(B.a.subarray(B.s, e)));
          B.s = e + 4;
          need = parseInt(hdr["content-length"], 10);
          if (!(need >= 0)) throw new Error("part without Content-Length");
        }
        if (B.n - B.s < need) break;
        const jpeg = B.a.slice(B.s, B.s + need);
        B.s += need; need = null;
        S.received++;
        pending = { seq: Number(hdr["x-frame-seq"]), cap: Number(hdr["x-capture-timestamp"]), jpeg };
        if (!decoding) decodeNext();
      }
    }
  }

  async function decodeNext() {
    decoding = true;
    while (pending) {
      const f = pending; pending = null;
      try {
        const t0 = performance.now();
        const bmp = await createImageBitmap(new Blob([f.jpeg], { type: "image/jpeg" }), {
          colorSpaceConversion: "none", premultiplyAlpha: "none", imageOrientation: "none",
        });
        S.decodeMs = ema(S.decodeMs, performance.now() - t0);
        if (toDraw) { toDraw.bmp.close(); S.skipped++; }
        toDraw = { bmp, f };
        if (!rafPending) { rafPending = true; requestAnimationFrame(drawNow); }
      } catch (e) { S.errors++; S.lastError = String(e); }
    }
    decoding = false;
  }

  function drawNow() {
    rafPending = false;
    const d = toDraw; toDraw = null;
    if (!d) return;
    if (canvas.width !== d.bmp.width || canvas.height !== d.bmp.height) {
      canvas.width = d.bmp.width; canvas.height = d.bmp.height;
    }
    if (bmr) {
      bmr.transferFromImageBitmap(d.bmp);  // the canvas now owns the bitmap
    } else {
      ctx.drawImage(d.bmp, 0, 0);
      d.bmp.close();
    }
    S.frames++; S.lastSeq = d.f.seq; S.lastCaptureS = d.f.cap; S.blank = false;
    lastFrameAt = performance.now();
    // A task queued from an animation-frame callback runs once that frame's rendering (style,
    // layout, paint, commit to the compositor) is done: that is the paint time reported.  The
    // next animation frame (the frame after, when the compositor has presented this one) is
    // kept as presentLagMs, for benchmarks that want the more conservative figure.
    setTimeout(() => {
      const tPaint = performance.now();
      S.painted++;
      if (S.offsetMs !== null && reports.length < 1000) reports.push([d.f.seq, (tPaint + S.offsetMs) / 1000]);
      requestAnimationFrame(() => { S.presentLagMs = ema(S.presentLagMs, performance.now() - tPaint); });
    }, 0);
  }

  function blank() {
    if (bmr) {
      bmr.transferFromImageBitmap(null);  // transparent: the black page shows through
    } else {
      ctx.fillStyle = "#000"; ctx.fillRect(0, 0, canvas.width, canvas.height);
    }
    S.blank = true;
  }

  setInterval(() => {
    if (!reports.length) return;
    const body = JSON.stringify({ reports }); reports = [];
    fetch("/paint" + q, { method: "POST", body, headers: { "Content-Type": "application/json" }, cache: "no-store" })
      .catch(() => {});
  }, 500);

  setInterval(() => {
    if (!S.blank && performance.now() - lastFrameAt > holdMs) {
      blank();
    }
    msg.textContent = S.state === "streaming" ? "" : "MPAR: " + S.state;
  }, 100);

  setInterval(() => { if (S.state === "streaming") syncClock().catch(() => {}); }, 10000);

  function goFullscreen() {
    S.fullscreenRequested = true;
    const el = document.documentElement;
    if (document.fullscreenElement || !el.requestFullscreen) return;
    el.requestFullscreen({ navigationUI: "hide" }).then(() => { S.fullscreenError = null; })
      .catch((e) => { S.fullscreenError = String(e); });
  }
  document.addEventListener("fullscreenchange", () => { S.fullscreen = !!document.fullscreenElement; });
  for (const ev of ["click", "keydown", "touchend"]) addEventListener(ev, goFullscreen);
  goFullscreen();
  if (navigator.wakeLock) navigator.wakeLock.request("screen").catch(() => {});

  (async () => {
    for (;;) {
      try { await syncClock(); await readStream(); }
      catch (e) { S.lastError = String(e); }
      S.state = "reconnecting";
      await sleep(backoff);
      backoff = Math.min(backoff * 2, 2000);
    }
  })();
})();
"""

PAGE_HTML = (
    '<!doctype html>\n<html><head><meta charset="utf-8">'
    '<meta name="viewport" content="width=device-width,initial-scale=1">'
    "<title>MPAR projector</title><style>"
    "html,body{margin:0;height:100%;background:#000;overflow:hidden;cursor:none}"
    "canvas{display:block;width:100vw;height:100vh;object-fit:contain;background:#000}"
    "#msg{position:fixed;left:8px;bottom:6px;font:12px sans-serif;color:#444}"
    '</style></head><body><canvas id="c" width="16" height="9"></canvas><div id="msg"></div>'
    f"<script>{_PAGE_SCRIPT}</script></body></html>\n"
)
_SCRIPT_HASH = base64.b64encode(hashlib.sha256(_PAGE_SCRIPT.encode()).digest()).decode()
_CSP = (
    f"default-src 'none'; script-src 'sha256-{_SCRIPT_HASH}'; style-src 'unsafe-inline'; "
    "connect-src 'self'; img-src 'self' blob:; base-uri 'none'; form-action 'none'; frame-ancestors 'none'"
)
_PAGE_BYTES = PAGE_HTML.encode()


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


@dataclass(frozen=True)
class _Encoded:
    seq: int
    jpeg: bytes
    t_capture_s: float | None
    t_encoded_s: float


class _Server(ThreadingHTTPServer):
    daemon_threads = True
    allow_reuse_address = True
    request_queue_size = 16

    def __init__(self, address: tuple[str, int], sink: HttpSink, family: socket.AddressFamily) -> None:
        self.address_family = family
        self.sink = sink
        super().__init__(address, _Handler)

    def process_request(self, request: Any, client_address: Any) -> None:
        if not self.sink._conn_acquire():
            try:
                request.sendall(
                    b"HTTP/1.0 503 Service Unavailable\r\nRetry-After: 2\r\nContent-Length: 0\r\n\r\n"
                )
            except OSError:
                pass
            self.shutdown_request(request)
            return
        try:
            super().process_request(request, client_address)
        except BaseException:
            self.sink._conn_release()
            raise

    def process_request_thread(self, request: Any, client_address: Any) -> None:
        try:
            super().process_request_thread(request, client_address)
        finally:
            self.sink._conn_release()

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
        path, _query = routed
        if path in ("/", "/index.html"):
            self._send_bytes(
                _PAGE_BYTES,
                "text/html; charset=utf-8",
                {
                    "Content-Security-Policy": _CSP,
                    "X-Frame-Options": "DENY",
                    "Referrer-Policy": "no-referrer",
                },
            )
        elif path == "/stream":
            self._stream()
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
        length_text = self.headers.get("Content-Length")
        if length_text is None:
            self.send_error(HTTPStatus.LENGTH_REQUIRED, "Content-Length required")
            return
        try:
            length = int(length_text)
        except ValueError:
            self.send_error(HTTPStatus.BAD_REQUEST, "bad Content-Length")
            return
        if length < 0:
            self.send_error(HTTPStatus.BAD_REQUEST, "bad Content-Length")
            return
        if length > _MAX_BODY:
            self.send_error(HTTPStatus.REQUEST_ENTITY_TOO_LARGE, "body too large")
            return
        body = self.rfile.read(length)
        try:
            data = json.loads(body)
            reports = data["reports"]
            parsed = [(int(seq), float(t)) for seq, t in reports]
        except (ValueError, TypeError, KeyError):
            self.send_error(HTTPStatus.BAD_REQUEST, 'expected {"reports": [[seq, t_paint_s], ...]}')
            return
        self.server.sink._on_paint(parsed)
        self.send_response(HTTPStatus.NO_CONTENT)
        self.send_header("Cache-Control", "no-store")
        self.end_headers()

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

    def _stream(self) -> None:
        sink = self.server.sink
        if not sink._stream_acquire(self.connection):
            self.send_response(HTTPStatus.SERVICE_UNAVAILABLE, "too many stream clients")
            self.send_header("Retry-After", "2")
            self.send_header("Content-Length", "0")
            self.end_headers()
            return
        try:
            self.connection.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.send_response(HTTPStatus.OK)
            self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY}")
            self.send_header("Cache-Control", "no-store, no-cache, must-revalidate")
            self.send_header("Pragma", "no-cache")
            self.send_header("X-Content-Type-Options", "nosniff")
            self.end_headers()
            last = sink._initial_seq()
            while True:
                enc = sink._wait_frame(last, 0.5)
                if sink._closing:
                    self.wfile.write(f"--{BOUNDARY}--\r\n".encode())
                    break
                if enc is None:
                    if self._client_gone():  # no frames to write, so check the socket itself
                        break
                    continue
                head = (
                    f"--{BOUNDARY}\r\nContent-Type: image/jpeg\r\nContent-Length: {len(enc.jpeg)}\r\n"
                    f"X-Frame-Seq: {enc.seq}\r\n"
                    f"X-Capture-Timestamp: {'' if enc.t_capture_s is None else f'{enc.t_capture_s:.6f}'}\r\n"
                    f"X-Encode-Timestamp: {enc.t_encoded_s:.6f}\r\n\r\n"
                ).encode()
                self.wfile.write(b"".join((head, enc.jpeg, b"\r\n")))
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
    """MJPEG server and fullscreen page; see the module docstring for endpoints and security.

    Args:
        host: address to bind; loopback by default.  Any other address needs ``allow_remote``.
        port: TCP port, 0 for one chosen by the OS (see :attr:`port`).
        allow_remote: the explicit opt-in to bind a non-loopback address.
        token: the URL token; generated when binding remotely and not given.  When given with a
            loopback bind, it is required there too.
        max_clients: concurrent ``/stream`` clients; more get 503.
        jpeg_quality: 1..100.
        socket_timeout_s: a client that does not read (or send its request) for this long is
            dropped.
        copy: copy frames on push (the caller may then reuse its buffer).
    """

    kind = "http"

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        allow_remote: bool = False,
        token: str | None = None,
        max_clients: int = 4,
        jpeg_quality: int = 85,
        socket_timeout_s: float = 5.0,
        copy: bool = True,
    ) -> None:
        super().__init__(copy=copy, drop=True)
        if not 1 <= int(jpeg_quality) <= 100:
            raise SinkError(f"http sink: jpeg_quality must be 1..100, got {jpeg_quality}")
        if max_clients < 1:
            raise SinkError(f"http sink: max_clients must be >= 1, got {max_clients}")
        host = host.strip("[]")
        self.loopback = is_loopback_host(host)
        if not self.loopback and not allow_remote:
            raise SinkError(
                f"http sink: binding {host} would expose the projector stream to the network; "
                "pass allow_remote (--allow-remote) to do it, a token is then required"
            )
        self.token: str | None = token if token else (None if self.loopback else secrets.token_urlsafe(16))
        self.host = host
        self.max_clients = int(max_clients)
        self.socket_timeout_s = float(socket_timeout_s)
        self._params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)]
        self._max_connections = self.max_clients + 8
        self._connections = 0
        self._streams: set[socket.socket] = set()
        self._clients_served = 0
        self._closing = False
        self._frame_cond = threading.Condition()
        self._latest: _Encoded | None = None
        self._last_raw: tuple[np.ndarray, dict[str, Any]] | None = None
        self._capture_by_seq: OrderedDict[int, float] = OrderedDict()
        self._last_sent_seq = -1
        self._skipped_no_client = 0
        self._jpeg_bytes = 0
        self.encode_time = LatencyStats()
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
        log.info("http sink: serving %s", self.url)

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

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        with self._frame_cond:
            clients = len(self._streams)
        out.update(
            clients=clients,
            clients_served=self._clients_served,
            skipped_no_client=self._skipped_no_client,
            jpeg_bytes=self._jpeg_bytes,
            encode_ms=self.encode_time.summary(),
            send_latency=self.send_latency.summary(),
            paint_latency=self.paint_latency.summary(),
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
            latest = self._latest.seq if self._latest else -1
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

    # -- encoder thread --------------------------------------------------------------------------
    def _output(self, frame_bgr: np.ndarray, meta: dict[str, Any]) -> None:
        with self._frame_cond:
            watched = bool(self._streams)
            self._last_raw = (frame_bgr, meta)
        if not watched:
            self._skipped_no_client += 1
            return
        t0 = time.monotonic()
        ok, buf = cv2.imencode(".jpg", frame_bgr, self._params)
        if not ok:
            raise SinkError("JPEG encoding failed")
        t1 = time.monotonic()
        self.encode_time.record(t1 - t0, t1)
        t_cap = meta.get("t_capture_s")
        enc = _Encoded(
            int(meta["push_index"]),
            buf.tobytes(),
            float(t_cap) if isinstance(t_cap, int | float) else None,
            t1,
        )
        self._jpeg_bytes = len(enc.jpeg)
        with self._frame_cond:
            self._latest = enc
            if enc.t_capture_s is not None:
                self._capture_by_seq[enc.seq] = enc.t_capture_s
                while len(self._capture_by_seq) > 512:
                    self._capture_by_seq.popitem(last=False)
            self._frame_cond.notify_all()
        self._record_output(meta, t1)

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

    def _stream_acquire(self, sock: socket.socket) -> bool:
        with self._frame_cond:
            if self._closing or len(self._streams) >= self.max_clients:
                return False
            first = not self._streams
            self._streams.add(sock)
            self._clients_served += 1
            raw = self._last_raw
            latest_index = self._latest.seq if self._latest is not None else -1
        # Nobody watched, so the newest frame was not encoded: encode it now for this client.
        if first and raw is not None and time.monotonic() - raw[1]["t_push_s"] < _FRESH_S:
            if latest_index < raw[1]["push_index"]:
                self._slot.put(raw)
        return True

    def _stream_release(self, sock: socket.socket) -> None:
        with self._frame_cond:
            self._streams.discard(sock)
            self._frame_cond.notify_all()

    def _initial_seq(self) -> int:
        """A new client starts with the latest frame if it is recent, else waits for the next."""
        with self._frame_cond:
            if self._latest is not None and time.monotonic() - self._latest.t_encoded_s < _FRESH_S:
                return self._latest.seq - 1
            return self._latest.seq if self._latest is not None else -1

    def _wait_frame(self, after_seq: int, timeout_s: float) -> _Encoded | None:
        with self._frame_cond:
            self._frame_cond.wait_for(
                lambda: self._closing or (self._latest is not None and self._latest.seq > after_seq),
                timeout_s,
            )
            if self._latest is not None and self._latest.seq > after_seq:
                return self._latest
            return None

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
