"""HTTP sink at the protocol level: real sockets against the server on 127.0.0.1 (OS-chosen ports)."""

from __future__ import annotations

import base64
import hashlib
import http.client
import json
import re
import socket
import struct
import threading
import time
from collections.abc import Iterator

import cv2
import numpy as np
import pytest

import mpar_addon.io.http as http_sink_mod
from mpar_addon.errors import SinkError
from mpar_addon.io.http import BOUNDARY, HttpSink, is_loopback_host


def quadrants(w: int = 320, h: int = 240) -> np.ndarray:
    f = np.zeros((h, w, 3), np.uint8)
    f[: h // 2, : w // 2] = (0, 0, 255)  # red
    f[: h // 2, w // 2 :] = (0, 255, 0)  # green
    f[h // 2 :, : w // 2] = (255, 0, 0)  # blue
    f[h // 2 :, w // 2 :] = (255, 255, 255)
    return f


class Pusher:
    """Pushes frames at ``fps`` on a thread, as the worker loop would."""

    def __init__(
        self, sink: HttpSink, frame: np.ndarray, fps: float = 60.0, meta: dict | None = None
    ) -> None:
        self.sink, self.frame, self.period, self.meta = sink, frame, 1.0 / fps, dict(meta or {})
        self.stop = threading.Event()
        self.push_s: list[float] = []
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            t = time.perf_counter()
            self.sink.push(self.frame, {**self.meta, "t_capture_s": time.monotonic()})
            self.push_s.append(time.perf_counter() - t)
            self.stop.wait(self.period)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(2)


@pytest.fixture
def sink() -> Iterator[HttpSink]:
    s = HttpSink(port=0, socket_timeout_s=2.0)
    yield s
    s.close()


def raw_request(port: int, data: bytes, timeout: float = 3.0) -> bytes:
    """Send raw bytes, return everything the server answers until it closes."""
    with socket.create_connection(("127.0.0.1", port), timeout=timeout) as c:
        c.sendall(data)
        chunks = []
        try:
            while True:
                b = c.recv(65536)
                if not b:
                    break
                chunks.append(b)
        except TimeoutError:
            pass
    return b"".join(chunks)


def status_of(response: bytes) -> int:
    m = re.match(rb"HTTP/1\.[01] (\d{3})", response)
    assert m, response[:200]
    return int(m.group(1))


class StreamReader:
    """Reads multipart parts off /stream with a raw socket."""

    def __init__(self, port: int, path: str = "/stream", rcvbuf: int | None = None) -> None:
        self.sock = socket.socket()
        if rcvbuf:
            self.sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
        self.sock.settimeout(5.0)
        self.sock.connect(("127.0.0.1", port))
        self.sock.sendall(f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode())
        self.buf = bytearray()
        head = self._until(b"\r\n\r\n")
        self.status = int(head.split(b" ")[1])
        self.headers = head.decode("latin-1")

    def _fill(self) -> None:
        b = self.sock.recv(1 << 20)
        if not b:
            raise ConnectionError("closed")
        self.buf += b

    def _until(self, marker: bytes) -> bytes:
        while (i := self.buf.find(marker)) < 0:
            self._fill()
        out = bytes(self.buf[:i])
        del self.buf[: i + len(marker)]
        return out

    def part(self) -> tuple[dict[str, str], bytes]:
        head = self._until(b"\r\n\r\n").decode("latin-1").strip()
        lines = [x for x in head.split("\r\n") if x]
        assert lines[0] == f"--{BOUNDARY}", lines
        hdr = {k.lower(): v.strip() for k, v in (x.split(":", 1) for x in lines[1:])}
        n = int(hdr["content-length"])
        while len(self.buf) < n + 2:
            self._fill()
        body = bytes(self.buf[:n])
        del self.buf[: n + 2]
        return hdr, body

    def close(self) -> None:
        self.sock.close()


# -- page and endpoints ------------------------------------------------------------------------
def test_page_is_self_contained_with_csp(sink: HttpSink) -> None:
    conn = http.client.HTTPConnection("127.0.0.1", sink.port, timeout=5)
    conn.request("GET", "/")
    r = conn.getresponse()
    body = r.read().decode()
    assert r.status == 200 and r.getheader("Content-Type").startswith("text/html")
    csp = r.getheader("Content-Security-Policy")
    assert "default-src 'none'" in csp and "connect-src 'self'" in csp
    script = re.search(r"<script>(.*)</script>", body, re.S).group(1)
    digest = base64.b64encode(hashlib.sha256(script.encode()).digest()).decode()
    assert f"'sha256-{digest}'" in csp  # the inline script is the one the policy allows
    assert not re.search(r"(src|href)\s*=\s*[\"'](https?:)?//", body)  # no external resources
    assert "requestFullscreen" in body and "/paint" in body and "/stream" in body


def test_stream_parts_carry_jpeg_and_timestamps(sink: HttpSink) -> None:
    pusher = Pusher(sink, quadrants())
    reader = StreamReader(sink.port)
    try:
        assert reader.status == 200 and f"boundary={BOUNDARY}" in reader.headers
        seqs = []
        for _ in range(5):
            hdr, body = reader.part()
            assert hdr["content-type"] == "image/jpeg"
            seqs.append(int(hdr["x-frame-seq"]))
            t_cap = float(hdr["x-capture-timestamp"])
            assert 0 <= time.monotonic() - t_cap < 2.0
        img = cv2.imdecode(np.frombuffer(body, np.uint8), cv2.IMREAD_COLOR)
        assert img.shape == (240, 320, 3)
        for (y, x), bgr in {(60, 80): (0, 0, 255), (60, 240): (0, 255, 0), (180, 80): (255, 0, 0)}.items():
            assert np.abs(img[y, x].astype(int) - bgr).max() < 30
        assert seqs == sorted(seqs) and len(set(seqs)) == 5
    finally:
        reader.close()
        pusher.close()
    st = sink.stats()
    assert st["clients_served"] == 1 and st["latency"]["n"] >= 5 and st["encode_ms"]["n"] >= 5
    assert st["send_latency"]["median_ms"] < 1000


def test_clock_and_paint_reports(sink: HttpSink) -> None:
    pusher = Pusher(sink, quadrants())
    reader = StreamReader(sink.port)
    try:
        hdr, _ = reader.part()
    finally:
        reader.close()
        pusher.close()
    conn = http.client.HTTPConnection("127.0.0.1", sink.port, timeout=5)
    conn.request("GET", "/clock")
    r = conn.getresponse()
    t = json.loads(r.read())["t"]
    assert r.status == 200 and abs(t - time.monotonic()) < 1.0
    seq, t_cap = int(hdr["x-frame-seq"]), float(hdr["x-capture-timestamp"])
    body = json.dumps({"reports": [[seq, t_cap + 0.030], [999999, 1.0]]})
    conn = http.client.HTTPConnection("127.0.0.1", sink.port, timeout=5)
    conn.request("POST", "/paint", body=body, headers={"Content-Type": "application/json"})
    assert conn.getresponse().status == 204
    paint = sink.stats()["paint_latency"]
    assert paint["n"] == 1 and paint["median_ms"] == pytest.approx(30.0, abs=0.01)


@pytest.mark.parametrize(
    ("request_bytes", "expected"),
    [
        (b"HELLO\r\n\r\n", 400),
        (b"GET\r\n\r\n", 400),
        (b"GET / HTTP/2.0\r\n\r\n", 400),
        (b"GET / HTTP/9.9\r\n\r\n", 400),
        (b"BREW / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n", 405),
        (b"DELETE /stream HTTP/1.1\r\n\r\n", 405),
        (b"GET /" + b"a" * 70000 + b" HTTP/1.1\r\n\r\n", 414),
        (b"GET / HTTP/1.1\r\n" + b"X-A: b\r\n" * 200 + b"\r\n", 431),
        (b"GET /../../../../etc/passwd HTTP/1.1\r\n\r\n", 404),
        (b"GET /stream/../../etc/passwd HTTP/1.1\r\n\r\n", 404),
        (b"GET /%2e%2e/mpar_addon/io/http.py HTTP/1.1\r\n\r\n", 404),
        (b"GET /%00 HTTP/1.1\r\n\r\n", 404),
        (b"GET http://evil.example/ HTTP/1.1\r\n\r\n", 403),
        (b"POST /paint HTTP/1.1\r\n\r\n", 411),
        (b"POST /paint HTTP/1.1\r\nContent-Length: x\r\n\r\n", 400),
        (b"POST /paint HTTP/1.1\r\nContent-Length: -5\r\n\r\n", 400),
        (b"POST /paint HTTP/1.1\r\nContent-Length: 99999999\r\n\r\n", 413),
        (b"POST /paint HTTP/1.1\r\nContent-Length: 5\r\n\r\n{bad}", 400),
        (b'POST /paint HTTP/1.1\r\nContent-Length: 20\r\n\r\n{"reports": [[1]]}  ', 400),
        (b"POST / HTTP/1.1\r\nContent-Length: 0\r\n\r\n", 404),
        (b"GET / HTTP/1.1\r\nHost: evil.example:80\r\n\r\n", 403),
    ],
)
def test_malformed_requests_get_4xx_not_a_traceback(
    sink: HttpSink, request_bytes: bytes, expected: int, capfd: pytest.CaptureFixture[str]
) -> None:
    response = raw_request(sink.port, request_bytes)
    assert status_of(response) == expected
    assert b"root:" not in response and b"import" not in response
    err = capfd.readouterr().err
    assert "Traceback" not in err
    # and the server still serves
    assert status_of(raw_request(sink.port, b"GET / HTTP/1.0\r\n\r\n")) == 200


def test_host_header_check_allows_loopback_names(sink: HttpSink) -> None:
    for host in (f"127.0.0.1:{sink.port}", f"localhost:{sink.port}", "localhost", f"[::1]:{sink.port}"):
        assert status_of(raw_request(sink.port, f"GET / HTTP/1.1\r\nHost: {host}\r\n\r\n".encode())) == 200
    rebinding = f"GET /stream HTTP/1.1\r\nHost: attacker.example:{sink.port}\r\n\r\n".encode()
    assert status_of(raw_request(sink.port, rebinding)) == 403


def test_silent_client_is_dropped_and_does_not_block(sink: HttpSink) -> None:
    with socket.create_connection(("127.0.0.1", sink.port), timeout=5) as idle:
        idle.sendall(b"GET / HTT")  # never finishes its request
        assert status_of(raw_request(sink.port, b"GET / HTTP/1.0\r\n\r\n")) == 200
        idle.settimeout(5)
        t0 = time.monotonic()
        data = b""
        try:
            while chunk := idle.recv(100):
                data += chunk
        except ConnectionResetError:
            pass
        # the server answered 408 and hung up when its request deadline (3 s from accept) passed
        assert status_of(data) == 408
        assert time.monotonic() - t0 < 4.5
    assert sink.stats()["gate"]["timed_out"] == 1


# -- security ----------------------------------------------------------------------------------
def test_non_loopback_bind_needs_explicit_flag() -> None:
    with pytest.raises(SinkError, match="allow_remote"):
        HttpSink(host="0.0.0.0", port=0)
    assert is_loopback_host("127.0.0.1") and is_loopback_host("localhost") and is_loopback_host("::1")
    assert not is_loopback_host("0.0.0.0") and not is_loopback_host("192.0.2.1")


def test_remote_mode_requires_random_token(monkeypatch: pytest.MonkeyPatch) -> None:
    # Tests bind loopback only: make the sink treat 127.0.0.1 as a remote address.
    monkeypatch.setattr(http_sink_mod, "is_loopback_host", lambda host: False)
    s = HttpSink(host="127.0.0.1", port=0, allow_remote=True)
    try:
        assert s.token and len(s.token) >= 16 and f"?token={s.token}" in s.url
        other = HttpSink(host="127.0.0.1", port=0, allow_remote=True)
        assert other.token != s.token
        other.close()
        for path, code in [
            ("/", 403),
            ("/?token=wrong", 403),
            ("/stream", 403),
            ("/clock", 403),
            (f"/?token={s.token}", 200),
            (f"/clock?token={s.token}", 200),
            (f"/nothing?token={s.token}", 404),
        ]:
            got = status_of(raw_request(s.port, f"GET {path} HTTP/1.1\r\nHost: 10.1.2.3:80\r\n\r\n".encode()))
            assert got == code, path
        assert status_of(raw_request(s.port, b"POST /paint HTTP/1.1\r\nContent-Length: 2\r\n\r\n{}")) == 403
    finally:
        s.close()


def test_token_can_be_required_on_loopback_too() -> None:
    s = HttpSink(port=0, token="secret-token-0123456789")
    try:
        assert status_of(raw_request(s.port, b"GET / HTTP/1.0\r\n\r\n")) == 403
        assert status_of(raw_request(s.port, b"GET /?token=secret-token-0123456789 HTTP/1.0\r\n\r\n")) == 200
        assert s.stream_url.endswith("/stream?token=secret-token-0123456789")
    finally:
        s.close()


# -- clients -----------------------------------------------------------------------------------
def test_client_limit() -> None:
    s = HttpSink(port=0, max_clients=2)
    pusher = Pusher(s, quadrants())
    readers = []
    try:
        readers = [StreamReader(s.port) for _ in range(2)]
        assert [r.status for r in readers] == [200, 200]
        third = raw_request(s.port, f"GET /stream HTTP/1.1\r\nHost: 127.0.0.1:{s.port}\r\n\r\n".encode())
        assert status_of(third) == 503 and b"Retry-After" in third
        readers[0].close()
        deadline = time.monotonic() + 5
        again = None
        while time.monotonic() < deadline:
            again = StreamReader(s.port)
            if again.status == 200:
                break
            again.close()
            time.sleep(0.1)
        assert again is not None and again.status == 200
        again.part()
        readers.append(again)
    finally:
        for r in readers:
            r.close()
        pusher.close()
        s.close()


def test_slow_client_never_blocks_push_or_other_clients() -> None:
    s = HttpSink(port=0, socket_timeout_s=1.0)
    rng = np.random.default_rng(0)
    big = rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8)  # ~1.4 MB per JPEG
    slow = StreamReader(s.port, rcvbuf=4096)  # connects, then never reads
    pusher = Pusher(s, big, fps=100.0)
    fast = StreamReader(s.port)
    try:
        got = 0
        t0 = time.monotonic()
        while time.monotonic() - t0 < 2.0:
            fast.part()
            got += 1
        assert got >= 5  # the healthy client keeps getting frames
        pushes = np.array(pusher.push_s)
        # push is a hand-over: fast, and never waits for the stalled client (its socket times out
        # after 1 s; a push that waited on it would take that long).  The machine is shared, so
        # single pushes can still be late by a scheduler slice.
        assert np.median(pushes) < 0.005 and pushes.max() < 0.5
        deadline = time.monotonic() + 5
        while s.stats()["clients"] > 1 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s.stats()["clients"] == 1  # the stalled client was dropped after its timeout
    finally:
        pusher.close()
        slow.close()
        fast.close()
        s.close()


def test_client_skips_frames_instead_of_queueing(sink: HttpSink) -> None:
    pusher = Pusher(sink, np.random.default_rng(1).integers(0, 255, (720, 1280, 3), dtype=np.uint8), fps=100)
    reader = StreamReader(sink.port)
    try:
        hdr, _ = reader.part()
        first = int(hdr["x-frame-seq"])
        # the client falls behind by ~100 pushed frames (waited for by count, not by the clock: on
        # a loaded machine the pusher's thread gets fewer turns than its 100 frames/s)
        deadline = time.monotonic() + 15.0
        time.sleep(1.0)
        while len(pusher.push_s) < first + 100 and time.monotonic() < deadline:
            time.sleep(0.05)
        # Whatever the kernel's socket buffers hold is read first (a few frames); then the
        # client is back at the newest frame.  A queue would need ~100 parts to get there.
        seqs = []
        while len(seqs) < 12 and (not seqs or seqs[-1] - first <= 50):
            seqs.append(int(reader.part()[0]["x-frame-seq"]))
        assert seqs[-1] - first > 50, seqs
        assert len(seqs) == len(set(seqs))
        assert max(np.diff([first, *seqs])) > 20  # skipped frames on the way
    finally:
        reader.close()
        pusher.close()


def test_output_client_gone_and_back(sink: HttpSink, capfd: pytest.CaptureFixture[str]) -> None:
    pusher = Pusher(sink, quadrants())
    try:
        r1 = StreamReader(sink.port)
        s1 = [int(r1.part()[0]["x-frame-seq"]) for _ in range(3)]
        r1.sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, b"\x01\x00\x00\x00\x00\x00\x00\x00")
        r1.close()  # abrupt reset
        deadline = time.monotonic() + 3
        while sink.stats()["clients"] and time.monotonic() < deadline:
            time.sleep(0.02)
        assert sink.stats()["clients"] == 0
        assert sink.stats()["errors"] == 0
        time.sleep(0.1)
        skipped = sink.stats()["skipped_no_client"]
        assert skipped > 0  # nobody watching: no JPEG work
        r2 = StreamReader(sink.port)
        s2 = [int(r2.part()[0]["x-frame-seq"]) for _ in range(3)]
        r2.close()
        assert min(s2) > max(s1)
    finally:
        pusher.close()
    assert "Traceback" not in capfd.readouterr().err


def test_client_that_hangs_up_while_no_frames_come_frees_its_slot() -> None:
    s = HttpSink(port=0, max_clients=1)
    try:
        r = StreamReader(s.port)
        deadline = time.monotonic() + 3
        while s.stats()["clients"] == 0 and time.monotonic() < deadline:
            time.sleep(0.02)
        r.close()  # the worker pushes nothing meanwhile, so no write would notice
        deadline = time.monotonic() + 3
        while s.stats()["clients"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert s.stats()["clients"] == 0
        assert StreamReader(s.port).status == 200  # the slot is free again
    finally:
        s.close()


def test_new_client_gets_the_last_frame_at_once() -> None:
    s = HttpSink(port=0)
    try:
        s.push(quadrants(), {"t_capture_s": time.monotonic()})  # nobody watches: not encoded
        time.sleep(0.1)
        reader = StreamReader(s.port)
        t0 = time.monotonic()
        hdr, body = reader.part()
        assert time.monotonic() - t0 < 1.0 and int(hdr["x-frame-seq"]) == 1
        reader.close()
    finally:
        s.close()


def test_close_ends_streams_and_port_can_be_reused() -> None:
    s = HttpSink(port=0)
    port = s.port
    s.push(quadrants(), {"t_capture_s": time.monotonic()})
    reader = StreamReader(port)
    reader.part()
    s.push(quadrants(), {"t_capture_s": 12345.5})
    s.close()  # flushes the pending frame to the client, then ends the stream
    rest = b""
    reader.sock.settimeout(3)
    try:
        while True:
            b = reader.sock.recv(1 << 20)
            if not b:
                break
            rest += b
    except OSError:
        pass
    reader.close()
    assert b"X-Capture-Timestamp: 12345.500000" in bytes(reader.buf) + rest
    assert f"--{BOUNDARY}--".encode() in bytes(reader.buf) + rest
    assert not s.push(quadrants())
    s2 = HttpSink(port=port)  # restart on the same port
    try:
        assert status_of(raw_request(port, b"GET / HTTP/1.0\r\n\r\n")) == 200
    finally:
        s2.close()


def test_stream_order_does_not_trust_the_callers_seq(sink: HttpSink) -> None:
    reader = StreamReader(sink.port)
    try:
        got = []
        for _ in range(3):
            sink.push(quadrants(), {"seq": 1, "t_capture_s": time.monotonic()})  # a caller restarting at 1
            got.append(int(reader.part()[0]["x-frame-seq"]))
        assert got == sorted(got) and len(set(got)) == 3
    finally:
        reader.close()


def test_port_in_use_is_a_sink_error(sink: HttpSink) -> None:
    with pytest.raises(SinkError, match=f"cannot listen on 127.0.0.1:{sink.port}"):
        HttpSink(port=sink.port)


def test_bad_options() -> None:
    with pytest.raises(SinkError, match="jpeg_quality"):
        HttpSink(port=0, jpeg_quality=0)
    with pytest.raises(SinkError, match="max_clients"):
        HttpSink(port=0, max_clients=0)
    with pytest.raises(SinkError, match="mode must be one of"):
        HttpSink(port=0, mode="webrtc")
    with pytest.raises(SinkError, match="max_fps"):
        HttpSink(port=0, max_fps=-1)
    with pytest.raises(SinkError, match="max_fps"):
        HttpSink(port=0, max_fps=float("nan"))
    # the same ranges as a site file's [http] table (mpar_addon.io.options declares them once)
    with pytest.raises(SinkError, match=r"http sink: max_clients must be 1\.\.64, got 65"):
        HttpSink(port=0, max_clients=65)
    with pytest.raises(SinkError, match="token must be at least 16 characters"):
        HttpSink(port=0, token="short")
    with pytest.raises(SinkError, match="port must be 0..65535"):
        HttpSink(port=70000)


# -- the vector stream -------------------------------------------------------------------------
def simple_display(w: int = 320, h: int = 240, colour=(0, 200, 0), raster: bool = True):
    """A small display list with each kind of op, a dark polygon and two markers."""
    from mpar_addon.overlay import DrawOp
    from mpar_addon.projector_markers import Tile
    from mpar_addon.session import DisplayList

    ops = [
        DrawOp(
            "polygon",
            colour,
            (0, 0, w, h),
            [np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], float)],
        ),
        DrawOp(
            "polyline",
            (0, 0, 255),
            (10, 10, 200, 60),
            [np.array([[20.25, 30.5], [180.0, 40.0]]), np.array([[20, 50], [60, 50]])],
            thickness_px=5,
        ),
        DrawOp(
            "text",
            (255, 255, 255),
            (10, 100, 150, 140),
            text="DN 25",
            org_px=(20, 130),
            font_scale=1.0,
            height_px=22.0,
            thickness_px=2,
        ),
    ]
    if raster:
        patch = np.zeros((20, 30, 3), np.uint8)
        patch[:] = (255, 0, 0)
        alpha = np.full((20, 30), 255, np.uint8)
        alpha[:, :10] = 0
        ops.append(DrawOp("raster", (255, 255, 255), (200, 150, 230, 170), patch=patch, alpha=alpha))
    dark = [np.array([[100.0, 100.0], [140.0, 100.0], [120.0, 140.0]])]
    tiles = [Tile(540, 4, 4, 2), Tile(541, w - 20, h - 20, 2)]
    return DisplayList((w, h), ops, dark, tiles, 2)


class VectorReader(StreamReader):
    """Reads the length-prefixed messages off /vector."""

    def __init__(self, port: int) -> None:
        super().__init__(port, "/vector")

    def message(self) -> tuple[str, object]:
        while len(self.buf) < 4:
            self._fill()
        (n,) = struct.unpack("<I", self.buf[:4])
        while len(self.buf) < 4 + n:
            self._fill()
        body = bytes(self.buf[4 : 4 + n])
        del self.buf[: 4 + n]
        magic = body[:4].decode()
        if magic == "MPP1":
            (pid,) = struct.unpack("<I", body[4:8])
            return magic, (pid, body[8:])
        assert magic == "MPF1", magic
        jl, nc, nf = struct.unpack("<III", body[4:16])
        hdr = json.loads(body[16 : 16 + jl])
        off = (16 + jl + 3) & ~3
        counts = np.frombuffer(body, "<i4", nc, off)
        xy = np.frombuffer(body, "<f4", nf, off + 4 * nc).reshape(-1, 2)
        jpeg = body[off + 4 * nc + 4 * nf :]
        assert len(jpeg) == hdr["jpeg"]
        return magic, (hdr, counts, xy, jpeg)


def test_vector_stream_carries_the_display_list(sink: HttpSink) -> None:
    from mpar_addon.tags import tag_cells

    r = VectorReader(sink.port)
    assert r.status == 200 and "application/x-mpar-display" in r.headers
    disp = simple_display()
    frame = np.zeros((240, 320, 3), np.uint8)
    sink.push(frame, {"t_capture_s": 12.5, "display": disp})
    kind, (pid, png) = r.message()  # the raster patch comes first, as a PNG with its alpha
    assert kind == "MPP1"
    rgba = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_UNCHANGED)
    assert rgba.shape == (20, 30, 4) and (rgba[0, 0, 3], rgba[0, 15, 3]) == (0, 255)
    assert tuple(rgba[0, 15, :3]) == (255, 0, 0)  # BGR as cv2 reads it back
    kind, (hdr, counts, xy, jpeg) = r.message()
    assert kind == "MPF1" and jpeg == b""
    assert hdr["cap"] == 12.5 and (hdr["w"], hdr["h"], hdr["q"]) == (320, 240, 2)
    assert [op[0] for op in hdr["ops"]] == ["G", "L", "T", "R"]
    assert hdr["ops"][0][1] == "#00c800" and hdr["ops"][1][1] == "#ff0000"
    assert hdr["ops"][1][2] == 6.0 and hdr["ops"][1][4] == 2  # width: OpenCV's AA lines are ~1 px wider
    assert hdr["ops"][2][2:5] == ["DN 25", 20.5, 130.5] and hdr["ops"][2][6] > 0  # Hershey width
    assert hdr["ops"][3] == ["R", pid, 200, 150]
    assert hdr["nd"] == 1 and list(counts) == [4, 2, 2, 3]
    # canvas coordinates: OpenCV's + 0.5 (a canvas pixel's centre is at +0.5)
    assert np.allclose(xy[4], [20.75, 31.0]) and np.allclose(xy[-1], [120.5, 140.5])
    t540 = hdr["tiles"][0]
    assert t540[:4] == [540, 4, 4, 2]
    cells = (tag_cells(540) > 127).astype(int).reshape(-1)
    assert f"{int(''.join(map(str, cells)), 2):016x}" == t540[4]
    # the same patch again: not re-sent; a frame without it, then with it: sent again
    sink.push(frame, {"t_capture_s": 13.0, "display": disp})
    assert r.message()[0] == "MPF1"
    sink.push(frame, {"t_capture_s": 13.5, "display": simple_display(raster=False)})
    assert r.message()[0] == "MPF1"
    sink.push(frame, {"t_capture_s": 14.0, "display": disp})
    assert r.message()[0] == "MPP1" and r.message()[0] == "MPF1"
    r.close()
    st = sink.stats()
    assert st["vector_encode_ms"]["n"] == 4 and st["encode_ms"]["n"] == 0  # no JPEG was made


def test_vector_stream_sends_frames_without_a_display_list_whole(sink: HttpSink) -> None:
    r = VectorReader(sink.port)
    frame = quadrants()
    sink.push(frame, {"t_capture_s": 1.0})
    kind, (hdr, counts, xy, jpeg) = r.message()
    assert hdr["ops"] == [] and hdr["tiles"] == [] and hdr["jpeg"] > 0 and (hdr["w"], hdr["h"]) == (320, 240)
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == frame.shape and np.abs(img.astype(int) - frame).mean() < 4
    r.close()


def test_both_streams_at_once_and_page_modes() -> None:
    sink = HttpSink(port=0, mode="mjpeg")
    try:
        for query, mode in (("", "mjpeg"), ("?mode=vector", "vector"), ("?mode=mjpeg", "mjpeg")):
            conn = http.client.HTTPConnection("127.0.0.1", sink.port, timeout=5)
            conn.request("GET", "/" + query)
            body = conn.getresponse().read().decode()
            assert f'data-mode="{mode}"' in body, query
            conn.close()
        assert status_of(raw_request(sink.port, b"GET /?mode=webrtc HTTP/1.0\r\n\r\n")) == 400
        v, m = VectorReader(sink.port), StreamReader(sink.port)
        time.sleep(0.1)
        assert (sink.stats()["vector_clients"], sink.stats()["mjpeg_clients"]) == (1, 1)
        sink.push(quadrants(), {"t_capture_s": 2.0, "display": simple_display()})
        assert v.message()[0] == "MPP1"
        hdr, body = m.part()
        assert body[:2] == b"\xff\xd8" and float(hdr["x-capture-timestamp"]) == 2.0
        v.close()
        m.close()
    finally:
        sink.close()


def test_display_only_push_skips_the_frame_copy_when_nobody_wants_jpeg(sink: HttpSink) -> None:
    r = VectorReader(sink.port)
    time.sleep(0.1)
    frame = quadrants()
    sink.push(frame, {"display": simple_display()})
    r.message()
    r.message()
    assert sink._last_raw is not None and sink._last_raw[0] is None  # no 6 MB copy per 1080p frame
    r.close()


def test_mjpeg_encoder_is_capped_at_max_fps() -> None:
    sink = HttpSink(port=0, max_fps=20.0)
    try:
        reader = StreamReader(sink.port)
        time.sleep(0.1)
        frame = quadrants()
        t_end = time.monotonic() + 1.0
        n = 0
        while time.monotonic() < t_end:  # ~200 frames/s offered
            n += 1
            sink.push(frame, {"t_capture_s": time.monotonic(), "seq": n})
            time.sleep(0.005)
        last = n
        sink.push(frame, {"t_capture_s": time.monotonic(), "seq": last + 1})
        seqs, t_enc = [], []
        deadline = time.monotonic() + 3.0
        while time.monotonic() < deadline:
            hdr, _ = reader.part()
            seqs.append(int(hdr["x-frame-seq"]))
            t_enc.append(float(hdr["x-encode-timestamp"]))
            if seqs[-1] == last + 1:
                break
        reader.close()
        enc = sink.stats()["encode_ms"]
        assert seqs[-1] == last + 1  # the newest frame is encoded in the end, nothing queued
        # 1 s at 20 frames/s at most (and the last one), not one per push; a loaded machine
        # may encode fewer, never more
        assert 3 <= enc["n"] <= 24 and n > 3 * enc["n"], (enc, n)
        gaps = np.diff(t_enc)
        assert gaps.min() > 0.045, gaps  # encodes start >= 1/max_fps apart (ends jitter a little)
        assert sink.stats()["skipped_rate_cap"] + sink.stats()["dropped"] >= n - enc["n"] - 1
    finally:
        sink.close()


# -- the page's files --------------------------------------------------------------------------
def test_the_page_is_read_from_the_files_beside_the_module() -> None:
    from pathlib import Path

    here = Path(http_sink_mod.__file__).parent
    script = (here / "http_page.js").read_text(encoding="utf-8")
    for mode in http_sink_mod.MODES:
        page = http_sink_mod.page_html(mode)
        assert f'data-mode="{mode}"' in page and f"<script>{script}</script>" in page
        assert "__MPAR_" not in page  # every placeholder filled


def test_the_extension_stage_ships_the_page(tmp_path) -> None:
    import sys
    from pathlib import Path

    scripts = Path(__file__).resolve().parents[2] / "scripts"
    sys.path.insert(0, str(scripts))
    try:
        import build_extension
    finally:
        sys.path.remove(str(scripts))
    stage = build_extension.stage("cp311", ["linux-x64"], [], tmp_path)
    for name in ("http_page.js", "http_page.html"):
        shipped = stage / "mpar_addon" / "io" / name
        assert shipped.read_bytes() == (Path(http_sink_mod.__file__).parent / name).read_bytes()
