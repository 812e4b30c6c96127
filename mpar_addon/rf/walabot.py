"""A live Walabot as an RF sensor source (:class:`mpar_addon.rf.sources.SensorSource`).

:class:`WalabotAdapter` drives the Walabot SDK's Python module ``WalabotAPI``, imported only when
the adapter is opened, so MPAR runs without it.  Frames are :class:`mpar_addon.rf.sensor.SensorFrame`
in the image convention of :mod:`mpar_addon.rf.sensor`.
"""

from __future__ import annotations

import importlib
import time

import numpy as np

from ..errors import ScanError
from .sensor import ScannerSpec, SensorFrame, reduce_raw_cube

__all__ = ["WalabotAdapter"]


def _import_walabot():
    try:
        return importlib.import_module("WalabotAPI")
    except ModuleNotFoundError:
        raise ScanError("Walabot SDK not installed (WalabotAPI module not found)") from None


class WalabotAdapter:
    """A Walabot in its short-range imaging profile as a :class:`SensorSource`.

    The SDK's ``WalabotAPI`` module is imported by :meth:`open` only, so MPAR imports and runs
    without it.  The arena is set from the spec (cartesian, cm): x and y from ``arena_x_mm`` /
    ``arena_y_mm`` at the spec's pixel spacing, z from ``depth_range_mm``.  Each :meth:`read`
    triggers a scan and takes the 3D raw image (0..255 per voxel), reduced by
    :func:`~mpar_addon.rf.sensor.reduce_raw_cube`: the amplitude image is its maximum over depth /
    255, the depth channel the depth of that maximum, and ``n_bands`` depth bands (each the max
    within the band / 255, and the depth of it) let the pipeline detect on depth slices.

    ``flip_x`` / ``flip_y`` adapt the device's axes to the image convention of
    :mod:`mpar_addon.rf.sensor` (seen from the room: column = x right, row 0 = y max) if a mount
    turns the device.
    """

    def __init__(
        self,
        spec: ScannerSpec | None = None,
        threshold: float = 15.0,
        calibration_timeout_s: float = 30.0,
        flip_x: bool = False,
        flip_y: bool = False,
        clock=time.monotonic,
        n_bands: int = 5,
    ):
        self.spec = spec or ScannerSpec(name="walabot")
        self.threshold = float(threshold)
        self.calibration_timeout_s = float(calibration_timeout_s)
        self.flip_x, self.flip_y = bool(flip_x), bool(flip_y)
        self.clock = clock
        self.n_bands = int(n_bands)
        self._wb = None

    def open(self) -> None:
        wb = _import_walabot()
        try:
            wb.Init()
            wb.SetSettingsFolder()
            wb.ConnectAny()
            wb.SetProfile(wb.PROF_SHORT_RANGE_IMAGING)
            dx, dy = self.spec.pixel_mm
            wb.SetArenaX(self.spec.arena_x_mm[0] / 10, self.spec.arena_x_mm[1] / 10, dx / 10)
            wb.SetArenaY(self.spec.arena_y_mm[0] / 10, self.spec.arena_y_mm[1] / 10, dy / 10)
            z0, z1 = self.spec.depth_range_mm
            wb.SetArenaZ(z0 / 10, z1 / 10, max(0.1, (z1 - z0) / 10 / 20))
            wb.SetThreshold(self.threshold)
            wb.SetDynamicImageFilter(wb.FILTER_TYPE_NONE)
            wb.Start()
            wb.StartCalibration()
            t0 = self.clock()
            while wb.GetStatus()[0] == wb.STATUS_CALIBRATING:
                if self.clock() - t0 > self.calibration_timeout_s:
                    raise ScanError(
                        f"Walabot calibration did not finish within {self.calibration_timeout_s:g} s"
                    )
                wb.Trigger()
        except ScanError:
            raise
        except Exception as e:  # the SDK raises ValueError / its own WalabotError
            raise ScanError(f"Walabot could not be started: {e}") from None
        self._wb = wb

    def read(self) -> SensorFrame:
        if self._wb is None:
            raise ScanError("Walabot adapter is not open")
        try:
            self._wb.Trigger()
            t = float(self.clock())
            raster, sx, sy, sz, _power = self._wb.GetRawImage()
        except Exception as e:
            raise ScanError(f"Walabot read failed: {e}") from None
        cube = np.asarray(raster, dtype=np.float32)  # [x][y][z]
        if cube.shape != (sx, sy, sz):
            raise ScanError(f"Walabot raw image has shape {cube.shape}, reported ({sx}, {sy}, {sz})")
        if (sx, sy) != self.spec.image_size:
            raise ScanError(
                f"Walabot raw image is {sx} x {sy}, the scanner spec expects {self.spec.image_size}"
            )
        f = reduce_raw_cube(cube, self.spec, self.n_bands, t)
        if self.flip_x or self.flip_y:
            ax = [a for a, on in ((-1, self.flip_x), (-2, self.flip_y)) if on]

            def flip(a):
                return None if a is None else np.ascontiguousarray(np.flip(a, axis=ax))

            f = SensorFrame(flip(f.image), t, flip(f.depth_mm), 1.0, flip(f.bands), flip(f.band_depth_mm))
        return f

    def close(self) -> None:
        wb, self._wb = self._wb, None
        if wb is not None:
            try:
                wb.Stop()
                wb.Disconnect()
            except Exception:  # closing a device that went away must not mask the first error
                pass

    def __enter__(self) -> WalabotAdapter:
        self.open()
        return self

    def __exit__(self, *exc) -> None:
        self.close()
