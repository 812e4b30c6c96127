"""Sinks: null, folder, tee, open_sink, the worker's signal shutdown (the base they share: test_sink_base.py)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from mpar_addon.errors import SinkError
from mpar_addon.io.sink_base import Sink
from mpar_addon.io.sinks import FolderSink, NullSink, TeeSink, format_stats, open_sink

REPO = Path(__file__).resolve().parents[2]


def _frame(value: int = 0, size: tuple[int, int] = (64, 48)) -> np.ndarray:
    return np.full((size[1], size[0], 3), value % 256, np.uint8)


def test_null_sink() -> None:
    sink = NullSink()
    assert isinstance(sink, Sink)
    assert sink.push(_frame(), {"t_capture_s": time.monotonic() - 0.01})
    assert not sink.push(np.zeros((4, 4), np.uint8))
    st = sink.stats()
    assert st["pushed"] == 1 and st["latency"]["median_ms"] >= 10
    sink.close()
    assert not sink.push(_frame())


def test_folder_sink_writes_numbered_frames_atomically(tmp_path: Path) -> None:
    out = tmp_path / "frames"
    sink = FolderSink(out)
    for i in range(30):
        sink.push(
            _frame(i * 8, (320, 240)), {"t_capture_s": time.monotonic(), "state": "fresh", "H": np.eye(3)}
        )
    sink.close()
    files = sorted(out.glob("frame_*.png"))
    st = sink.stats()
    assert len(files) == st["output"] and st["output"] + st["dropped"] == 30
    assert (out / "frame_000030.png").exists()  # the last one is flushed on close
    img = cv2.imread(str(out / "frame_000030.png"))
    assert img.shape == (240, 320, 3) and int(img[0, 0, 0]) == (29 * 8) % 256
    assert not list(out.glob(".*tmp*"))
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    assert len(lines) == len(files)
    assert lines[-1]["file"] == "frame_000030.png" and lines[-1]["state"] == "fresh"
    assert "H" not in lines[-1]  # non-JSON meta is left out
    assert lines[-1]["t_written_s"] >= lines[-1]["t_capture_s"]


def test_folder_sink_jpg_and_every_frame(tmp_path: Path) -> None:
    sink = FolderSink(tmp_path, ext="jpg", jpeg_quality=80, drop=False, log_meta=False)
    for i in range(5):
        sink.push(_frame(40 * i), {"seq": 100 + i})
    sink.close()
    assert sorted(p.name for p in tmp_path.iterdir()) == [f"frame_{100 + i:06d}.jpg" for i in range(5)]


def test_folder_sink_errors(tmp_path: Path) -> None:
    blocker = tmp_path / "file"
    blocker.write_text("x")
    with pytest.raises(SinkError, match="cannot create"):
        FolderSink(blocker / "sub")
    with pytest.raises(SinkError, match="not a folder"):
        FolderSink(blocker)
    with pytest.raises(SinkError, match="unsupported image type"):
        FolderSink(tmp_path / "x", ext=".gif")


def test_open_sink_specs(tmp_path: Path) -> None:
    assert isinstance(open_sink("null"), NullSink)
    s = open_sink(str(tmp_path / "a"), ext=".jpg", jpeg_quality=70, max_clients=3)
    assert isinstance(s, FolderSink) and s._ext == ".jpg"
    s.close()
    s = open_sink("folder:" + str(tmp_path / "b"))
    assert isinstance(s, FolderSink) and s.folder == tmp_path / "b"
    s.close()
    tee = open_sink("null+folder:" + str(tmp_path / "c"))
    assert isinstance(tee, TeeSink) and len(tee.sinks) == 2
    assert tee.push(_frame())
    tee.close()
    http = open_sink("http:0", jpeg_quality=60, ext=".png")
    try:
        assert http.kind == "http" and http.port > 0 and http.host == "127.0.0.1"
    finally:
        http.close()
    http = open_sink("http://127.0.0.1:0")
    assert http.mode == "vector" and http.max_fps == 60.0  # the defaults
    http.close()
    for spec, opts, mode in [
        ("http:mjpeg", {"port": 0}, "mjpeg"),
        ("http:0:mjpeg", {}, "mjpeg"),
        ("http:vector:0", {"mode": "mjpeg"}, "vector"),  # the spec wins over the option
        ("http:0", {"mode": "mjpeg", "max_fps": 30}, "mjpeg"),
    ]:
        http = open_sink(spec, **opts)
        try:
            assert http.mode == mode and http.port > 0, spec
        finally:
            http.close()
    for bad, pattern in [
        ("gopher://x", "unknown sink"),
        ("http:abc", "not a number"),
        ("http:0:0", "use http"),
        ("http:mjpegx", "not a number"),
        ("", "empty sink"),
    ]:
        with pytest.raises(SinkError, match=pattern):
            open_sink(bad)


def test_format_stats() -> None:
    sink = NullSink()
    for _ in range(3):
        sink.push(_frame(), {"t_capture_s": time.monotonic() - 0.004})
    text = format_stats(sink.stats())
    assert text.startswith("null:") and "lat " in text and "dropped 0" in text
    assert format_stats(TeeSink([sink, NullSink()]).stats()).count("null:") == 2


_SIGNAL_SCRIPT = textwrap.dedent(
    """
    import signal, sys, time, json
    import numpy as np
    sys.path.insert(0, sys.argv[2])
    from mpar_addon.io.sinks import FolderSink
    from mpar_addon.io.http import HttpSink

    stop = []
    # as the worker does (run_projection.run_loop): a signal sets a flag the loop checks.  An
    # asynchronous KeyboardInterrupt can land between a lock's acquire and its `with` block and
    # leave it held (a CPython limitation), which once hung this test's close() on a loaded
    # machine; the worker never lets SIGINT raise in the middle of a push.
    signal.signal(signal.SIGTERM if sys.argv[3] == "term" else signal.SIGINT, lambda *a: stop.append(1))
    folder = FolderSink(sys.argv[1])
    http = HttpSink(port=0)
    print(json.dumps({"port": http.port}), flush=True)
    i = 0
    try:
        with folder, http:
            while not stop:
                i += 1
                f = np.full((270, 480, 3), i % 256, np.uint8)
                folder.push(f, {"seq": i, "t_capture_s": time.monotonic()})
                http.push(f, {"seq": i})
                time.sleep(0.005)
            folder.push(np.full((270, 480, 3), 255, np.uint8), {"seq": i + 1, "last": True})
    except KeyboardInterrupt:
        pass
    print(json.dumps({"last": i}), flush=True)
    """
)


@pytest.mark.parametrize("how", ["term", "int"])
def test_signal_shutdown_flushes_and_closes(tmp_path: Path, how: str) -> None:
    script = tmp_path / "loop.py"
    script.write_text(_SIGNAL_SCRIPT)
    out = tmp_path / "frames"
    proc = subprocess.Popen(
        [sys.executable, str(script), str(out), str(REPO), how],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        port = json.loads(proc.stdout.readline())["port"]
        deadline = time.monotonic() + 10
        while len(list(out.glob("frame_*.png"))) < 3 and time.monotonic() < deadline:
            time.sleep(0.05)
        proc.send_signal(signal.SIGTERM if how == "term" else signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=20)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, stderr
    assert "Traceback" not in stderr
    last = json.loads(stdout.strip().splitlines()[-1])["last"]
    lines = [json.loads(x) for x in (out / "frames.jsonl").read_text().splitlines()]
    final = lines[-1]
    if how == "term":  # the loop's own last frame was written, after the signal
        assert final.get("last") is True and final["seq"] == last + 1
    else:  # KeyboardInterrupt mid-loop: the newest pushed frame was still flushed
        assert final["seq"] >= last - 1
    img = cv2.imread(str(out / final["file"]))
    assert img is not None and img.shape == (270, 480, 3)
    assert not list(out.glob(".*tmp*"))
    # the server is gone and its port is free again
    import socket

    with socket.socket() as s:
        s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        s.bind(("127.0.0.1", port))


@pytest.mark.skipif(os.name != "posix", reason="signals")
def test_http_mode_from_the_site_file_and_the_command_line(tmp_path: Path) -> None:
    import json

    from mpar_addon.errors import ConfigError
    from mpar_addon.worker.site_config import resolve_settings, site_config_from_dict

    cfg = site_config_from_dict({"http": {"mode": "mjpeg", "max_fps": 30}})
    http = open_sink("http:0", **cfg.sink_options())
    try:
        assert (http.mode, http.max_fps) == ("mjpeg", 30.0)
    finally:
        http.close()
    for bad, pattern in [
        ({"mode": "h264"}, "mode must be"),
        ({"max_fps": -5}, "max_fps must be"),
        ({"mode": 1}, "mode"),
    ]:
        with pytest.raises(ConfigError, match=pattern):
            site_config_from_dict({"http": bad})
    site = tmp_path / "site.json"
    site.write_text(json.dumps({"http": {"mode": "mjpeg"}}))
    s = resolve_settings({"config": str(site)})
    assert s.sink_options["mode"] == "mjpeg"
    s = resolve_settings({"config": str(site), "http_mode": "vector"})
    assert s.sink_options["mode"] == "vector"  # the command line wins
    assert "mode" not in resolve_settings({}).sink_options


@pytest.mark.parametrize("spec", ["htpp", "widow:1", "bogus:thing", "nul", "https"])
def test_a_mistyped_sink_is_refused_not_made_a_folder(tmp_path, monkeypatch, spec) -> None:
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SinkError, match="unknown sink"):
        open_sink(spec)
    assert not any(tmp_path.iterdir())  # no folder of frames made
    s = open_sink(f"folder:{spec}")  # what to write when a folder of that name is meant
    s.close()


def test_folder_sink_counts_every_frame_it_could_not_write(tmp_path: Path) -> None:
    out = tmp_path / "frames"
    sink = FolderSink(out, drop=False)
    frame = np.zeros((24, 32, 3), np.uint8)
    for k in range(3):
        assert sink.push(frame, {"seq": k})
    sink._wait_idle(5.0)
    out.rename(tmp_path / "moved")
    out.write_text("the folder is gone")  # a real failure: the kernel refuses every later write
    for k in range(3, 8):
        sink.push(frame, {"seq": k})
    sink.close()
    st = sink.stats()
    assert st["write_failed"] == 5 and st["lost_frames"] == [3, 4, 5, 6, 7] and st["output"] == 3
    assert st["write_error"] and st["errors"] == 5
    lines = [json.loads(x) for x in (tmp_path / "moved" / "frames.jsonl").read_text().splitlines()]
    assert [x["seq"] for x in lines if "error" in x] == [3, 4, 5, 6, 7]


def test_folder_sink_never_mixes_two_runs(tmp_path: Path) -> None:
    frame = np.zeros((24, 32, 3), np.uint8)
    with FolderSink(tmp_path / "f", drop=False) as a:
        for k in range(4):
            a.push(frame, {"seq": k})
    with FolderSink(tmp_path / "f", drop=False) as b:
        b.push(frame, {"seq": 0})
    assert b.folder == tmp_path / "f-2" and b.stats()["folder"] == str(tmp_path / "f-2")
    assert len(list((tmp_path / "f").glob("frame_*"))) == 4 and len(list(b.folder.glob("frame_*"))) == 1
    (tmp_path / "other").mkdir()
    (tmp_path / "other" / "notes.txt").write_text("unrelated")
    with FolderSink(tmp_path / "other") as c:  # a folder of other things is used as it is
        assert c.folder == tmp_path / "other"
