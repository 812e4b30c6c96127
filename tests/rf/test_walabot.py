"""Tests of mpar_addon.rf.walabot: the Walabot adapter (a fake SDK), the live source interface."""

from __future__ import annotations

import sys
import types

import numpy as np
import pytest

from mpar_addon.errors import ScanError
from mpar_addon.rf.sensor import ScannerSpec
from mpar_addon.rf.sources import SensorSource
from mpar_addon.rf.walabot import WalabotAdapter

SPEC = ScannerSpec()


def test_walabot_missing_sdk(monkeypatch):
    monkeypatch.delitem(sys.modules, "WalabotAPI", raising=False)
    monkeypatch.setattr(sys, "path", [p for p in sys.path if "walabot" not in p.lower()])
    adapter = WalabotAdapter()
    assert isinstance(adapter, SensorSource)
    with pytest.raises(ScanError, match=r"^Walabot SDK not installed \(WalabotAPI module not found\)$"):
        adapter.open()
    with pytest.raises(ScanError, match="not open"):
        adapter.read()


def _fake_walabot(raster_xyz, calls):
    m = types.ModuleType("WalabotAPI")
    m.PROF_SHORT_RANGE_IMAGING, m.FILTER_TYPE_NONE, m.STATUS_CALIBRATING, m.STATUS_SCANNING = 0x10000, 0, 4, 3
    status = iter([(4, 10.0), (4, 80.0), (3, 0.0)])
    for name in (
        "Init",
        "SetSettingsFolder",
        "ConnectAny",
        "SetProfile",
        "SetThreshold",
        "SetDynamicImageFilter",
        "Start",
        "StartCalibration",
        "Trigger",
        "Stop",
        "Disconnect",
    ):
        setattr(m, name, lambda *a, _n=name: calls.append((_n, a)))
    for axis in "XYZ":
        setattr(m, f"SetArena{axis}", lambda *a, _n=f"SetArena{axis}": calls.append((_n, a)))
    m.GetStatus = lambda: next(status, (3, 0.0))
    sx, sy, sz = raster_xyz.shape
    m.GetRawImage = lambda: (raster_xyz.tolist(), sx, sy, sz, 1.0)
    return m


def test_walabot_adapter_with_fake_sdk(monkeypatch):
    cube = np.zeros((21, 21, 10), int)
    cube[3, 17, 6] = 255  # x index 3, y index 17 (near y max), depth index 6
    calls: list = []
    monkeypatch.setitem(sys.modules, "WalabotAPI", _fake_walabot(cube, calls))
    clock = iter(np.arange(0, 100, 0.5))
    with WalabotAdapter(clock=lambda: float(next(clock))) as w:
        f = w.read()
    names = [c[0] for c in calls]
    assert names[:4] == ["Init", "SetSettingsFolder", "ConnectAny", "SetProfile"] and names[-2:] == [
        "Stop",
        "Disconnect",
    ]
    arena_x = dict(calls)["SetArenaX"]
    assert arena_x == pytest.approx((-6.0, 6.0, 0.6))  # cm
    assert f.image.shape == (21, 21) and f.image.max() == pytest.approx(1.0)
    row, col = np.unravel_index(np.argmax(f.image), f.image.shape)
    assert (row, col) == (20 - 17, 3)  # rows run from y max down
    z0, z1 = SPEC.depth_range_mm
    assert f.depth_mm[row, col] == pytest.approx(z0 + 6 * (z1 - z0) / 9)


def test_walabot_adapter_wrong_size(monkeypatch):
    calls: list = []
    monkeypatch.setitem(sys.modules, "WalabotAPI", _fake_walabot(np.zeros((15, 21, 4), int), calls))
    w = WalabotAdapter()
    w.open()
    with pytest.raises(ScanError, match="15 x 21"):
        w.read()
    w.close()
