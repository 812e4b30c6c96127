"""The window sink: a borderless fullscreen window on a chosen display, through SDL2 (pygame-ce).

This is how a projector plugged into a laptop is driven: the projector is one more display, and
the window covers it exactly.  pygame-ce asks SDL for *desktop* fullscreen when the window size
equals the display's desktop mode (no mode switch, so the projector does not resync), with vsync
where a renderer offers it (``set_mode(..., vsync=1)``); without it the sink warns and runs
unsynchronised.  SDL is told not to minimise the window when it loses focus, or a click on the
laptop's own screen would blank the projection.

Conventions:

* One window per process (SDL's display module is global); a second ``WindowSink`` raises.
* Everything SDL runs on the sink's own thread (init, window, events, flips); ``push`` only
  hands the frame over (newest frame only, see :mod:`mpar_addon.io.sink_base`).  This works with SDL's
  X11, Wayland, KMS/DRM, Windows and dummy drivers; macOS only allows windows on the main thread.
* Frames whose size differs from the window are resized (once-only warning); the projector frame
  should be rendered at the projector's resolution.
* Latency "handed to output" is taken when ``flip()`` returns, i.e. after the vsync wait.
* Closing the window or pressing Esc sets :attr:`WindowSink.quit_requested`; the worker decides.

Display choice: an index (0 = primary) or a name as SDL reports it (``HDMI-1``, a monitor model;
case-insensitive, unique substring allowed).  :func:`list_displays` lists them.
"""

from __future__ import annotations

import ctypes
import glob
import logging
import os
import sys
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from ..errors import SinkError
from .options import WINDOW_OPTIONS
from .sink_base import ThreadedSink

__all__ = ["WindowSink", "DisplayInfo", "list_displays", "resolve_display"]

log = logging.getLogger(__name__)

_ACTIVE_LOCK = threading.Lock()
_ACTIVE: WindowSink | None = None


@dataclass(frozen=True)
class DisplayInfo:
    """One display as SDL sees it: ``size`` is the desktop mode (width, height) in pixels."""

    index: int
    name: str
    size: tuple[int, int]
    refresh_hz: int


def _import_pygame() -> Any:
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    try:
        import pygame
    except ImportError as exc:
        raise SinkError("window sink needs pygame-ce (pip install -r requirements.txt)") from exc
    return pygame


def _sdl_display_names(pygame: Any, count: int) -> list[str]:
    """Display names from SDL_GetDisplayName, which pygame-ce does not expose.

    Calls the SDL library bundled with pygame-ce (the copy already loaded, so the same state);
    falls back to ``display N`` where that library cannot be found.
    """
    base = Path(pygame.__file__).resolve().parent
    patterns = [
        str(base.parent / "pygame_ce.libs" / "libSDL2-2*.so*"),
        str(base / ".dylibs" / "libSDL2*.dylib"),
        str(base / "SDL2.dll"),
    ]
    for pattern in patterns:
        for path in glob.glob(pattern):
            try:
                sdl = ctypes.CDLL(path)
                sdl.SDL_GetDisplayName.restype = ctypes.c_char_p
                sdl.SDL_GetDisplayName.argtypes = [ctypes.c_int]
                names = [sdl.SDL_GetDisplayName(i) for i in range(count)]
            except (OSError, AttributeError):
                continue
            if all(n is not None for n in names):
                return [n.decode("utf-8", "replace") for n in names]
    return [f"display {i}" for i in range(count)]


_HEADLESS_DRIVERS = ("offscreen", "dummy", "evdev")


def _init_display(pygame: Any, driver: str | None) -> None:
    """Initialise SDL video, with ``driver`` if given (the environment is restored after)."""
    previous = os.environ.get("SDL_VIDEODRIVER")
    if (
        not (driver or previous)
        and sys.platform.startswith("linux")
        and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))
        and not glob.glob("/dev/dri/card*")
    ):
        # Nothing SDL could show a window on (no X, no Wayland, no KMS device): say so at once,
        # before SDL tries each driver and prints its own complaints.
        raise SinkError(
            "window sink: no display available (DISPLAY and WAYLAND_DISPLAY are not set and there "
            'is no /dev/dri/card* for KMS; window.driver = "offscreen" in the site file to run without one)'
        )
    if driver:
        os.environ["SDL_VIDEODRIVER"] = driver
    try:
        pygame.display.init()
    except pygame.error as exc:
        which = f" with driver '{driver or previous}'" if (driver or previous) else ""
        hint = ""
        if sys.platform.startswith("linux") and not (
            os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
        ):
            hint = "; DISPLAY is not set"
        raise SinkError(f"window sink: no display available{which} ({exc}{hint})") from exc
    else:
        # With no display SDL falls back to a driver that shows nothing ("offscreen", "dummy"):
        # the worker would then "project" into nothing, so that is refused unless asked for.
        got = (pygame.display.get_driver() or "").lower()
        asked = (driver or previous or "").lower()
        if got in _HEADLESS_DRIVERS and got != asked:
            pygame.display.quit()
            hint = ""
            if sys.platform.startswith("linux") and not (
                os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
            ):
                hint = "; DISPLAY is not set"
            raise SinkError(
                f"window sink: no display available (SDL fell back to its '{got}' driver, which shows "
                f'nothing{hint}; window.driver = "{got}" in the site file to want that)'
            )
    finally:
        if driver:
            if previous is None:
                os.environ.pop("SDL_VIDEODRIVER", None)
            else:
                os.environ["SDL_VIDEODRIVER"] = previous


def _query_displays(pygame: Any) -> list[DisplayInfo]:
    """Displays of the initialised pygame display module."""
    sizes = pygame.display.get_desktop_sizes()
    try:
        rates = pygame.display.get_desktop_refresh_rates()
    except (pygame.error, AttributeError):
        rates = [0] * len(sizes)
    names = _sdl_display_names(pygame, len(sizes))
    return [DisplayInfo(i, names[i], (int(s[0]), int(s[1])), int(rates[i])) for i, s in enumerate(sizes)]


def list_displays(driver: str | None = None) -> list[DisplayInfo]:
    """The displays SDL can put a window on (for ``--list-displays``).

    Initialises and shuts SDL's video down again; not to be called while a window sink is open.
    """
    with _ACTIVE_LOCK:
        if _ACTIVE is not None:
            raise SinkError("list_displays: a window sink is open in this process")
    pygame = _import_pygame()
    _init_display(pygame, driver)
    try:
        return _query_displays(pygame)
    finally:
        pygame.display.quit()


def resolve_display(display: int | str, displays: list[DisplayInfo]) -> DisplayInfo:
    """Pick ``display`` (index or name) from ``displays`` or raise ``SinkError`` listing them."""
    listing = "; ".join(f"{d.index}: '{d.name}' {d.size[0]}x{d.size[1]}" for d in displays) or "none"
    if isinstance(display, int) or (isinstance(display, str) and display.strip().isdigit()):
        idx = int(display)
        if 0 <= idx < len(displays):
            return displays[idx]
        raise SinkError(f"window sink: no display {idx} (displays: {listing})")
    wanted = str(display).strip().lower()
    exact = [d for d in displays if d.name.lower() == wanted]
    if len(exact) == 1:
        return exact[0]
    partial = [d for d in displays if wanted in d.name.lower()]
    if len(partial) == 1 and not exact:
        return partial[0]
    if exact or partial:
        raise SinkError(f"window sink: display name '{display}' is ambiguous (displays: {listing})")
    raise SinkError(f"window sink: no display named '{display}' (displays: {listing})")


class WindowSink(ThreadedSink):
    """Borderless fullscreen window on one display, fed newest-frame-only from its own thread.

    Args:
        display: display index or name (see :func:`resolve_display`).
        size: window size ``(width, height)``; default the display's desktop size (borderless
            desktop fullscreen).  Another size makes SDL switch the display mode.
        vsync: ask for vsync; falls back to none with a warning where unavailable.
        driver: SDL video driver to use (``x11``, ``wayland``, ``kmsdrm``, ``dummy``...); default
            SDL's choice or ``$SDL_VIDEODRIVER``.
        title: window title (visible in task switchers only).
        copy: copy frames on push.
        open_timeout_s: how long to wait for the window to open.
        hold_s: go black when no new frame came for this long (``None``: keep the last frame);
            a stale overlay must not stay on the wall when the worker stops feeding the window.
    """

    kind = "window"

    def __init__(
        self,
        display: int | str = 0,
        *,
        size: tuple[int, int] | None = None,
        vsync: bool = True,
        driver: str | None = None,
        title: str = "MPAR projector",
        copy: bool = True,
        open_timeout_s: float = 10.0,
        hold_s: float | None = 2.0,
    ) -> None:
        global _ACTIVE
        why = WINDOW_OPTIONS.problem({"vsync": vsync, "hold_s": hold_s, "driver": driver})
        if why is not None:
            raise SinkError(f"window sink: {why}")
        super().__init__(copy=copy, drop=True)
        with _ACTIVE_LOCK:
            if _ACTIVE is not None:
                raise SinkError("window sink: only one window per process (one is already open)")
            _ACTIVE = self
        self._want_display = display
        self._want_size = size
        self._want_vsync = vsync
        self._driver = driver
        self._title = title
        self.display_info: DisplayInfo | None = None
        self.window_size: tuple[int, int] = (0, 0)
        self.vsync = False
        self.driver_name = ""
        self.quit_requested = False
        self.warnings: list[str] = []
        self._screen: Any = None
        self._pygame: Any = None
        self._resize_warned = False
        self._hold_s = hold_s
        self._last_shown_s: float | None = None
        self.blanked = False
        self._snapshot_request = threading.Event()
        self._snapshot_done = threading.Event()
        self._snapshot: np.ndarray | None = None
        try:
            self._start_thread("mpar-window-sink", open_timeout_s)
        except BaseException:
            with _ACTIVE_LOCK:
                _ACTIVE = None
            raise

    # -- public ----------------------------------------------------------------------------------
    def snapshot(self, timeout_s: float = 2.0) -> np.ndarray | None:
        """What the window shows now, as BGR ``(H, W, 3)`` uint8 (read back on the SDL thread)."""
        if self._thread is None or not self._thread.is_alive():
            return None
        self._snapshot_done.clear()
        self._snapshot_request.set()
        if not self._snapshot_done.wait(timeout_s):
            return None
        return self._snapshot

    def stats(self) -> dict[str, Any]:
        out = super().stats()
        d = self.display_info
        out.update(
            display=None if d is None else {"index": d.index, "name": d.name, "size": d.size},
            window_size=self.window_size,
            vsync=self.vsync,
            driver=self.driver_name,
            quit_requested=self.quit_requested,
            blanked=self.blanked,
        )
        return out

    def close(self, timeout_s: float = 5.0) -> None:
        global _ACTIVE
        super().close(timeout_s)
        with _ACTIVE_LOCK:
            if _ACTIVE is self:
                _ACTIVE = None

    # -- SDL thread ------------------------------------------------------------------------------
    def _warn(self, message: str) -> None:
        self.warnings.append(message)
        log.warning("window sink: %s", message)

    def _thread_start(self) -> None:
        pygame = _import_pygame()
        self._pygame = pygame
        # Keep the projection up when the operator clicks on the laptop's own screen.
        os.environ.setdefault("SDL_VIDEO_MINIMIZE_ON_FOCUS_LOSS", "0")
        _init_display(pygame, self._driver)
        try:
            self.driver_name = pygame.display.get_driver()
            info = resolve_display(self._want_display, _query_displays(pygame))
            self.display_info = info
            size = tuple(int(v) for v in (self._want_size or info.size))
            flags = pygame.FULLSCREEN | pygame.NOFRAME
            pygame.display.set_caption(self._title)
            with warnings.catch_warnings(record=True) as caught:
                warnings.simplefilter("always")
                try:
                    screen = pygame.display.set_mode(
                        size, flags, display=info.index, vsync=int(self._want_vsync)
                    )
                except pygame.error as exc:
                    if not self._want_vsync:
                        raise
                    self._warn(f"vsync unavailable on '{info.name}' ({exc}); running without it")
                    screen = pygame.display.set_mode(size, flags, display=info.index, vsync=0)
                if self._want_vsync and any("no fast renderer" in str(w.message) for w in caught):
                    # A software renderer only emulates vsync with a timer, not the display's
                    # refresh: it adds two frame copies and up to a frame of latency for nothing.
                    self._warn(
                        f"no accelerated renderer on '{info.name}': vsync would be emulated, running without"
                    )
                    screen = pygame.display.set_mode(size, flags, display=info.index, vsync=0)
                    caught = [w for w in caught if "no fast renderer" not in str(w.message)]
            for w in caught:
                self._warn(f"SDL: {w.message}")
            self.vsync = bool(pygame.display.is_vsync())
            if self._want_vsync and not self.vsync and not any("vsync" in w for w in self.warnings):
                self._warn(f"vsync not enabled on '{info.name}'")
            pygame.mouse.set_visible(False)
            self._screen = screen
            self.window_size = screen.get_size()
            screen.fill((0, 0, 0))
            pygame.display.flip()
        except BaseException as exc:
            pygame.display.quit()
            if isinstance(exc, pygame.error):
                raise SinkError(f"window sink: cannot open the window: {exc}") from exc
            raise
        log.info(
            "window sink: %dx%d on display %d '%s' (%s, vsync %s)",
            *self.window_size,
            info.index,
            info.name,
            self.driver_name,
            "on" if self.vsync else "off",
        )

    def _output(self, frame_bgr: np.ndarray, meta: dict[str, Any]) -> None:
        pygame = self._pygame
        w, h = self.window_size
        if frame_bgr.shape[1] != w or frame_bgr.shape[0] != h:
            if not self._resize_warned:
                self._resize_warned = True
                self._warn(
                    f"frames are {frame_bgr.shape[1]}x{frame_bgr.shape[0]}, the window {w}x{h}: resizing"
                )
            frame_bgr = cv2.resize(frame_bgr, (w, h), interpolation=cv2.INTER_LINEAR)
        frame_bgr = np.ascontiguousarray(frame_bgr)
        image = pygame.image.frombuffer(frame_bgr.data, (w, h), "BGR")
        self._screen.blit(image, (0, 0))
        pygame.display.flip()
        self._last_shown_s = self._record_output(meta)
        self.blanked = False

    def _tick(self) -> None:
        pygame = self._pygame
        for event in pygame.event.get():
            if event.type == pygame.QUIT or (event.type == pygame.KEYDOWN and event.key == pygame.K_ESCAPE):
                if not self.quit_requested:
                    log.info("window sink: the window was closed (or Esc pressed)")
                self.quit_requested = True
        if (
            self._hold_s is not None
            and not self.blanked
            and self._last_shown_s is not None
            and time.monotonic() - self._last_shown_s > self._hold_s
        ):
            self._screen.fill((0, 0, 0))
            pygame.display.flip()
            self.blanked = True
            log.info("window sink: no new frame for %.1f s, blanked", self._hold_s)
        if self._snapshot_request.is_set():
            self._snapshot_request.clear()
            rgb = pygame.surfarray.array3d(self._screen)  # (W, H, 3) RGB
            self._snapshot = np.ascontiguousarray(rgb.transpose(1, 0, 2)[:, :, ::-1])
            self._snapshot_done.set()

    def _thread_stop(self) -> None:
        if self._pygame is not None:
            self._screen = None
            self._pygame.display.quit()
