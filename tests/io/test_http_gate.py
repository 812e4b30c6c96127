"""The http sink under hostile clients: slow requests (slowloris), missing tokens, stolen stream
slots, malformed and cross-origin paint reports.  Real sockets on 127.0.0.1 only, bounded in time."""

from __future__ import annotations

import http.client
import json
import socket
import threading
import time

import pytest

import mpar_addon.io.http as http_sink_mod
from mpar_addon.io.http import HttpSink
from tests.io.test_http import Pusher, StreamReader, quadrants, raw_request, status_of


class Slowloris:
    """``n`` connections that each send a request line and then one header line every ``period_s``,
    reconnecting whenever the server drops them, until stopped."""

    def __init__(self, port: int, n: int, period_s: float = 0.5, line: bytes = b"GET / HTTP/1.1\r\n") -> None:
        self.port, self.period_s, self.line = port, period_s, line
        self.stop = threading.Event()
        self.connects = 0
        self.dropped = 0
        self._lock = threading.Lock()
        self.threads = [threading.Thread(target=self._run, daemon=True) for _ in range(n)]
        for t in self.threads:
            t.start()

    def _run(self) -> None:
        while not self.stop.is_set():
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=2) as c:
                    with self._lock:
                        self.connects += 1
                    c.sendall(self.line)
                    while not self.stop.wait(self.period_s):
                        c.sendall(b"X-Slow: 1\r\n")
            except OSError:
                with self._lock:
                    self.dropped += 1
                self.stop.wait(0.05)

    def close(self) -> None:
        self.stop.set()
        for t in self.threads:
            t.join(3)


def timed_get(port: int, path: str) -> tuple[int, float]:
    t0 = time.monotonic()
    got = raw_request(port, f"GET {path} HTTP/1.1\r\nHost: 127.0.0.1:{port}\r\n\r\n".encode(), timeout=5)
    return status_of(got), time.monotonic() - t0


def test_slowloris_50_connections_page_keeps_streaming_and_new_clients_get_in() -> None:
    s = HttpSink(port=0, max_clients=4)
    pusher = Pusher(s, quadrants(), fps=30.0)
    page = StreamReader(s.port, "/stream?sid=page-1")
    assert page.status == 200
    gaps: list[float] = []
    page_stop = threading.Event()

    def read_page() -> None:
        last = time.monotonic()
        while not page_stop.is_set():
            page.part()
            now = time.monotonic()
            gaps.append(now - last)
            last = now

    reader = threading.Thread(target=read_page, daemon=True)
    reader.start()
    attack = Slowloris(s.port, 50, period_s=0.5)
    waits: list[float] = []
    try:
        t_end = time.monotonic() + 7.0  # beyond two request deadlines (3 s)
        while time.monotonic() < t_end:
            code, dt = timed_get(s.port, "/clock")
            assert code == 200
            waits.append(dt)
            fresh = StreamReader(s.port, "/stream")  # a new stream client, too
            t0 = time.monotonic()
            assert fresh.status == 200
            fresh.part()
            waits.append(time.monotonic() - t0)
            fresh.close()
            time.sleep(0.3)
        gate = s.stats()["gate"]
    finally:
        attack.close()
        page_stop.set()
        reader.join(3)
        page.close()
        pusher.close()
        s.close()
    print(
        f"slowloris 50: new client in max {max(waits) * 1000:.0f} ms; page max gap {max(gaps) * 1000:.0f} ms; gate {gate}"
    )
    assert attack.connects >= 50
    assert max(waits) < 2.0
    assert len(gaps) > 100 and max(gaps) < 1.0  # the page kept streaming
    assert gate["evicted"] + gate["timed_out"] > 0


def test_the_token_is_checked_on_the_request_line_and_strangers_do_not_count(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    monkeypatch.setattr(http_sink_mod, "is_loopback_host", lambda host: False)
    s = HttpSink(host="127.0.0.1", port=0, allow_remote=True)
    idle: list[socket.socket] = []
    try:
        # a request line without the token is refused at once, its headers never waited for
        with socket.create_connection(("127.0.0.1", s.port), timeout=5) as c:
            t0 = time.monotonic()
            c.sendall(b"GET /stream HTTP/1.1\r\n")
            assert status_of(c.recv(200)) == 403 and time.monotonic() - t0 < 0.5
        # token holders still sending their headers...
        holders = [socket.create_connection(("127.0.0.1", s.port), timeout=5) for _ in range(5)]
        for h in holders:
            h.sendall(f"GET /clock?token={s.token} HTTP/1.1\r\n".encode())
        # ... are not evicted by 80 connections that never send a request line
        idle = [socket.create_connection(("127.0.0.1", s.port), timeout=5) for _ in range(80)]
        # the gate reads them as it gets to them (a loaded machine): wait for it, well inside the
        # holders' 3 s request deadline
        deadline = time.monotonic() + 2.5
        while True:
            pending = s.stats()["pending"]
            if (pending["authed"] == 5 and pending["open"] <= 16) or time.monotonic() > deadline:
                break
            time.sleep(0.05)
        assert pending["authed"] == 5 and pending["open"] <= 16, pending
        for h in holders:
            h.sendall(b"Host: 10.1.2.3\r\n\r\n")
            body = b""
            while chunk := h.recv(4096):
                body += chunk
            assert status_of(body) == 200
            h.close()
        code = status_of(
            raw_request(s.port, f"GET /?token={s.token} HTTP/1.1\r\nHost: 10.1.2.3\r\n\r\n".encode())
        )
        assert code == 200
        assert s.stats()["gate"]["evicted"] >= 80 - 16
    finally:
        for c in idle:
            c.close()
        s.close()


def test_page_reconnect_takes_over_its_slot_and_its_slot_is_kept_for_it() -> None:
    s = HttpSink(port=0, max_clients=1)
    pusher = Pusher(s, quadrants(), fps=30.0)
    try:
        a = StreamReader(s.port, "/stream?sid=page-a")
        assert a.status == 200
        a.part()
        other = StreamReader(s.port, "/stream")
        assert other.status == 503
        other.close()
        again = StreamReader(s.port, "/stream?sid=page-a")  # the page reconnects: its old stream ends
        assert again.status == 200
        again.part()
        with pytest.raises((ConnectionError, OSError)):
            for _ in range(100):
                a.part()
        again.close()
        time.sleep(0.7)  # the server notices the page is gone; the slot stays the page's
        stranger = StreamReader(s.port, "/stream")
        assert stranger.status == 503
        stranger.close()
        back = StreamReader(s.port, "/stream?sid=page-a")
        assert back.status == 200
        back.part()
        back.close()
        assert status_of(raw_request(s.port, b"GET /stream?sid=../x HTTP/1.0\r\n\r\n")) == 400
    finally:
        pusher.close()
        s.close()


def _post(port: int, body: bytes, headers: dict[str, str]) -> int:
    conn = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
    conn.request("POST", "/paint", body=body, headers=headers)
    code = conn.getresponse().status
    conn.close()
    return code


@pytest.mark.parametrize(
    "body",
    [
        b"[" * 60000,
        b"1e400",
        b'{"reports": [[1, 1e400]]}',
        b'{"reports": [[1e400, 1.0]]}',
        b'{"reports": [[1, NaN]]}',
        b'{"reports": [[true, 1.0]]}',
        b'{"reports": [[1, 2, 3]]}',
        b'{"reports": {"1": 2}}',
        b'{"reports": [[' + b"9" * 5000 + b", 1.0]]}",
        b'{"reports": [[-1, 1.0]]}',
        b"\xff\xfe",
    ],
)
def test_malformed_paint_bodies_get_400_not_a_closed_connection(
    body: bytes, capfd: pytest.CaptureFixture[str]
) -> None:
    s = HttpSink(port=0)
    try:
        assert _post(s.port, body, {"Content-Type": "application/json"}) == 400
        assert _post(s.port, b'{"reports": []}', {"Content-Type": "application/json"}) == 204
    finally:
        s.close()
    assert "Traceback" not in capfd.readouterr().err


def test_paint_posts_only_from_the_sinks_own_page() -> None:
    s = HttpSink(port=0)
    ok = json.dumps({"reports": [[1, 2.0]]}).encode()
    own = f"http://127.0.0.1:{s.port}"
    try:
        assert _post(s.port, ok, {"Origin": "http://evil.example", "Content-Type": "text/plain"}) == 403
        assert _post(s.port, ok, {"Origin": "http://evil.example", "Content-Type": "application/json"}) == 403
        assert _post(s.port, ok, {"Origin": "null", "Content-Type": "application/json"}) == 403
        assert _post(s.port, ok, {"Origin": own, "Sec-Fetch-Site": "cross-site"}) == 403
        assert _post(s.port, ok, {"Content-Type": "text/plain"}) == 415
        assert _post(s.port, ok, {"Origin": own, "Content-Type": "application/json"}) == 204
        assert _post(s.port, ok, {"Content-Type": "application/json"}) == 204  # curl, no browser
    finally:
        s.close()


def test_per_address_cap_evicts_the_oldest_pending_connection() -> None:
    s = HttpSink(port=0)
    conns = [socket.create_connection(("127.0.0.1", s.port), timeout=5) for _ in range(30)]
    try:
        time.sleep(0.3)
        assert s.stats()["pending"]["open"] == 16
        first = b""
        while chunk := conns[0].recv(200):
            first += chunk
        assert status_of(first) == 503  # the oldest made room for the newer ones
        assert status_of(raw_request(s.port, b"GET / HTTP/1.0\r\n\r\n")) == 200
    finally:
        for c in conns:
            c.close()
        s.close()
