"""Faults the worker survives, each through :func:`mpar_addon.worker.loop.run_loop` (the worker's own loop).

Camera frames are rendered once by the simulator (in lockstep with a session, so they show the
projected markers) and replayed by scripted sources with live (monotonic) timestamps.
"""

from __future__ import annotations

import io
import json
import logging
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from mpar_addon.frames import Frame
from mpar_addon.io.sinks import NullSink
from mpar_addon.rig import RigModel
from mpar_addon.scene import load_scene
from mpar_addon.session import ProjectionSession
from mpar_addon.sim.rig import SimSource, trajectory
from mpar_addon.worker.loop import LoopResult, run_loop

ROOT = Path(__file__).resolve().parents[2]
HOLD_S = 0.3


@pytest.fixture(scope="module")
def scene():
    return load_scene(ROOT / "samples" / "pipes_scene.json")


def make_session(scene, hold_s: float = HOLD_S, adaptive: bool = False) -> ProjectionSession:
    cfg = scene.session_config()
    cfg.hold_s = hold_s
    # Frames rendered once and replayed into fresh sessions need the markers to stay where the
    # rendering session showed them (adaptive placement follows one session's history); a live
    # closed loop (adaptive=True) moves them off the printed tags.
    cfg.adaptive_markers = adaptive
    rig = scene.rig or RigModel.default()
    return ProjectionSession(
        scene.layout, scene.projector_size, scene.camera_intrinsics or rig.camera, scene.overlay, cfg
    )


@pytest.fixture(scope="module")
def frames(scene) -> dict[str, list[np.ndarray]]:
    """Camera frames: 4 at pose A (still), then 3 at pose B, far from A (a jump of the rig)."""
    rig = scene.rig or RigModel.default()
    traj = trajectory(400, scene.layout, seed=3)
    a, b = traj[0], traj[250]
    src = SimSource(layout=scene.layout, rig=rig, poses=[a] * 4 + [b] * 3, seed=1, sim_options=scene.sim)
    session = make_session(scene)
    out = []
    for k, f in enumerate(src):
        res = session.step(f.image, k / 60)
        src.observe_output(res.projector_frame.copy())
        out.append(f.image)
    return {"a": out[1:4], "b": out[4:]}


class ScriptedSource:
    """Replays a script of ``("frame", image)`` and ``("gap", seconds)`` like a live camera."""

    virtual_clock = False

    def __init__(self, script: list[tuple[str, object]]) -> None:
        self.script = list(script)
        self.warnings: list[str] = []
        self.name = "scripted camera"
        self._gap_until: float | None = None
        self._ended = False
        self.observed = 0

    @property
    def ended(self) -> bool:
        return self._ended

    def read(self, timeout_s: float | None = None) -> Frame | None:
        if self._gap_until is not None:
            left = self._gap_until - time.monotonic()
            if left > 0:
                time.sleep(min(timeout_s or left, left))
                return None
            self._gap_until = None
        if not self.script:
            self._ended = True
            return None
        kind, value = self.script.pop(0)
        if kind == "gap":
            self._gap_until = time.monotonic() + float(value)
            return self.read(timeout_s)
        if kind == "warn":
            self.warnings.append(str(value))
            return self.read(timeout_s)
        time.sleep(0.005)
        return Frame(value, time.monotonic())

    def observe_output(self, frame: np.ndarray) -> None:
        self.observed += 1

    def close(self) -> None:
        self._ended = True


class Recorder:
    """The loop's per-frame observer: keeps each pushed frame's state and pose age."""

    def __init__(self) -> None:
        self.states: list[str] = []
        self.ages: list[float] = []
        self.diags: list[object] = []

    def __call__(self, diag, meta) -> None:
        self.states.append(diag.state)
        self.ages.append(diag.pose_age_s)
        self.diags.append(diag)


def loop(scene, script, sink=None, **kw) -> tuple[LoopResult, Recorder, ScriptedSource]:
    rec = Recorder()
    src = ScriptedSource(script)
    sink = sink or NullSink()
    res = run_loop(
        src, sink, make_session(scene), observer=rec, status_interval_s=0, read_timeout_s=0.05, **kw
    )
    return res, rec, src


def runs(states: list[str]) -> list[str]:
    """Collapse repeats: ["fresh", "fresh", "held"] -> ["fresh", "held"]."""
    return [s for i, s in enumerate(states) if i == 0 or s != states[i - 1]]


def assert_safe(rec: Recorder, hold_s: float = HOLD_S) -> None:
    """No frame drawn with content rests on a pose older than hold_s."""
    for state, age in zip(rec.states, rec.ages, strict=True):
        if state != "blank":
            assert age <= hold_s + 1e-9, (state, age)


def test_camera_gone_and_back(scene, frames):
    a = frames["a"]
    script = [("frame", f) for f in a] + [("gap", 1.0)] + [("frame", f) for f in a]
    res, rec, src = loop(scene, script)
    assert runs(rec.states) == ["fresh", "held", "blank", "fresh"], rec.states
    assert res.no_camera_pushes >= 10  # kept pushing (held, then blank) every read timeout
    assert res.states["fresh"] == 6 and src.observed == len(rec.states)
    assert_safe(rec)


def test_all_tags_occluded_then_visible(scene, frames):
    grey = np.full_like(frames["a"][0], 128)
    script = [("frame", f) for f in frames["a"]]
    script += (
        [("frame", grey)] * 3 + [("gap", 0.4)] + [("frame", grey)] * 2 + [("frame", f) for f in frames["a"]]
    )
    res, rec, _ = loop(scene, script)
    assert runs(rec.states) == ["fresh", "held", "blank", "fresh"], rec.states
    assert_safe(rec)


class HalfOccluded:
    """The simulated rig, live (it sees what the session projects), with the left half of the
    camera's view hidden (a person, a ladder) from frame ``start`` on; monotonic timestamps."""

    virtual_clock = False

    def __init__(self, sim: SimSource, start: int) -> None:
        self.sim, self.start, self.k = sim, start, 0

    @property
    def ended(self) -> bool:
        return self.sim.ended

    def observe_output(self, frame: np.ndarray) -> None:
        self.sim.observe_output(frame)

    def read(self, timeout_s=None):
        f = self.sim.read(timeout_s)
        if f is None:
            return None
        img = f.image
        if self.k >= self.start:
            img = img.copy()
            img[:, : img.shape[1] // 2] = 128
        self.k += 1
        return Frame(img, time.monotonic())

    def close(self) -> None:
        self.sim.close()


def test_half_the_tags_occluded_stays_fresh(scene):
    rig = scene.rig or RigModel.default()
    pose = trajectory(400, scene.layout, seed=3)[0]
    sim = SimSource(layout=scene.layout, rig=rig, poses=[pose] * 9, seed=2, sim_options=scene.sim)
    rec = Recorder()
    run_loop(
        HalfOccluded(sim, 4),
        NullSink(),
        make_session(scene, adaptive=True),
        observer=rec,
        status_interval_s=0,
    )
    detail = [(d.state, d.reason) for d in rec.diags]
    # The session may hold for a frame while it moves its projected markers into the visible
    # half, but never blanks, and then stays fresh on the tags it still sees.
    assert len(rec.states) == 9 and "blank" not in rec.states[1:], detail
    assert rec.states[1:4] == ["fresh"] * 3 and rec.states[-3:] == ["fresh"] * 3, detail
    full, halved = rec.diags[3].tags_used, rec.diags[-1].tags_used
    assert 0 < halved < full
    assert_safe(rec)


def test_sudden_jump_is_unknown_until_confirmed(scene, frames):
    script = [("frame", f) for f in frames["a"]] + [("frame", f) for f in frames["b"]]
    res, rec, _ = loop(scene, script)
    assert rec.states[:3] == ["fresh"] * 3
    jumped = rec.diags[3]
    assert jumped.state == "blank" and jumped.projector_from_wall is None  # neither old nor new pose
    assert "jump" in jumped.reason
    assert rec.states[4:] == ["fresh", "fresh"]  # the next frame agrees: confirmed
    # the confirmed pose is B's, far from A's
    a_pose, b_pose = rec.diags[2].projector_from_wall, rec.diags[4].projector_from_wall
    assert np.abs(a_pose - b_pose).max() > 1e-3


def test_stage_exception_on_one_frame_is_logged_and_skipped(scene, frames, caplog):
    session = make_session(scene)
    real_step = session.step
    calls = {"n": 0}

    def flaky(image, t):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("detector blew up")
        return real_step(image, t)

    session.step = flaky  # type: ignore[method-assign]
    rec = Recorder()
    src = ScriptedSource([("frame", f) for f in frames["a"] * 2])
    with caplog.at_level(logging.WARNING, logger="mpar.worker"):
        res = run_loop(src, NullSink(), session, observer=rec, status_interval_s=0)
    assert res.frames == 6 and res.frames_skipped == 1
    assert rec.states == ["fresh", "fresh", "held", "fresh", "fresh", "fresh"], rec.states
    assert any("frame 2 skipped: RuntimeError: detector blew up" in r.getMessage() for r in caplog.records)


def test_output_client_gone_and_back(scene, frames):
    from mpar_addon.io.http import HttpSink

    sink = HttpSink(port=0)
    stop = threading.Event()
    script = [("frame", f) for f in frames["a"] * 400]
    box: dict[str, object] = {}

    def worker() -> None:
        box["res"] = loop(scene, script, sink=sink, stop=stop, handle_signals=False)

    th = threading.Thread(target=worker, daemon=True)
    th.start()

    def read_parts(n: int) -> int:
        s = socket.create_connection(("127.0.0.1", sink.port), timeout=5)
        s.sendall(f"GET /stream HTTP/1.1\r\nHost: 127.0.0.1:{sink.port}\r\n\r\n".encode())
        data = b""
        deadline = time.monotonic() + 10
        while data.count(b"X-Frame-Seq:") < n and time.monotonic() < deadline:
            data += s.recv(1 << 20)
        s.close()  # the client goes away mid-stream
        return data.count(b"X-Frame-Seq:")

    try:
        assert read_parts(3) >= 3
        deadline = time.monotonic() + 5  # the server notices the closed socket at its next send
        while sink.stats()["clients"] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert sink.stats()["clients"] == 0
        pushed = sink.stats()["pushed"]
        assert read_parts(3) >= 3  # and comes back
        assert sink.stats()["pushed"] > pushed and th.is_alive()
    finally:
        stop.set()
        th.join(10)
        sink.close()
    res, rec, _ = box["res"]
    assert not th.is_alive() and res.frames > 6 and sink.stats()["clients_served"] == 2


def test_quit_requested_by_the_output_stops_the_loop(scene, frames):
    class QuittingSink(NullSink):
        quit_requested = False  # a QuitSink (mpar_addon.io.sink_base): its output can ask to stop

        def push(self, frame, meta=None):
            ok = super().push(frame, meta)
            self.quit_requested = self._pushed >= 2
            return ok

    sink = QuittingSink()
    res, rec, _ = loop(scene, [("frame", f) for f in frames["a"] * 3], sink=sink)
    assert res.quit_requested and res.frames == 2


def test_status_line_and_camera_warnings(scene, frames):
    stream = io.StringIO()
    script = [("warn", "autofocus could not be turned off")] + [("frame", f) for f in frames["a"] * 3]
    rec = Recorder()
    res = run_loop(
        ScriptedSource(script), NullSink(), make_session(scene), observer=rec, status_interval_s=0.01,
        status_stream=stream,
    )  # fmt: skip
    text = stream.getvalue()
    assert "warning: scripted camera: autofocus could not be turned off" in text
    line = res.last_status
    for part in ("fresh", "fps", "rms", "tags", "markers", "held 0 blank 0", "null:", "lat "):
        assert part in line, line
    assert len(text.splitlines()) >= 2


def test_stale_frames_dropped_by_the_camera_are_counted_and_their_wait_measured(scene, frames):
    """The loop reports what the source dropped (a live camera keeps only the newest frame) and how
    long a frame waited before the session took it (capture -> push minus the session step)."""

    class StaleCamera(ScriptedSource):
        def __init__(self, script, age_s: float) -> None:
            super().__init__(script)
            self.age_s = age_s
            self.reads = 0

        def read(self, timeout_s=None):
            f = super().read(timeout_s)
            if f is None:
                return None
            self.reads += 1
            return Frame(f.image, time.monotonic() - self.age_s)  # captured age_s ago

        def stats(self) -> dict:
            return {"dropped": 2 * self.reads}  # as if two newer frames replaced each one read

    stream = io.StringIO()
    src = StaleCamera([("frame", f) for f in frames["a"] * 2], age_s=0.2)
    res = run_loop(src, NullSink(), make_session(scene), status_interval_s=0.01, status_stream=stream)
    assert res.frames == 6 and res.camera_dropped == 12
    assert "camera dropped 12" in res.last_status
    wait = sorted(res.wait_ms)
    assert len(wait) == 6 and 200.0 <= wait[3] < 400.0  # the frame's age, not the step
    fresh = run_loop(
        StaleCamera([("frame", f) for f in frames["a"]], age_s=0.0), NullSink(), make_session(scene),
        status_interval_s=0,
    )  # fmt: skip
    assert 0.0 <= sorted(fresh.wait_ms)[1] < 100.0


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGINT])
def test_signal_shuts_down_cleanly(tmp_path, sig):
    out = tmp_path / "frames"
    cmd = [sys.executable, str(ROOT / "run_projection.py"), "--frames", "2000", "--sink", str(out)]
    cmd += ["--status-interval", "0", "--summary-json", str(tmp_path / "s.json")]
    p = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        log_file = out / "frames.jsonl"
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            if log_file.is_file() and len(log_file.read_text().splitlines()) >= 2:
                break
            time.sleep(0.1)
        else:
            pytest.fail("the worker wrote no frames")
        p.send_signal(sig)
        stdout, stderr = p.communicate(timeout=60)
    finally:
        if p.poll() is None:
            p.kill()
            p.wait()
    assert p.returncode == 0, stderr
    assert "stopped by a signal" in stdout and "Traceback" not in stderr
    summary = json.loads((tmp_path / "s.json").read_text())
    assert summary["stopped_by_signal"] and summary["frames"] < 2000
    lines = [json.loads(x) for x in log_file.read_text().splitlines()]  # closed, every line whole
    assert lines and all((out / line["file"]).is_file() for line in lines)
    # the last frame pushed was flushed: no push is left unwritten (folder sink drops only when
    # a newer frame replaced one still waiting, never at the end)
    assert lines[-1]["seq"] == summary["frames"] - 1
    assert not list(out.glob(".*tmp*")) and not list(out.glob("*.tmp"))


def test_status_line_in_place_on_a_terminal():
    from mpar_addon.worker.status import StatusLine

    class Tty(io.StringIO):
        def isatty(self) -> bool:
            return True

    t = {"now": 0.0}
    out = Tty()
    s = StatusLine(
        1.0,
        out,
        lambda: {"kind": "null", "latency": {"fps": 30.0, "median_ms": 5.0, "p95_ms": 9.0}},
        clock=lambda: t["now"],
    )
    for _ in range(30):
        s.record("fresh", 0.2, 12, 8)
    t["now"] = 1.0
    line = s.tick()
    assert (
        line.startswith("fresh")
        and "30.0 fps" in line
        and "rms 0.20 px" in line
        and "lat 5.0 ms (p95 9.0)" in line
    )
    s.message("warning: x")
    s.record("held")
    t["now"] = 1.5
    assert s.tick() is None  # not yet: one line per interval
    t["now"] = 2.0
    assert "held 1 blank 0" in s.tick()
    s.close()
    text = out.getvalue()
    assert text.startswith("\rfresh") and "\r\x1b[Kwarning: x\n" in text and text.endswith("\n")
