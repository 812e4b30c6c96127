"""Motion sources: the sanitising gate, CSV replay, the line protocol over UDP and a serial port."""

from __future__ import annotations

import math
import os
import socket
import subprocess
import sys
import time

import pytest

from mpar_addon.errors import SourceError
from mpar_addon.motion.sources import (
    CsvMotionSource,
    LineMotionSource,
    MotionSource,
    SampleGate,
    make_sample,
    open_motion_source,
    parse_line,
    write_csv,
)


class Clock:
    def __init__(self, now=0.0):
        self.now = now

    def __call__(self):
        return self.now


def wait_for(src, n, timeout_s=3.0):
    """Poll ``src`` until ``n`` samples came (bounded in time)."""
    got, end = [], time.monotonic() + timeout_s
    while len(got) < n and time.monotonic() < end:
        got += src.read_new()
        time.sleep(0.005)
    return got


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_gate_drops_and_counts_each_kind_of_bad_sample():
    clock = Clock()
    gate = SampleGate(clock, stall_s=0.1)
    samples = [
        make_sample(0.000, [0, 0, 0]),
        make_sample(0.005, [math.nan, 0, 0]),
        make_sample(0.005, [0, 0, 0], [0, math.inf, 0]),
        make_sample(0.010, [1, 2, 3]),
        make_sample(0.010, [1, 2, 3]),  # duplicate time
        make_sample(0.007, [1, 2, 3]),  # back in time
        make_sample(math.nan, [1, 2, 3]),
        make_sample(0.015, [1, 2, 3]),
    ]
    out = gate.filter(samples)
    assert [s.t_s for s in out] == [0.0, 0.010, 0.015]
    st = gate.stats()
    assert (st["accepted"], st["non_finite"], st["duplicate"], st["out_of_order"]) == (3, 3, 1, 1)
    assert st["dropped"] == 5 and not st["stalled"]
    clock.now = 0.2
    assert gate.stats()["stalled"]
    assert gate.filter([make_sample(0.3, [0, 0, 0])]) and not gate.stats()["stalled"]


def test_make_sample_checks_shapes():
    with pytest.raises(ValueError, match=r"\(3,\)"):
        make_sample(0.0, [1, 2])
    with pytest.raises(ValueError, match=r"accel_m_s2 must have shape \(3,\)"):
        make_sample(0.0, [1, 2, 3], [1])


def test_parse_line():
    t, g, a = parse_line("G 12.5 0.1 -0.2 0.3")
    assert t == 12.5 and g.tolist() == [0.1, -0.2, 0.3] and a is None
    t, g, a = parse_line("I,1.0,1,2,3,4,5,6")
    assert a.tolist() == [4, 5, 6]
    assert parse_line("# a comment") is None and parse_line("   ") is None
    for bad in ("G 1 2 3", "X 1 2 3 4", "G 1 a 2 3", "I 1 2 3 4 5 6"):
        with pytest.raises(ValueError, match="not a motion line|could not convert"):
            parse_line(bad)


def test_csv_replay_is_paced_by_the_clock_given(tmp_path):
    samples = [make_sample(i / 100, [i, 0, 0], [0, -9.8, 0]) for i in range(50)]
    path = tmp_path / "imu.csv"
    write_csv(path, samples)
    clock = Clock(-1.0)
    src = CsvMotionSource(path, clock=clock, time_shift_s=0.5)
    assert isinstance(src, MotionSource)
    assert src.read_new() == []
    clock.now = 0.5 + 0.095
    got = src.read_new()
    assert len(got) == 10 and got[0].t_s == pytest.approx(0.5) and got[-1].gyro_rad_s[0] == 9
    assert got[0].accel_m_s2.tolist() == [0, -9.8, 0]
    clock.now = 10.0
    assert len(src.read_new()) == 40 and src.ended
    assert src.stats()["accepted"] == 50


def test_csv_bad_rows_are_counted_not_raised(tmp_path):
    path = tmp_path / "imu.csv"
    path.write_text(
        "t_s,gx,gy,gz\n0.00,0,0,0\n0.01,nan,0,0\n0.02,1,2\nhello\n0.02,1,1,1\n0.02,1,1,1\n0.015,1,1,1\n0.03,1,1,1\n"
    )
    src = CsvMotionSource(path, clock=Clock(1.0))
    got = src.read_new()
    assert [s.t_s for s in got] == [0.0, 0.02, 0.03]
    st = src.stats()
    assert (st["malformed"], st["non_finite"], st["duplicate"], st["out_of_order"]) == (2, 1, 1, 1)


def test_csv_errors_are_one_line(tmp_path):
    with pytest.raises(SourceError, match="cannot read motion recording .*nope.csv"):
        CsvMotionSource(tmp_path / "nope.csv")
    (tmp_path / "empty.csv").write_text("t_s,gx,gy,gz\n")
    with pytest.raises(SourceError, match="holds no sample"):
        CsvMotionSource(tmp_path / "empty.csv")


def test_udp_line_protocol_on_loopback():
    port = free_udp_port()
    src = open_motion_source(f"udp://127.0.0.1:{port}", host_clock=True)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            t0 = time.monotonic()
            lines = [f"G {t0 + i * 0.002:.6f} 0.1 0.2 {i}" for i in range(20)]
            tx.sendto("\n".join(lines[:10]).encode(), ("127.0.0.1", port))  # several lines a datagram
            for line in lines[10:]:
                tx.sendto(line.encode(), ("127.0.0.1", port))
            tx.sendto(b"garbage here\n", ("127.0.0.1", port))
            tx.sendto(f"G {t0 + 0.010:.6f} 9 9 9".encode(), ("127.0.0.1", port))  # back in time
            tx.sendto(f"G {t0 + 0.100:.6f} nan 0 0".encode(), ("127.0.0.1", port))
            got = wait_for(src, 20)
            time.sleep(0.05)
            got += src.read_new()
        assert [s.gyro_rad_s[2] for s in got] == list(range(20))
        assert got[0].t_s == pytest.approx(t0)
        st = src.stats()
        assert (st["malformed"], st["out_of_order"], st["non_finite"]) == (1, 1, 1)
        time.sleep(0.15)
        assert src.stats()["stalled"]
    finally:
        src.close()


def test_udp_sender_clock_is_mapped_to_the_host_clock():
    port = free_udp_port()
    src = open_motion_source(f"udp://:{port}")  # default: the sender's own clock
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            for i in range(5):
                tx.sendto(f"I {1000.0 + i * 0.01:.3f} 0 0 0 0 -9.8 0".encode(), ("127.0.0.1", port))
                time.sleep(0.01)
            got = wait_for(src, 5)
        assert len(got) == 5
        now = time.monotonic()
        # mapped onto this host's clock: recent, a little before now, spaced as sent
        assert all(now - 1.0 < s.t_s <= now for s in got)
        assert got[1].t_s - got[0].t_s == pytest.approx(0.01, abs=1e-9)
        assert got[0].accel_m_s2.tolist() == [0, -9.8, 0]
    finally:
        src.close()


def test_udp_bounded_buffer_counts_overflow():
    port = free_udp_port()
    src = LineMotionSource("udp", ("127.0.0.1", port), host_clock=True, buffer=10)
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            tx.sendto("\n".join(f"G {i + 1}.0 0 0 0" for i in range(30)).encode(), ("127.0.0.1", port))
            end = time.monotonic() + 3.0
            while src.overflow < 20 and time.monotonic() < end:
                time.sleep(0.01)
        got = src.read_new()
        assert [s.t_s for s in got] == [float(i) for i in range(21, 31)]  # the newest kept
        assert src.stats()["overflow"] == 20
    finally:
        src.close()


def test_serial_through_a_pty_then_disconnect():
    master, slave = os.openpty()
    path = os.ttyname(slave)
    src = open_motion_source(f"serial:{path}:460800", host_clock=True)
    try:
        t0 = time.monotonic()
        data = "".join(f"G {t0 + i * 0.001:.6f} {i} 0 0\n" for i in range(30))
        os.write(master, data[:37].encode())  # a line split across reads
        time.sleep(0.02)
        os.write(master, data[37:].encode() + b"not a line\n")
        got = wait_for(src, 30)
        assert [int(s.gyro_rad_s[0]) for s in got] == list(range(30))
        assert src.stats()["malformed"] == 1 and not src.stats()["disconnected"]
        os.close(master)  # the adapter is unplugged
        os.close(slave)
        end = time.monotonic() + 3.0
        while not src.stats()["disconnected"] and time.monotonic() < end:
            time.sleep(0.01)
        assert src.read_new() == []  # never raises into the loop
        time.sleep(0.12)
        st = src.stats()
        assert st["disconnected"] and st["stalled"]
    finally:
        src.close()


def test_serial_errors_are_one_line(tmp_path):
    with pytest.raises(SourceError, match="cannot open serial port /dev/ttyNOPE"):
        open_motion_source("serial:/dev/ttyNOPE")
    f = tmp_path / "plain"
    f.write_text("x")
    with pytest.raises(SourceError, match="is not a terminal"):
        open_motion_source(f"serial:{f}")
    master, slave = os.openpty()
    try:
        with pytest.raises(SourceError, match="unsupported baud rate 12345"):
            open_motion_source(f"serial:{os.ttyname(slave)}:12345")
    finally:
        os.close(master)
        os.close(slave)


@pytest.mark.parametrize(
    "spec, message",
    [
        ("imu0", "unknown motion source 'imu0'; use udp://HOST:PORT"),
        ("tcp://1.2.3.4:5", "unknown motion source 'tcp://1.2.3.4:5'"),
        ("udp://127.0.0.1", "expected udp://HOST:PORT"),
        ("udp://127.0.0.1:99999", "expected udp://HOST:PORT"),
        ("serial:", "expected serial:DEVICE"),
        ("sim", "only with --source sim"),
    ],
)
def test_unknown_or_malformed_specs(spec, message):
    with pytest.raises(SourceError) as e:
        open_motion_source(spec)
    assert message in str(e.value) and "\n" not in str(e.value)


def test_udp_port_in_use_is_one_line():
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
        with pytest.raises(SourceError, match=f"cannot listen on udp://127.0.0.1:{port}"):
            open_motion_source(f"udp://127.0.0.1:{port}")


def test_cli_unknown_address_exits_2_with_one_line(root):
    r = subprocess.run(
        [sys.executable, "-m", "mpar_addon.motion.sources", "bogus:thing"],
        cwd=root, capture_output=True, text=True, timeout=60,
    )  # fmt: skip
    assert r.returncode == 2
    assert (
        r.stderr.strip()
        == "error: unknown motion source 'bogus:thing'; use udp://HOST:PORT, serial:DEVICE[:BAUD], a .csv recording, or sim"
    )
    assert "Traceback" not in r.stderr


def test_cli_reports_what_a_source_delivers(root, tmp_path):
    port = free_udp_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpar_addon.motion.sources", f"udp://127.0.0.1:{port}", "1.5"],
        cwd=root, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as tx:
            end = time.monotonic() + 30.0  # until it is done (it listens only once it started)
            i = 0
            while proc.poll() is None and time.monotonic() < end:
                tx.sendto(f"G {i * 0.01:.2f} 0.5 0 0".encode(), ("127.0.0.1", port))
                i += 1
                time.sleep(0.01)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == 0, err
    assert f"udp://127.0.0.1:{port}:" in out and "samples" in out and "last: t" in out
    assert "Traceback" not in err
