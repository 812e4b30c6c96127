"""The frame record shared by sources and the worker (kept apart so the simulator needs no I/O code)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Frame(NamedTuple):
    """One camera frame: BGR uint8 ``(H, W, 3)`` and its capture time in seconds."""

    image: np.ndarray
    timestamp_s: float
