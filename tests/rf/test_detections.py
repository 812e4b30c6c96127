"""Tests of mpar_addon.rf.detections: the detection record and the polyline helpers."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.errors import GeometryError
from mpar_addon.rf.design import DesignedElement
from mpar_addon.rf.detections import Detection, polyline_distance, sample_segment


def test_detection_dict_round_trip():
    d = Detection("line", np.array([[0.0, 0.0], [100.0, 10.0]]), 42.5, 0.8, 9.0, 20.0, "sensor", "L1", 8.0)
    back = Detection.from_dict(d.to_dict())
    np.testing.assert_allclose(back.points_mm, d.points_mm)
    assert (back.depth_mm, back.confidence, back.id, back.radius_mm) == (42.5, 0.8, "L1", 8.0)
    p = Detection("point", np.array([[5.0, 6.0]]), float("nan"), 0.5, 7.0, 15.0, "none", "P1")
    assert p.to_dict()["depth_mm"] is None and math.isnan(Detection.from_dict(p.to_dict()).depth_mm)
    assert p.length_mm == 0.0 and np.all(p.direction == 0)


def test_geometry_helpers():
    s = sample_segment(np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]]), 2.0)
    assert len(s) == 11 and np.allclose(s[-1], [10, 10])
    d = polyline_distance(
        np.array([[5.0, 3.0], [-4.0, 0.0], [12.0, 5.0]]), np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0]])
    )
    np.testing.assert_allclose(d, [3.0, 4.0, 2.0])
    with pytest.raises(GeometryError):
        DesignedElement("x", np.zeros((0, 2)))
