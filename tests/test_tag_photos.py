"""The full tag search on real photographs (AprilTag 3's test photographs, tests/data/apriltag_photos):
sunlit marker cubes, 47 tags 17-60 px across, many oblique, narrow quiet zones."""

import numpy as np
import pytest

from mpar_addon.registration import TagDetector
from mpar_addon.tag_detect import CascadeDetector, apriltag_available
from tests.tag_photos import load_photos, score

needs_apriltag = pytest.mark.skipif(not apriltag_available(), reason="pupil-apriltags is not installed")


@pytest.fixture(scope="module")
def photos():
    return load_photos()


def _run(det, photos):
    found, dist, unlisted = 0, [], 0
    for p in photos:
        f, d, u = score(p, det.detect(p.gray))
        found += int(f.sum())
        dist += list(d[f])
        unlisted += u
    return found, np.array(dist), unlisted


def test_the_photographs_and_their_lists_load(photos):
    assert [len(p.ids) for p in photos] == [12, 25, 10]
    for p in photos:
        assert p.gray.shape == (533, 799) and p.gray.dtype == np.uint8
        inside = (
            (p.corners >= 0).all() and (p.corners[..., 0] < 799).all() and (p.corners[..., 1] < 533).all()
        )
        assert inside


@needs_apriltag
def test_whole_frame_search_finds_what_apriltag_3_finds(photos):
    det = CascadeDetector(everywhere=True)
    found, dist, unlisted = _run(det, photos)
    det.close()
    # AprilTag 3 alone at full resolution finds 45 of 47 here (bench/bench_tag_photos.py)
    assert found >= 42
    assert unlisted <= 3
    assert np.median(dist) < 1.0


@needs_apriltag
def test_cascade_without_a_hint_reads_the_small_faces_next_to_the_large_ones(photos):
    det = CascadeDetector()
    found, _, unlisted = _run(det, photos)
    fast_only = CascadeDetector(lost_min_tags=0, near_budget=0.0)
    found_fast, _, _ = _run(fast_only, photos)
    det.close()
    fast_only.close()
    assert found >= 38 and found >= found_fast + 4
    assert unlisted <= 2


@needs_apriltag
def test_edge_fit_does_not_slide_to_the_cube_edge_past_a_narrow_quiet_zone(photos):
    # On these cubes the white margin round each tag is about one cell, and past it lies the
    # cube's edge: a refined corner that slid there is 2-3 px from the reference.
    det = CascadeDetector(everywhere=True)
    worst = []
    for p in photos:
        d = det.detect(p.gray)
        f, dist, _ = score(p, d)
        worst += list(dist[f])
    det.close()
    assert np.percentile(worst, 90) < 1.3


def test_aruco_finds_fewer(photos):
    # what MPAR's aruco path finds on the same photographs: the reason for AprilTag 3
    found, _, _ = _run(TagDetector(refine="edges"), photos)
    assert 15 <= found <= 30
