"""Where RF sensor frames come from, and the interface of a live one.

Frames are :class:`mpar_addon.rf.sensor.SensorFrame` (``(H, W)`` float32 amplitude, optional
``(H, W)`` depth in mm, a timestamp in seconds).  They come from a simulated scanner
(:mod:`mpar_addon.rf.sim_scanner`, a whole sweep on the simulated rig in
:mod:`mpar_addon.rf.sim_sweep`), from recorded sweeps (:mod:`mpar_addon.rf.recording`), or from a
live scanner behind :class:`SensorSource` (:class:`mpar_addon.rf.walabot.WalabotAdapter`).
"""

from __future__ import annotations

from typing import Protocol, runtime_checkable

from .sensor import ScannerSpec, SensorFrame

__all__ = ["SensorSource"]


@runtime_checkable
class SensorSource(Protocol):
    """A live RF scanner: ``open()``, then ``read()`` per frame, ``close()`` at the end."""

    spec: ScannerSpec

    def open(self) -> None: ...

    def read(self) -> SensorFrame: ...

    def close(self) -> None: ...
