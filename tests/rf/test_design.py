"""Tests of mpar_addon.rf.design: detections against the as-designed elements."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.rf.design import Comparison, DesignedElement, compare_with_design
from mpar_addon.rf.detections import Detection


def test_compare_with_design():
    det_ok = Detection("line", np.array([[0.0, 100.0], [400.0, 102.0]]), 30.0, 0.9, 10, 20)
    det_off = Detection("line", np.array([[200.0, 0.0], [200.0, 300.0]]), 50.0, 0.9, 10, 20)
    det_new = Detection("line", np.array([[0.0, 300.0], [300.0, 0.0]]), 40.0, 0.9, 10, 20)
    design = [
        DesignedElement("water", np.array([[-50.0, 100.0, -28.0], [500.0, 101.0, -28.0]]), guid="g1"),
        DesignedElement("heating", np.array([[240.0, -50.0], [240.0, 350.0]])),
        DesignedElement("gone", np.array([[0.0, 200.0], [400.0, 200.0]])),
        DesignedElement("elsewhere", np.array([[5000.0, 0.0], [5400.0, 0.0]])),
    ]
    scanned = lambda p: (p[:, 0] >= 0) & (p[:, 0] <= 400) & (p[:, 1] >= 0) & (p[:, 1] <= 300)  # noqa: E731
    out = {
        (c.detection.id if c.detection else None, c.element.name if c.element else None): c
        for c in compare_with_design([det_ok, det_off, det_new], design, scanned)
    }
    statuses = sorted((c.status, c.element.name if c.element else "-") for c in out.values())
    assert statuses == [
        ("agrees", "water"),
        ("missing", "gone"),
        ("not_scanned", "elsewhere"),
        ("offset", "heating"),
        ("unexpected", "-"),
    ]
    agree = next(c for c in out.values() if c.status == "agrees")
    assert agree.offset_mm < 3 and agree.depth_diff_mm == pytest.approx(2.0)
    offset = next(c for c in out.values() if c.status == "offset")
    assert offset.offset_mm == pytest.approx(40.0, abs=0.5) and math.isnan(offset.depth_diff_mm)
    assert isinstance(agree, Comparison) and agree.to_dict()["element_guid"] == "g1"


def test_disagreements_carry_what_an_issue_report_needs():
    pipe = Detection("line", np.array([[0.0, 0.0], [400.0, 0.0]]), 30.0, 0.9, 10, 20, radius_mm=8.0)
    stray = Detection("line", np.array([[0.0, 300.0], [300.0, 0.0]]), 40.0, 0.9, 10, 20)
    design = [
        DesignedElement("water", np.array([[0.0, 45.0, -38.0], [400.0, 45.0, -38.0]]), guid="0abcGUID"),
        DesignedElement("gone", np.array([[0.0, 200.0, -50.0], [400.0, 200.0, -50.0]]), guid="1defGUID"),
    ]
    by = {c.status: c for c in compare_with_design([pipe, stray], design)}
    assert sorted(by) == ["missing", "offset", "unexpected"] and all(c.is_disagreement for c in by.values())
    off, miss, new = by["offset"], by["missing"], by["unexpected"]
    assert off.element_guid == "0abcGUID" and off.depth_mm == pytest.approx(38.0)  # near surface + radius
    assert off.depth_diff_mm == pytest.approx(0.0) and off.offset_mm == pytest.approx(45.0)
    np.testing.assert_allclose(off.position_mm, [200.0, 0.0])
    assert miss.element_guid == "1defGUID" and miss.depth_mm == pytest.approx(50.0)
    np.testing.assert_allclose(miss.position_mm, [200.0, 200.0])
    assert new.element_guid is None and new.depth_mm == pytest.approx(40.0)
    d = miss.to_dict()
    assert d["position_mm"] == [200.0, 200.0] and d["depth_mm"] == 50.0 and d["element_guid"] == "1defGUID"
