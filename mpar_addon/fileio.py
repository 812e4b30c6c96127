"""Atomic file output: write to a temporary file beside the target, fsync, then rename.

A crash mid-write leaves the previous file intact and never a half-written one.
"""

from __future__ import annotations

import json
import math
import os
import re
import stat
import tempfile
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np

from .errors import ConfigError, MparError


def atomic_write(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Call ``write(tmp_path)`` to produce the file, then rename it onto ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp" + path.suffix, dir=path.parent)
    os.close(fd)
    tmp_path = Path(tmp)
    try:
        write(tmp_path)
        # mkstemp makes the file private (0600); give it the mode a plain open() would
        # (or the mode of the file it replaces).
        try:
            mode = path.stat().st_mode & 0o777
        except FileNotFoundError:
            umask = os.umask(0)
            os.umask(umask)
            mode = 0o666 & ~umask
        os.chmod(tmp_path, mode)
        with open(tmp_path, "rb+") as f:
            os.fsync(f.fileno())
        os.replace(tmp_path, path)
    except BaseException:
        tmp_path.unlink(missing_ok=True)
        raise
    return path


def atomic_write_bytes(path: str | Path, data: bytes) -> Path:
    return atomic_write(path, lambda p: p.write_bytes(data))


def atomic_write_text(path: str | Path, text: str) -> Path:
    return atomic_write(path, lambda p: p.write_text(text, encoding="utf-8"))


def atomic_write_json(path: str | Path, data) -> Path:
    return atomic_write_text(path, json.dumps(data, indent=2, sort_keys=False) + "\n")


def atomic_write_image(path: str | Path, image: np.ndarray, params: list[int] | None = None) -> Path:
    """Encode ``image`` by the extension of ``path`` (``.png``, ``.jpg``) and write it atomically."""
    path = Path(path)
    ok, buf = cv2.imencode(path.suffix or ".png", image, params or [])
    if not ok:
        raise MparError(f"cannot encode image for {path}")
    return atomic_write_bytes(path, buf.tobytes())


MAX_DOCUMENT_BYTES = 32 * 1024 * 1024  # a scene, overlay, layout or site file; far above any real one
MAX_DEPTH = 64  # nesting of arrays and objects in such a file (real ones need < 10)


def read_limited(path: str | Path, what: str = "file", max_bytes: int = MAX_DOCUMENT_BYTES) -> bytes:
    """The bytes of a regular file of at most ``max_bytes``; anything else is one ``ConfigError``.

    Devices (``/dev/urandom``, ``/dev/zero``), FIFOs and sockets are refused before a byte is
    read (opened non-blocking, so a FIFO with no writer does not hang), and a file that grows
    past the limit while it is read is refused too.
    """
    path = Path(path)
    try:
        fd = os.open(path, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except FileNotFoundError:
        raise ConfigError(f"{what} not found: {path}") from None
    except IsADirectoryError:
        raise ConfigError(f"{what} path is a folder, not a file: {path}") from None
    except OSError as e:
        raise ConfigError(f"cannot read {what} {path}: {e.strerror or e}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            raise ConfigError(f"{what} path is a folder, not a file: {path}")
        if not stat.S_ISREG(st.st_mode):
            raise ConfigError(f"{what} {path} is not a regular file (a device, FIFO or socket)")
        if st.st_size > max_bytes:
            raise ConfigError(f"{what} {path} is too large ({st.st_size} bytes; at most {max_bytes})")
        os.set_blocking(fd, True)
        chunks, total = [], 0
        while True:
            chunk = os.read(fd, min(1 << 20, max_bytes + 1 - total))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
            if total > max_bytes:
                raise ConfigError(f"{what} {path} is too large (more than {max_bytes} bytes)")
        return b"".join(chunks)
    except OSError as e:
        raise ConfigError(f"cannot read {what} {path}: {e.strerror or e}") from None
    finally:
        os.close(fd)


def _nesting_depth(text: str, limit: int) -> int:
    """How deep ``[``/``{`` nest in JSON ``text`` (outside strings), stopping past ``limit``."""
    depth = deepest = 0
    # Strings can hold brackets: drop them first (a JSON string has no unescaped quote inside).
    for m in _JSON_TOKEN.finditer(text):
        c = m.group()
        if c in "[{":
            depth += 1
            if depth > deepest:
                deepest = depth
                if deepest > limit:
                    return deepest
        elif c in "]}":
            depth -= 1
    return deepest


_JSON_TOKEN = re.compile(r'"(?:[^"\\]|\\.)*"|[\[\]{}]')


def parse_json_text(text: str, where: str, max_depth: int = MAX_DEPTH):
    """Parse JSON ``text`` strictly: no NaN/Infinity, no number that does not fit a float, at
    most ``max_depth`` levels; any problem is one ``ConfigError`` starting with ``where``."""
    depth = _nesting_depth(text, max_depth)
    if depth > max_depth:
        raise ConfigError(f"{where}: nested deeper than {max_depth} levels")

    def constant(name: str):
        raise ValueError(f"{name} is not allowed (numbers must be finite)")

    def floating(s: str) -> float:
        v = float(s)
        if not math.isfinite(v):
            raise ValueError(f"number {s[:40]}{'...' if len(s) > 40 else ''} is out of range")
        return v

    try:
        return json.loads(text, parse_constant=constant, parse_float=floating)
    except json.JSONDecodeError as e:
        raise ConfigError(f"{where} is not valid JSON (line {e.lineno}: {e.msg})") from None
    except RecursionError:
        raise ConfigError(f"{where}: nested deeper than {max_depth} levels") from None
    except ValueError as e:  # a constant, an infinite float, an integer of more than 4300 digits
        msg = str(e).split(";")[0]
        if "digits" in msg:
            msg = "an integer has too many digits"
        raise ConfigError(f"{where}: {msg}") from None


def read_json(path: str | Path, what: str = "file"):
    """Parse a JSON file strictly (:func:`read_limited`, :func:`parse_json_text`); any problem is
    one ``ConfigError`` naming ``what`` and the path."""
    path = Path(path)
    raw = read_limited(path, what)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise ConfigError(f"{what} {path} is not UTF-8 text (byte {e.start})") from None
    return parse_json_text(text, f"{what} {path}")
