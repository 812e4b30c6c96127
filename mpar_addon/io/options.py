"""The options of the sources and sinks, each declared once, and how a spec string's options reach them.

The worker hands one set of keyword options (a site file's ``[camera]``, ``[http]`` and
``[window]`` tables, the command line's ``--http-mode``...) to whichever source or sink its spec
names.  Each option's type and allowed values are declared here, once: the site file
(:mod:`mpar_addon.worker.site_config`) checks its tables against them, the command line takes
its choices from them (``--http-mode``), and the sinks check their constructor arguments with
them, so a value refused in one place is refused in every place with the same words.

This module imports nothing heavier than the standard library: the command line reads it before
the rest of the core is loaded.
"""

from __future__ import annotations

import inspect
import logging
import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

__all__ = [
    "Option",
    "OptionSet",
    "quote",
    "filter_kwargs",
    "NUMBER",
    "HTTP_MODES",
    "HTTP_SPEC",
    "HTTP_OPTIONS",
    "WINDOW_OPTIONS",
    "CAMERA_OPTIONS",
]

log = logging.getLogger(__name__)

NUMBER: tuple[type, ...] = (int, float)
_TYPE_NAMES = {int: "an integer", float: "a number", str: "a string", bool: "true/false", list: "a list"}


def _fmt(v: float) -> str:
    return f"{v:g}"


def quote(value: Any, limit: int = 60) -> str:
    """``repr(value)`` cut to ``limit`` characters: a refusal never echoes a huge value back."""
    if isinstance(value, str | bytes | list | tuple | dict) and len(value) > 10 * limit:
        head = list(value.items())[:3] if isinstance(value, dict) else value[:limit]
        return f"{repr(head)[:limit]}... ({type(value).__name__} of {len(value)})"
    text = repr(value)
    return text if len(text) <= limit else text[:limit] + f"... ({len(text)} characters)"


@dataclass(frozen=True)
class Option:
    """One option: the Python types it takes (``bool`` is never an ``int`` here), and its allowed values.

    Args:
        types: accepted types; ``NUMBER`` for ``int`` or ``float``.
        lo, hi: allowed range (``None``: unbounded); ``lo`` itself is excluded when ``lo_open``.
        choices: the allowed strings (compared as given).
        length: the exact length a string must have.
        min_length: the least length a string must have.
        note: said after the rule in a refusal, e.g. ``"(0: no cap)"``.
    """

    types: tuple[type, ...]
    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    choices: tuple[str, ...] = ()
    length: int | None = None
    min_length: int | None = None
    note: str = ""

    def type_ok(self, value: Any) -> bool:
        if isinstance(value, bool) and bool not in self.types:
            return False
        return isinstance(value, self.types)

    def rule(self) -> str:
        """The allowed values in words (``"1..64"``, ``"in (0, 1000]"``, ``"one of vector, mjpeg"``)."""
        if self.choices:
            return "one of " + ", ".join(self.choices)
        if self.lo is not None and self.hi is not None:
            if self.lo_open:
                return f"in ({_fmt(self.lo)}, {_fmt(self.hi)}]"
            return f"{_fmt(self.lo)}..{_fmt(self.hi)}"
        if self.lo is not None:
            return f"{'>' if self.lo_open else '>='} {_fmt(self.lo)}"
        if self.hi is not None:
            return f"<= {_fmt(self.hi)}"
        return ""

    def problem(self, key: str, value: Any) -> str | None:
        """Why ``value`` is not acceptable for ``key`` (one line starting with ``key``), or ``None``."""
        if not self.type_ok(value):
            names = "a number" if self.types == NUMBER else " or ".join(_TYPE_NAMES[t] for t in self.types)
            return f"{key}: expected {names}, got {quote(value)}"
        note = f" {self.note}" if self.note else ""
        if isinstance(value, int | float) and not isinstance(value, bool):
            if not math.isfinite(value):
                return f"{key}: must be finite, got {quote(value)}"
            too_low = self.lo is not None and (value <= self.lo if self.lo_open else value < self.lo)
            too_high = self.hi is not None and value > self.hi
            if too_low or too_high:
                return f"{key} must be {self.rule()}{note}, got {quote(value)}"
        if isinstance(value, str):
            if self.choices and value not in self.choices:
                return f"{key} must be {self.rule()}{note}, got {quote(value)}"
            if self.length is not None and len(value) != self.length:
                return f"{key} must be {self.length} characters{note}, got {quote(value)}"
            if self.min_length is not None and len(value) < self.min_length:
                return f"{key} must be at least {self.min_length} characters{note}"
        return None


class OptionSet(dict[str, Option]):
    """The options of one source or sink, by keyword name."""

    def __init__(self, name: str, options: Mapping[str, Option]) -> None:
        super().__init__(options)
        self.name = name

    def problem(self, values: Mapping[str, Any]) -> str | None:
        """The first problem with ``values`` (the keys this set declares; others are not looked at)."""
        for key, value in values.items():
            opt = self.get(key)
            if opt is not None and value is not None:
                why = opt.problem(key, value)
                if why is not None:
                    return why
        return None


HTTP_MODES = ("vector", "mjpeg")
# the --sink form of the http sink: http[:PORT][:vector|:mjpeg]
HTTP_SPEC = "http[:PORT][" + "|".join(":" + m for m in HTTP_MODES) + "]"

HTTP_OPTIONS = OptionSet(
    "http",
    {
        "host": Option((str,)),
        "port": Option((int,), 0, 65535),
        "allow_remote": Option((bool,)),
        "token": Option((str,), min_length=16, note="(or leave it out for a random one)"),
        "max_clients": Option((int,), 1, 64),
        "jpeg_quality": Option((int,), 1, 100),
        "mode": Option((str,), choices=HTTP_MODES),
        "max_fps": Option(NUMBER, 0, 1000, note="(0: no cap)"),
    },
)

WINDOW_OPTIONS = OptionSet(
    "window",
    {"vsync": Option((bool,)), "hold_s": Option(NUMBER, 0), "driver": Option((str,))},
)

CAMERA_OPTIONS = OptionSet(
    "camera",
    {
        "width": Option((int,), 0, 16384, lo_open=True),
        "height": Option((int,), 0, 16384, lo_open=True),
        "fps": Option(NUMBER, 0, 1000, lo_open=True),
        "fourcc": Option((str,), length=4, note='(e.g. "MJPG")'),
        "lock_focus": Option((bool,)),
        "focus": Option(NUMBER),
        "lock_exposure": Option((bool,)),
        "exposure": Option(NUMBER),
        "realtime": Option((bool,)),
    },
)


def filter_kwargs(factory: Callable[..., Any], opts: Mapping[str, Any]) -> dict[str, Any]:
    """The subset of ``opts`` that ``factory`` takes as keywords (the worker passes one set of
    options to whichever source or sink the spec names; the others are ignored)."""
    params = inspect.signature(factory).parameters
    if any(p.kind is inspect.Parameter.VAR_KEYWORD for p in params.values()):
        return dict(opts)
    ignored = sorted(set(opts) - set(params))
    if ignored:
        log.debug("%s ignores options %s", getattr(factory, "__name__", factory), ", ".join(ignored))
    return {k: v for k, v in opts.items() if k in params}
