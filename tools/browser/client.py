"""Python side of ``driver.mjs``: drive Debian's Chromium through playwright-core from tests/bench.

Usage::

    reason = missing()            # None when node, chromium and playwright-core are there
    with Browser(width=960, height=540) as b:
        b.call("goto", url=sink.url)
        b.call("wait", expr="window.mpar && window.mpar.frames > 0", timeout_ms=10000)

Every call has a timeout; the node process is killed on close.
"""

from __future__ import annotations

import json
import os
import queue
import shutil
import subprocess
import threading
from collections import deque
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
DRIVER = HERE / "driver.mjs"
CHROMIUM = os.environ.get("MPAR_CHROMIUM", "/usr/bin/chromium")


class BrowserError(RuntimeError):
    """A driver command failed or timed out."""


def missing() -> str | None:
    """Why the browser tests cannot run here, or ``None`` when they can."""
    if shutil.which("node") is None:
        return "node is not installed (run scripts/ci_system_deps.sh)"
    if not Path(CHROMIUM).exists():
        return f"{CHROMIUM} is not installed (run scripts/ci_system_deps.sh)"
    if not (HERE / "node_modules" / "playwright-core").is_dir():
        return "playwright-core is not installed in tools/browser (run scripts/ci_system_deps.sh)"
    return None


class Browser:
    """One headless Chromium page, driven over the driver's JSON line protocol."""

    def __init__(self, width: int = 1280, height: int = 720, launch_timeout_s: float = 60.0) -> None:
        self._proc = subprocess.Popen(
            ["node", str(DRIVER)],
            cwd=HERE,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            bufsize=1,
        )
        self._lines: queue.Queue[str | None] = queue.Queue()
        self.stderr: deque[str] = deque(maxlen=200)
        threading.Thread(target=self._pump, args=(self._proc.stdout, self._lines), daemon=True).start()
        threading.Thread(target=self._drain, args=(self._proc.stderr,), daemon=True).start()
        try:
            self.version = self.call(
                "launch", timeout_s=launch_timeout_s, width=width, height=height, executablePath=CHROMIUM
            )
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _pump(stream: Any, out: queue.Queue[str | None]) -> None:
        for line in stream:
            out.put(line)
        out.put(None)

    def _drain(self, stream: Any) -> None:
        for line in stream:
            self.stderr.append(line.rstrip())

    def call(self, op: str, timeout_s: float = 30.0, **args: Any) -> Any:
        """Send one command; return its value or raise :class:`BrowserError`."""
        if self._proc.poll() is not None:
            raise BrowserError(f"driver exited ({self._proc.returncode}): {' | '.join(self.stderr)}")
        assert self._proc.stdin is not None
        self._proc.stdin.write(json.dumps({"op": op, **args}) + "\n")
        self._proc.stdin.flush()
        try:
            line = self._lines.get(timeout=timeout_s)
        except queue.Empty:
            raise BrowserError(f"{op}: no answer within {timeout_s:.0f} s") from None
        if line is None:
            raise BrowserError(f"{op}: driver exited: {' | '.join(self.stderr)}")
        answer = json.loads(line)
        if not answer.get("ok"):
            raise BrowserError(f"{op}: {answer.get('error')}")
        return answer.get("value")

    def close(self) -> None:
        """Quit Chromium and the driver (killed if it does not exit in time)."""
        if self._proc.poll() is None:
            try:
                self.call("quit", timeout_s=10.0)
            except (BrowserError, OSError, ValueError):
                pass
            try:
                self._proc.wait(5.0)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(5.0)
        for s in (self._proc.stdin, self._proc.stdout, self._proc.stderr):
            if s is not None:
                try:
                    s.close()
                except OSError:
                    pass

    def __enter__(self) -> Browser:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
