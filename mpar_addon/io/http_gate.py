"""The http sink's gate: every connection's request is read whole on one thread before a handler
thread is spent on it (see :class:`Gate`), so slow clients (slowloris) hold no thread and cannot
lock the page out.  Used by :mod:`mpar_addon.io.http`."""

from __future__ import annotations

import hmac
import logging
import selectors
import socket
import threading
import time
from collections import deque
from dataclasses import dataclass
from typing import Any
from urllib.parse import parse_qs, urlsplit

__all__ = ["Gate", "reply_bytes"]

log = logging.getLogger("mpar_addon.io.http")

_MAX_LINE = 65536  # the request line, as the stdlib's limit (longer: 414)
_MAX_HEAD = 128 * 1024  # request line and headers together (longer: 431)
_MAX_PENDING = 64  # connections whose request is not complete yet, per pool (see Gate)
_MAX_PENDING_PER_ADDR = 16  # ... and per client address within a pool
_LINGER_S = 1.0  # after an answer from the gate, the client's unread bytes are drained this long


def reply_bytes(code: int, reason: str, extra: str = "") -> bytes:
    # a short text body: a browser shows an answer with a body as a page (403 "token required"),
    # while one without a body is a failed navigation to it
    body = f"{code} {reason}\n".encode()
    return (
        f"HTTP/1.0 {code} {reason}\r\nContent-Type: text/plain; charset=utf-8\r\n"
        f"Content-Length: {len(body)}\r\nConnection: close\r\nCache-Control: no-store\r\n{extra}\r\n"
    ).encode() + body


def _content_length(head: bytes) -> int | None:
    """The ``Content-Length`` of a request head when it is a plain, small number, else ``None``."""
    for line in head.split(b"\n")[1:]:
        name, sep, value = line.partition(b":")
        if sep and name.strip().lower() == b"content-length":
            v = value.strip()
            return int(v) if v.isdigit() and len(v) <= 6 else None
    return None


@dataclass
class _Pending:
    """A connection whose request is not complete yet (see :class:`_Gate`)."""

    sock: socket.socket
    addr: str
    deadline_s: float
    buf: bytearray
    pool: str = "open"  # "open": no valid token seen yet (or none required); "authed": token seen
    line_done: bool = False
    linger_until_s: float | None = None  # answered: drain what the client still sends, then close


class Gate:
    """Reads every connection's request (line, headers, a small body) before a thread is spent on it.

    One thread, non-blocking sockets and a selector: a connection that sends slowly costs a few
    hundred bytes here and no handler thread, so slow clients cannot use up the handler pool.

    * The whole request must arrive within ``request_timeout_s`` of the accept, else 408.
    * The token (when one is required) is checked as soon as the request line is complete: a
      wrong or missing one gets 403 at once, before any header is waited for.
    * Pending connections sit in two pools, ``open`` (no token seen) and ``authed`` (the request
      line carried the token), each capped at :data:`_MAX_PENDING` and at
      :data:`_MAX_PENDING_PER_ADDR` per client address.  A new connection over a cap evicts the
      *oldest* pending one of its pool (of its address first): a request that arrives whole, as
      the page's do, always gets in, and unauthenticated connections never take the place of a
      token holder's.
    * A complete request goes to a handler thread (``server.dispatch``) with its bytes.
    """

    def __init__(self, server: Any, request_timeout_s: float, max_body: int) -> None:
        self._server = server
        self._max_body = int(max_body)
        self._timeout_s = float(request_timeout_s)
        self._sel = selectors.DefaultSelector()
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._sel.register(self._wake_r, selectors.EVENT_READ, None)
        self._lock = threading.Lock()
        self._new: deque[tuple[socket.socket, str, float]] = deque()
        self._pending: dict[socket.socket, _Pending] = {}  # insertion order = accept order
        self._stop = False
        self.counts = {"timed_out": 0, "evicted": 0, "refused_token": 0, "too_large": 0, "dispatched": 0}
        self._thread = threading.Thread(target=self._run, name="mpar-http-gate", daemon=True)
        self._thread.start()

    def admit(self, sock: socket.socket, addr: str) -> None:
        """Take a newly accepted connection (called on the accept thread)."""
        with self._lock:
            self._new.append((sock, addr, time.monotonic()))
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass

    def pending(self) -> dict[str, int]:
        with self._lock:
            pools = [p.pool for p in self._pending.values() if p.linger_until_s is None]
        return {"open": pools.count("open"), "authed": pools.count("authed")}

    def close(self) -> None:
        self._stop = True
        try:
            self._wake_w.send(b"x")
        except OSError:
            pass
        self._thread.join(2.0)
        with self._lock:
            left = list(self._pending.values())
            self._pending.clear()
            new = list(self._new)
            self._new.clear()
        for p in left:
            self._close(p.sock)
        for sock, _addr, _t in new:
            self._close(sock)
        self._sel.close()
        self._wake_r.close()
        self._wake_w.close()

    # -- the gate's thread -----------------------------------------------------------------------
    def _run(self) -> None:
        while not self._stop:
            now = time.monotonic()
            with self._lock:
                due = [p.linger_until_s or p.deadline_s for p in self._pending.values()]
            timeout = max(0.0, min([0.25, *(d - now for d in due)]))
            for key, _events in self._sel.select(timeout):
                if key.fileobj is self._wake_r:
                    try:
                        while self._wake_r.recv(4096):
                            pass
                    except OSError:
                        pass
                    continue
                try:
                    self._read(key.data)
                except Exception as exc:  # noqa: BLE001 - one bad connection must not stop the gate
                    log.debug("http sink: gate dropped %s: %r", key.data.addr, exc)
                    self._forget(key.data)
                    self._close(key.data.sock)
            self._take_new()
            self._expire(time.monotonic())

    def _take_new(self) -> None:
        while True:
            with self._lock:
                if not self._new:
                    return
                sock, addr, t = self._new.popleft()
            p = _Pending(sock, addr, t + self._timeout_s, bytearray())
            try:
                sock.setblocking(False)
                self._sel.register(sock, selectors.EVENT_READ, p)
            except (OSError, ValueError):
                self._close(sock)
                continue
            self._make_room("open", addr)
            with self._lock:
                self._pending[sock] = p

    def _live(self, pool: str) -> list[_Pending]:
        with self._lock:
            return [p for p in self._pending.values() if p.pool == pool and p.linger_until_s is None]

    def _make_room(self, pool: str, addr: str) -> None:
        """Evict the oldest pending connections of ``pool`` (``addr``'s first) over the caps."""
        live = self._live(pool)
        if pool == "open" and len(live) >= min(_MAX_PENDING_PER_ADDR, _MAX_PENDING):
            # before anyone is pushed out, read what the pending ones have sent already: a token
            # holder whose request line is waiting unread (a flood came first, a loaded machine)
            # moves to its own pool instead of being evicted as a stranger
            for p in live:
                if not p.line_done:
                    try:
                        self._read(p)
                    except Exception as exc:  # noqa: BLE001 - as in the gate's own loop
                        log.debug("http sink: gate dropped %s: %r", p.addr, exc)
                        self._forget(p)
                        self._close(p.sock)
            live = self._live(pool)
        mine = [p for p in live if p.addr == addr]
        victims = mine[: max(0, len(mine) - _MAX_PENDING_PER_ADDR + 1)]
        rest = [p for p in live if p not in victims]
        victims += rest[: max(0, len(rest) - _MAX_PENDING + 1)]
        for p in victims:
            self.counts["evicted"] += 1
            self._answer(p, 503, "Service Unavailable", "Retry-After: 1\r\n")

    def _expire(self, now: float) -> None:
        with self._lock:
            items = list(self._pending.values())
        for p in items:
            if p.linger_until_s is not None:
                if now >= p.linger_until_s:
                    self._forget(p)
                    self._close(p.sock)
            elif now >= p.deadline_s:
                self.counts["timed_out"] += 1
                self._answer(p, 408, "Request Timeout")

    def _read(self, p: _Pending) -> None:
        try:
            data = p.sock.recv(65536)
        except (BlockingIOError, InterruptedError):
            return
        except OSError:
            data = b""
        if not data:
            self._forget(p)
            self._close(p.sock)
            return
        if p.linger_until_s is not None:
            return  # answered already: what the client still sends is read and dropped
        p.buf += data
        if not p.line_done:
            end = p.buf.find(b"\n")
            if end < 0:
                if len(p.buf) > _MAX_LINE:
                    self.counts["too_large"] += 1
                    self._answer(p, 414, "Request-URI Too Long")
                return
            if end > _MAX_LINE:
                self.counts["too_large"] += 1
                self._answer(p, 414, "Request-URI Too Long")
                return
            p.line_done = True
            if not self._token_ok(bytes(p.buf[:end])):
                self.counts["refused_token"] += 1
                self._answer(p, 403, "Forbidden")
                return
            if self._server.sink.token is not None:
                self._make_room("authed", p.addr)
                p.pool = "authed"
        head_end = self._head_end(p.buf)
        if head_end < 0:
            if len(p.buf) > _MAX_HEAD:
                self.counts["too_large"] += 1
                self._answer(p, 431, "Request Header Fields Too Large")
            return
        length = _content_length(bytes(p.buf[:head_end]))
        if length is not None and length <= self._max_body and len(p.buf) < head_end + length:
            return  # the body is still coming (a bad or too long one is for the handler to refuse)
        self._forget(p)
        try:
            p.sock.setblocking(True)
        except OSError:
            self._close(p.sock)
            return
        self.counts["dispatched"] += 1
        self._server.dispatch(p.sock, p.addr, bytes(p.buf))

    @staticmethod
    def _head_end(buf: bytearray) -> int:
        """The index just past the blank line ending the headers, or -1 (CRLF or bare LF lines)."""
        ends = [i + n for i, n in ((buf.find(b"\r\n\r\n"), 4), (buf.find(b"\n\n"), 2)) if i >= 0]
        return min(ends, default=-1)

    def _token_ok(self, line: bytes) -> bool:
        token = self._server.sink.token
        if token is None:
            return True
        words = line.split()
        if len(words) < 2:
            return False
        try:
            query = parse_qs(urlsplit(words[1].decode("latin-1")).query, max_num_fields=8)
        except ValueError:
            return False
        given = (query.get("token") or [""])[0]
        return hmac.compare_digest(given.encode(), token.encode())

    def _answer(self, p: _Pending, code: int, reason: str, extra: str = "") -> None:
        """Send a short answer, stop reading requests from ``p``, and drain it before closing."""
        try:
            p.sock.send(reply_bytes(code, reason, extra))
            p.sock.shutdown(socket.SHUT_WR)
        except OSError:
            self._forget(p)
            self._close(p.sock)
            return
        p.linger_until_s = time.monotonic() + _LINGER_S
        p.buf = bytearray()

    def _forget(self, p: _Pending) -> None:
        with self._lock:
            self._pending.pop(p.sock, None)
        try:
            self._sel.unregister(p.sock)
        except (KeyError, ValueError, OSError):
            pass

    @staticmethod
    def _close(sock: socket.socket) -> None:
        try:
            sock.close()
        except OSError:
            pass
