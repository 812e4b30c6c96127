"""The options' declarations (mpar_addon.io.options): one rule per option, in words the site file
and the sinks both use."""

from __future__ import annotations

import math

import pytest

from mpar_addon.io.options import (
    CAMERA_OPTIONS,
    HTTP_MODES,
    HTTP_OPTIONS,
    HTTP_SPEC,
    NUMBER,
    Option,
    filter_kwargs,
)


@pytest.mark.parametrize(
    "opt, value, msg",
    [
        (Option((int,), 1, 64), 0, "k must be 1..64, got 0"),
        (Option((int,), 1, 64), 65, "k must be 1..64, got 65"),
        (Option(NUMBER, 0, 1000, lo_open=True), 0, "k must be in (0, 1000], got 0"),
        (Option(NUMBER, 0), -1, "k must be >= 0, got -1"),
        (Option(NUMBER, 0, 1000, note="(0: no cap)"), 2000.5, "k must be 0..1000 (0: no cap), got 2000.5"),
        (Option(NUMBER), math.nan, "k: must be finite, got nan"),
        (Option((int,)), True, "k: expected an integer, got True"),  # bool is not an int here
        (Option((int,)), 1.5, "k: expected an integer, got 1.5"),
        (Option(NUMBER), "5", "k: expected a number, got '5'"),
        (Option((str,), choices=("a", "b")), "c", "k must be one of a, b, got 'c'"),
        (Option((str,), length=4), "MJPEG", "k must be 4 characters, got 'MJPEG'"),
        (Option((str,), min_length=3), "ab", "k must be at least 3 characters"),
    ],
)
def test_a_refusal_names_the_key_and_the_rule(opt: Option, value, msg: str) -> None:
    assert opt.problem("k", value) == msg


@pytest.mark.parametrize(
    "opt, value",
    [
        (Option((int,), 1, 64), 1),
        (Option((int,), 1, 64), 64),
        (Option(NUMBER, 0, 1000), 0),
        (Option(NUMBER, 0, 1000), 12.5),
        (Option((bool,)), False),
        (Option((str, int)), 3),
        (Option((str,), choices=("a", "b")), "b"),
    ],
)
def test_values_inside_the_rule_pass(opt: Option, value) -> None:
    assert opt.problem("k", value) is None


def test_a_set_checks_the_keys_it_declares_and_skips_none() -> None:
    assert HTTP_OPTIONS.problem({"max_clients": 4, "mode": "mjpeg", "unknown": object()}) is None
    assert HTTP_OPTIONS.problem({"token": None, "port": 8080}) is None  # None: not given
    assert HTTP_OPTIONS.problem({"port": 8080, "max_clients": 100}) == "max_clients must be 1..64, got 100"
    assert CAMERA_OPTIONS.problem({"fourcc": "MJPG", "width": 1280}) is None


def test_the_http_modes_and_the_spec_form_come_from_one_list() -> None:
    assert HTTP_OPTIONS["mode"].choices == HTTP_MODES == ("vector", "mjpeg")
    assert HTTP_SPEC == "http[:PORT][:vector|:mjpeg]"


def test_filter_kwargs_keeps_what_the_factory_takes() -> None:
    def f(a, *, b=1):
        return a, b

    def g(**kw):
        return kw

    assert filter_kwargs(f, {"b": 2, "c": 3}) == {"b": 2}
    assert filter_kwargs(g, {"b": 2, "c": 3}) == {"b": 2, "c": 3}
