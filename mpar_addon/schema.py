"""One strict schema layer for the files a person writes: scene, overlay, site and layout files.

A schema is a tree of small rules (:class:`Int`, :class:`Num`, :class:`Bool`, :class:`Str`,
:class:`List`, :class:`Obj`, :class:`Either`, :class:`Anything`).  :func:`check` walks a parsed
document against one and raises :class:`~mpar_addon.errors.ConfigError` with one line naming
the key by its path (``session.marker_cell_px must be 1..256, got -14``):

* integers are integers (``1920.7`` and ``"1920"`` are refused, never rounded or parsed) and
  booleans are booleans (``"false"`` is not false, ``1`` is not true);
* numbers are finite and inside their range;
* unknown keys are refused in every object (a typo must not fall back to a default);
* values quoted in a message are cut to :data:`MAX_QUOTE` characters, so a 50 MB value is never
  echoed back.

Reading the file itself (regular files only, size and nesting limits) is
:func:`mpar_addon.fileio.read_json`.  This module imports nothing heavier than the standard
library and :mod:`mpar_addon.errors`.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

from .errors import ConfigError

__all__ = [
    "MAX_QUOTE",
    "quote",
    "Rule",
    "Int",
    "Num",
    "Bool",
    "Str",
    "List",
    "Obj",
    "Either",
    "Anything",
    "check",
    "rule_for_default",
]

MAX_QUOTE = 60  # characters of a value quoted in a message


def quote(value: Any, limit: int = MAX_QUOTE) -> str:
    """``repr(value)`` cut to ``limit`` characters (a long value says how long it was)."""
    if isinstance(value, str | bytes | list | dict) and len(value) > 10 * limit:
        # repr of a huge value is itself costly: cut first
        kind = type(value).__name__
        head = value[:limit] if not isinstance(value, dict) else dict(list(value.items())[:3])
        return f"{repr(head)[:limit]}... ({kind} of {len(value)})"
    text = repr(value)
    if len(text) > limit:
        return text[:limit] + f"... ({len(text)} characters)"
    return text


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _kind(value: Any) -> str:
    if isinstance(value, bool):
        return "true/false"
    if value is None:
        return "null"
    return {int: "an integer", float: "a number", str: "a string", list: "a list", dict: "an object"}.get(
        type(value), type(value).__name__
    )


class Rule:
    """A rule for one value; :meth:`check` raises ``ConfigError`` naming ``path``."""

    what = "a value"

    def check(self, value: Any, path: str) -> None:
        raise NotImplementedError

    def fail(self, path: str, message: str) -> ConfigError:
        return ConfigError(f"{path or 'top level'}: {message}")


def _bounds(lo: float | None, hi: float | None, lo_open: bool, hi_open: bool) -> str:
    if lo is not None and hi is not None:
        if not (lo_open or hi_open):
            return f"{lo:g}..{hi:g}"
        return f"in {'(' if lo_open else '['}{lo:g}, {hi:g}{')' if hi_open else ']'}"
    if lo is not None:
        return f"{'>' if lo_open else '>='} {lo:g}"
    if hi is not None:
        return f"{'<' if hi_open else '<='} {hi:g}"
    return ""


@dataclass
class Num(Rule):
    """A finite number (an integer is a number too; ``true`` is not) inside its range."""

    lo: float | None = None
    hi: float | None = None
    lo_open: bool = False
    hi_open: bool = False
    note: str = ""
    what = "a number"

    def check(self, value: Any, path: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise self.fail(path, f"expected {self.what}, got {quote(value)}")
        if isinstance(value, float) and not math.isfinite(value):
            raise self.fail(path, f"must be a finite number, got {value}")
        v = (
            float(value)
            if not isinstance(value, int) or abs(value) < 2**63
            else math.copysign(math.inf, value)
        )
        low = self.lo is not None and (v <= self.lo if self.lo_open else v < self.lo)
        high = self.hi is not None and (v >= self.hi if self.hi_open else v > self.hi)
        if low or high:
            rule = _bounds(self.lo, self.hi, self.lo_open, self.hi_open)
            note = f" {self.note}" if self.note else ""
            raise ConfigError(f"{path} must be {rule}{note}, got {quote(value)}")


@dataclass
class Int(Num):
    """An integer (``1920.0``, ``1920.7``, ``"1920"`` and ``true`` are refused) inside its range."""

    what = "an integer"

    def check(self, value: Any, path: str) -> None:
        if isinstance(value, bool) or not isinstance(value, int):
            raise self.fail(path, f"expected an integer, got {quote(value)}")
        super().check(value, path)


class Bool(Rule):
    """``true`` or ``false`` only (``"false"``, ``0`` and ``1`` are refused)."""

    what = "true/false"

    def check(self, value: Any, path: str) -> None:
        if not isinstance(value, bool):
            raise self.fail(path, f"expected true or false, got {quote(value)}")


@dataclass
class Str(Rule):
    """A string of at most ``max_len`` characters, one of ``choices`` when given."""

    max_len: int = 4096
    choices: tuple[str, ...] = ()
    min_len: int = 0
    what = "a string"

    def check(self, value: Any, path: str) -> None:
        if not isinstance(value, str):
            raise self.fail(path, f"expected a string, got {quote(value)}")
        if self.choices and value not in self.choices:
            raise ConfigError(f"{path} must be one of {', '.join(self.choices)}, got {quote(value)}")
        if len(value) > self.max_len:
            raise ConfigError(f"{path}: at most {self.max_len} characters, got {len(value)}")
        if len(value) < self.min_len:
            raise ConfigError(f"{path}: at least {self.min_len} characters, got {quote(value)}")


@dataclass
class List(Rule):
    """A list of ``item`` values, ``length`` exactly or ``min_len..max_len`` of them."""

    item: Rule
    min_len: int = 0
    max_len: int = 100_000
    length: int | None = None
    what = "a list"

    def check(self, value: Any, path: str) -> None:
        if not isinstance(value, list):
            raise self.fail(path, f"expected a list, got {quote(value)}")
        n = len(value)
        if self.length is not None and n != self.length:
            raise ConfigError(f"{path}: expected {self.length} values, got {n}")
        if n < self.min_len or n > self.max_len:
            raise ConfigError(f"{path}: expected {self.min_len}..{self.max_len} values, got {n}")
        for i, v in enumerate(value):
            self.item.check(v, _join(path, i))


@dataclass
class Obj(Rule):
    """An object with the keys of ``fields`` only; ``required`` keys must be there.

    ``extra`` (optional): a check of the whole object after its keys, e.g. a rule between two
    fields; it returns a problem (one line) or ``None``.
    """

    fields: Mapping[str, Rule]
    required: tuple[str, ...] = ()
    extra: Callable[[dict[str, Any]], str | None] | None = None
    what = "an object"

    def check(self, value: Any, path: str) -> None:
        if not isinstance(value, dict):
            raise self.fail(path, f"expected an object, got {quote(value)}")
        for key, v in value.items():
            rule = self.fields.get(key)
            if rule is None:
                known = ", ".join(sorted(self.fields))
                raise self.fail(path, f"unknown key {quote(key)} (known: {known})")
            rule.check(v, _join(path, key))
        for key in self.required:
            if key not in value:
                raise self.fail(path, f"missing {key!r}")
        if self.extra is not None:
            why = self.extra(value)
            if why is not None:
                raise self.fail(path, why)


@dataclass
class Either(Rule):
    """The first of ``rules`` whose kind matches; ``null`` allowed when ``nullable``."""

    rules: tuple[Rule, ...]
    nullable: bool = False
    what: str = field(default="")

    def check(self, value: Any, path: str) -> None:
        if value is None and self.nullable:
            return
        errors = []
        for rule in self.rules:
            try:
                rule.check(value, path)
                return
            except ConfigError as e:
                errors.append(e)
        if len(errors) == 1:
            raise errors[0]  # one rule (or null): its own message
        kinds = " or ".join(r.what for r in self.rules) + (" or null" if self.nullable else "")
        # A value of the right kind that breaks that kind's rule gets that rule's message.
        for rule, e in zip(self.rules, errors, strict=True):
            if _kind(value) == rule.what or (rule.what == "a number" and _kind(value) == "an integer"):
                raise e
        raise self.fail(path, f"expected {kinds}, got {quote(value)}")


class Anything(Rule):
    """Any JSON value (still finite numbers: :func:`check` looks at every number)."""

    what = "a value"

    def check(self, value: Any, path: str) -> None:
        _finite_everywhere(value, path)


def nullable(rule: Rule) -> Either:
    return Either((rule,), nullable=True)


def _finite_everywhere(value: Any, path: str, depth: int = 0) -> None:
    stack: list[tuple[Any, str]] = [(value, path)]
    while stack:
        v, p = stack.pop()
        if isinstance(v, float) and not math.isfinite(v):
            raise ConfigError(f"{p or 'top level'}: must be a finite number, got {v}")
        if isinstance(v, dict):
            stack.extend((x, _join(p, str(k))) for k, x in v.items())
        elif isinstance(v, list):
            stack.extend((x, _join(p, i)) for i, x in enumerate(v))


def check(value: Any, rule: Rule, path: str = "") -> None:
    """Check ``value`` against ``rule``; raises :class:`ConfigError` naming the key's path."""
    rule.check(value, path)


def rule_for_default(default: Any, ranges: Mapping[str, Rule], name: str) -> Rule:
    """The rule for a keyword whose default is ``default``: ``ranges[name]`` when declared, else
    one of the default's kind (a bool default takes true/false, an int default an integer, a
    float one a finite number, a string a string, ``None`` any value)."""
    if name in ranges:
        return ranges[name]
    if isinstance(default, bool):
        return Bool()
    if isinstance(default, int):
        return Int()
    if isinstance(default, float):
        return Num()
    if isinstance(default, str):
        return Str()
    return Anything()


def rule_for_annotation(annotation: Any, ranges: Mapping[str, Rule], name: str) -> Rule:
    """As :func:`rule_for_default`, from a dataclass field's annotation (``"float"``, ``int``...)."""
    if name in ranges:
        return ranges[name]
    text = annotation if isinstance(annotation, str) else getattr(annotation, "__name__", str(annotation))
    base = {"bool": Bool(), "int": Int(), "float": Num(), "str": Str()}.get(text.replace(" ", ""))
    if base is not None:
        return base
    if text.replace(" ", "") in ("float|None", "int|None", "str|None", "bool|None"):
        inner = {"float": Num(), "int": Int(), "str": Str(), "bool": Bool()}[text.split("|")[0].strip()]
        return nullable(inner)
    return Anything()
