"""Bad input at the worker's boundaries: clear errors, never a crash of the loop, never a wrong projection.

Fuzzed with hypothesis (bounded: a few seconds in all): the site file and scene loaders (random
JSON, mutated real scenes) and the frame path (wrong shapes, dtypes, empty frames, NaN and huge
timestamps, a session that returns a NaN pose).
"""

from __future__ import annotations

import copy
import json
import math
import time
from pathlib import Path

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpar_addon.errors import MparError
from mpar_addon.frames import Frame
from mpar_addon.io.sinks import NullSink
from mpar_addon.rig import RigModel
from mpar_addon.scene import load_scene, scene_from_dict
from mpar_addon.session import ProjectionSession
from mpar_addon.tags import MAX_WALL_MM
from mpar_addon.worker.loop import check_camera_frame, run_loop
from mpar_addon.worker.runner import check_scene
from mpar_addon.worker.site_config import load_site_config, parse_eye, site_config_from_dict

ROOT = Path(__file__).resolve().parents[1]
SCENE_PATH = ROOT / "samples" / "pipes_scene.json"
FAST = settings(
    max_examples=60, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow]
)

json_scalars = st.one_of(
    st.none(),
    st.booleans(),
    st.integers(min_value=-(2**70), max_value=2**70),
    st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=12),
)
json_values = st.recursive(
    json_scalars,
    lambda children: (
        st.lists(children, max_size=4) | st.dictionaries(st.text(max_size=8), children, max_size=4)
    ),
    max_leaves=12,
)
site_keys = st.sampled_from(
    [
        "scene",
        "source",
        "sink",
        "hold_s",
        "status_interval_s",
        "log_level",
        "eye",
        "frames",
        "seed",
        "camera",
        "http",
        "window",
        "x",
    ]
)
section_keys = st.sampled_from(
    ["width", "height", "fps", "fourcc", "port", "host", "token", "jpeg_quality", "vsync", "hold_s", "zz"]
)


@FAST
@given(
    st.dictionaries(
        site_keys, json_values | st.dictionaries(section_keys, json_values, max_size=4), max_size=6
    )
)
def test_site_config_from_random_dicts(data) -> None:
    try:
        cfg = site_config_from_dict(data, where="site.json")
    except MparError as e:
        assert "\n" not in str(e) and str(e).startswith("site.json")
        return
    if cfg.hold_s is not None:
        assert math.isfinite(cfg.hold_s) and cfg.hold_s >= 0


@FAST
@given(st.binary(max_size=200))
def test_site_file_of_random_bytes(tmp_path_factory, raw: bytes) -> None:
    p = tmp_path_factory.mktemp("site") / "site.toml"
    p.write_bytes(raw)
    try:
        load_site_config(p)
    except MparError as e:
        assert "\n" not in str(e)


@pytest.fixture(scope="module")
def scene_dict() -> dict:
    return json.loads(SCENE_PATH.read_text())


def _paths(d, prefix=()):
    """Every (path, value) in a nested JSON document."""
    yield prefix, d
    if isinstance(d, dict):
        for k, v in d.items():
            yield from _paths(v, (*prefix, k))
    elif isinstance(d, list):
        for i, v in enumerate(d[:3]):
            yield from _paths(v, (*prefix, i))


nasty = st.one_of(
    st.sampled_from([float("nan"), float("inf"), -1e308, 1e308, 0, -1, None, "", [], {}, "x", True, 2**64]),
    json_values,
)


@settings(
    max_examples=100,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)
@given(data=st.data())
def test_mutated_scene_loads_or_fails_clearly(scene_dict, data) -> None:
    doc = copy.deepcopy(scene_dict)
    paths = [p for p, _ in _paths(doc) if p]
    for _ in range(data.draw(st.integers(1, 3))):
        path = data.draw(st.sampled_from(paths))
        target = doc
        try:
            for key in path[:-1]:
                target = target[key]
            target[path[-1]] = data.draw(nasty)
        except (KeyError, IndexError, TypeError):
            continue
    try:
        scene = scene_from_dict(doc, ROOT / "samples", where="scene.json")
    except MparError as e:
        assert "\n" not in str(e)
        return
    # what the worker accepts must be usable: finite, sane tag geometry, a session can be built
    try:
        check_scene(scene)
    except MparError as e:
        assert "\n" not in str(e)
        return
    corners = scene.layout.all_corners_mm()
    assert np.all(np.isfinite(corners)) and np.all(np.abs(corners) <= MAX_WALL_MM)
    try:
        ProjectionSession(scene.layout, scene.projector_size, scene.camera_intrinsics, scene.overlay)
    except MparError:
        pass


# -- the frame path ---------------------------------------------------------------------------


class ListSource:
    """Gives the frames of a list, stamped now unless a frame carries its own timestamp."""

    virtual_clock = False

    def __init__(self, items) -> None:
        self.items = list(items)
        self._ended = False
        self.warnings: list[str] = []

    @property
    def ended(self) -> bool:
        return self._ended

    def read(self, timeout_s=None):
        if not self.items:
            self._ended = True
            return None
        item = self.items.pop(0)
        if isinstance(item, tuple):
            return Frame(*item)
        return Frame(item, time.monotonic())

    def close(self) -> None:
        self._ended = True


@pytest.fixture(scope="module")
def session_parts():
    scene = load_scene(SCENE_PATH)
    rig = scene.rig or RigModel.default()
    return scene, scene.camera_intrinsics or rig.camera


def new_session(session_parts) -> ProjectionSession:
    scene, intr = session_parts
    cfg = scene.session_config()
    cfg.hold_s = 0.2
    return ProjectionSession(scene.layout, scene.projector_size, intr, scene.overlay, cfg)


def run_frames(session, items):
    diags = []
    res = run_loop(
        ListSource(items), NullSink(), session, observer=lambda d, m: diags.append(d), status_interval_s=0
    )
    return res, diags


dtypes = st.sampled_from([np.uint8, np.uint16, np.int8, np.float32, np.float64, np.bool_, np.int64])
shapes = st.one_of(
    st.tuples(st.integers(0, 40), st.integers(0, 40)),
    st.tuples(st.integers(0, 40), st.integers(0, 40), st.integers(0, 5)),
    st.tuples(st.integers(0, 3)),
    st.tuples(st.integers(0, 3), st.integers(0, 3), st.integers(0, 3), st.integers(0, 3)),
    st.just((720, 1280, 3)),
    st.just((720, 1280)),
    st.just((1280, 720, 3)),
)


@st.composite
def frames(draw):
    kind = draw(st.sampled_from(["array", "array", "array", "junk", "timestamp"]))
    if kind == "junk":
        return draw(st.sampled_from([None, 0, "frame", [1, 2, 3], b"\xff\xd8"]))
    shape = draw(shapes)
    dtype = draw(dtypes)
    fill = draw(st.sampled_from([0, 1, 127, 255, "nan", "random"]))
    if fill == "random":
        a = np.random.default_rng(draw(st.integers(0, 100))).integers(0, 256, shape).astype(dtype)
    elif fill == "nan" and np.issubdtype(dtype, np.floating):
        a = np.full(shape, np.nan, dtype)
    else:
        a = np.full(shape, 0 if fill == "nan" else fill).astype(dtype)
    if kind == "timestamp":
        return (
            np.zeros((720, 1280, 3), np.uint8),
            draw(st.sampled_from([float("nan"), float("inf"), -1e300, 1e300, "soon", None])),
        )
    return a


@settings(
    max_examples=25,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow],
)
@given(st.lists(frames(), min_size=1, max_size=4))
def test_bad_frames_never_crash_the_loop(session_parts, items) -> None:
    session = new_session(session_parts)
    res, diags = run_frames(session, items)
    assert res.frames == len(items) and len(diags) == len(items)
    for d in diags:
        assert d.state == "blank"  # no pose was ever measured: nothing may be drawn
        assert d.projector_from_wall is None


def test_bad_frames_are_refused_with_a_reason() -> None:
    ok = np.zeros((720, 1280, 3), np.uint8)
    check = check_camera_frame
    assert check(ok, 1.0, (1280, 720)) is None
    assert check(ok[..., 0], 1.0, (1280, 720)) is None
    assert "dtype float32" in check(ok.astype(np.float32), 1.0, None)
    assert "shape (720, 1280, 4)" in check(np.zeros((720, 1280, 4), np.uint8), 1.0, None)
    assert "empty" in check(np.zeros((0, 0, 3), np.uint8), 1.0, None)
    assert "calibration is for 1280x720" in check(np.zeros((480, 640, 3), np.uint8), 1.0, (1280, 720))
    assert "not finite" in check(ok, float("nan"), None)
    assert "not a number" in check(ok, "soon", None)
    assert "not an image" in check([[0]], 1.0, None)


def test_time_going_backwards_or_from_the_future_is_refused(session_parts) -> None:
    session = new_session(session_parts)
    now = time.monotonic()
    img = np.zeros((720, 1280, 3), np.uint8)
    res, diags = run_frames(session, [(img, now), (img, now - 5.0), (img, now + 1e6), (img, 1e300)])
    assert res.frames_rejected == 3 and res.frames == 4


def test_nan_pose_from_the_session_is_never_projected(session_parts) -> None:
    """Defence in depth: whatever the session says, a non-finite pose is blanked by the loop."""
    session = new_session(session_parts)
    real = session.step

    def bad_step(image, t):
        r = real(image, t)
        r.diag.state = "fresh"
        r.diag.projector_from_wall = np.full((3, 3), np.nan)
        r.projector_frame[:] = 255  # as if content had been drawn through it
        return r

    session.step = bad_step  # type: ignore[method-assign]
    pushed = []

    class Keep(NullSink):
        def push(self, frame, meta=None):
            pushed.append((frame.copy(), dict(meta or {})))
            return super().push(frame, meta)

    res = run_loop(ListSource([np.zeros((720, 1280, 3), np.uint8)] * 2), Keep(), session, status_interval_s=0)
    assert res.frames == 2
    for frame, meta in pushed:
        assert meta["state"] == "blank"
        assert np.array_equal(frame, session.blank_frame())  # markers only, no content


@FAST
@given(st.lists(st.floats(allow_nan=True, allow_infinity=True), min_size=0, max_size=4))
def test_eye_values(values) -> None:
    text = ",".join(repr(v) for v in values)
    try:
        eye = np.asarray(parse_eye(text))
    except MparError:
        return
    assert eye.shape == (3,) and np.all(np.isfinite(eye))


# -- through the command lines: mutated scene, site, overlay and IFC files (tests/cli_fuzz.py) --
def _assert_clean(outcomes) -> None:
    from tests.cli_fuzz import counts, report

    c = counts(outcomes)
    print(report(outcomes))
    assert c["traceback"] == c["hang"] == c["crash"] == c["unclear"] == 0, report(outcomes)
    assert c["clean error"] > 0


def test_cli_fuzz_small_subset() -> None:
    from tests.cli_fuzz import make_mutants, run_all

    _assert_clean(run_all(make_mutants(20, seed=11), workers=2))


@pytest.mark.slow
def test_cli_fuzz_240_mutants() -> None:
    from tests.cli_fuzz import make_mutants, run_all

    outcomes = run_all(make_mutants(240, seed=0), workers=3)
    assert len(outcomes) >= 200
    _assert_clean(outcomes)
