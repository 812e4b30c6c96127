"""mpar_addon.tags: the placement checks of a layout on one wall (overlaps, tags off the wall)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.errors import ConfigError
from mpar_addon.tags import (
    ON_WALL_TOLERANCE_MM,
    Tag,
    TagLayout,
    check_tags_on_wall,
    overlapping_pairs,
    quiet_zone_mm,
)

WALL = (0.0, 0.0, 4400.0, 2800.0)


def test_a_grid_fits_and_does_not_overlap():
    grid = TagLayout.grid(10, 6, 400.0, 120.0, (300.0, 300.0))
    assert overlapping_pairs(grid) == []
    check_tags_on_wall(grid, WALL)
    check_tags_on_wall(TagLayout([]), WALL)  # nothing to check
    check_tags_on_wall(grid)  # no wall: overlaps only


def test_a_second_grid_on_the_first_is_refused():
    first = TagLayout.grid(3, 2, 400.0, 120.0, (300.0, 300.0))
    second = TagLayout.grid(3, 2, 400.0, 120.0, (300.0, 300.0), first_id=6)
    both = TagLayout(first.tags + second.tags)
    assert overlapping_pairs(both) == [(i, i + 6) for i in range(6)]
    with pytest.raises(ConfigError, match=r"^tags 0 and 6 overlap .*\(and 5 more pairs\)$"):
        check_tags_on_wall(both, WALL)


def test_quiet_zone_is_the_limit():
    a = Tag(1, 80.0, (1000.0, 1000.0))
    assert quiet_zone_mm(a) == 10.0
    # b's black square starts exactly where a's quiet zone ends: fine; 1 mm closer: refused
    touching = Tag(2, 80.0, (1000.0 + 40.0 + 10.0 + 40.0, 1000.0))
    assert overlapping_pairs(TagLayout([a, touching])) == []
    closer = Tag(2, 80.0, (1000.0 + 89.0, 1000.0))
    assert overlapping_pairs(TagLayout([a, closer])) == [(1, 2)]
    # quiet zones may share paper: 100 mm apart (black squares 20 mm apart, zones 10 mm each)
    assert overlapping_pairs(TagLayout([a, Tag(3, 80.0, (1100.0, 1000.0))])) == []
    # a small tag inside a large one's square, and the big tag's margin decides for a small one
    assert overlapping_pairs(TagLayout([Tag(4, 400.0, (0.0, 0.0)), Tag(5, 20.0, (0.0, 0.0))])) == [(4, 5)]
    big = Tag(6, 400.0, (0.0, 0.0))  # quiet zone 50 mm
    small = Tag(7, 20.0, (200.0 + 30.0 + 10.0, 0.0))  # outside big's square, inside its zone
    assert overlapping_pairs(TagLayout([big, small])) == [(6, 7)]


def test_rotated_tags():
    a = Tag(1, 100.0, (0.0, 0.0), 45.0)
    # a's quiet zone, turned 45 degrees, reaches 62.5 * sqrt(2) = 88.4 mm above its centre
    tip = 62.5 * math.sqrt(2.0)
    assert overlapping_pairs(TagLayout([a, Tag(2, 100.0, (0.0, 50.0 + tip + 0.5))])) == []
    assert overlapping_pairs(TagLayout([a, Tag(2, 100.0, (0.0, 50.0 + tip - 2.0))])) == [(1, 2)]
    # beside the diamond's tip, where its bounding box would still reach: no overlap
    assert overlapping_pairs(TagLayout([a, Tag(3, 40.0, (70.0, 70.0))])) == []


def test_off_the_wall_is_refused_with_the_tolerance():
    half = 60.0
    inside = Tag(0, 120.0, (half, half))  # its corner on the wall's corner
    check_tags_on_wall(TagLayout([inside]), WALL)
    slightly = Tag(0, 120.0, (half - ON_WALL_TOLERANCE_MM + 0.1, half))
    check_tags_on_wall(TagLayout([slightly]), WALL)
    over = Tag(0, 120.0, (half - ON_WALL_TOLERANCE_MM - 0.1, half))
    with pytest.raises(
        ConfigError, match=r"^tag 0 at \(55, 60\) mm is 5 mm off the wall .*tolerance 5 mm\)$"
    ):
        check_tags_on_wall(TagLayout([over]), WALL)
    far = Tag(3, 120.0, (50_000.0, 1000.0))  # 50 m along the wall
    with pytest.raises(ConfigError, match=r"tag 3 at \(50000, 1000\) mm is 45660 mm off the wall"):
        check_tags_on_wall(TagLayout([far]), WALL)
    check_tags_on_wall(TagLayout([far]), WALL, tolerance_mm=50_000.0)
    rotated = Tag(4, 120.0, (2200.0, 2800.0 - 61.0), 45.0)  # square fits, the diamond's tip does not
    with pytest.raises(ConfigError, match="tag 4 .* 24 mm off the wall"):
        check_tags_on_wall(TagLayout([rotated]), WALL)


@pytest.mark.parametrize("bad", [math.nan, -1.0, math.inf])
def test_bad_tolerance(bad):
    with pytest.raises(ConfigError, match="tolerance_mm must be a finite number >= 0"):
        check_tags_on_wall(TagLayout([]), WALL, tolerance_mm=bad)


def test_degenerate_wall():
    with pytest.raises(ConfigError, match="has no area"):
        check_tags_on_wall(TagLayout([Tag(0, 10.0, (0.0, 0.0))]), (0.0, 0.0, 0.0, 100.0))


def test_many_tags_are_quick():
    import time

    grid = TagLayout.grid(20, 20, 150.0, 120.0)
    t0 = time.perf_counter()
    assert overlapping_pairs(grid) == []
    assert time.perf_counter() - t0 < 2.0
    assert len(overlapping_pairs(TagLayout.grid(40, 1, 100.0, 120.0))) == 39
    assert np.isfinite(grid.center_mm).all()
