"""The full tag search (mpar_addon.tag_detect): AprilTag 3's conventions at the boundary, its
lifetime, the cascade, bad input."""

import os
import subprocess
import sys
import textwrap

import cv2
import numpy as np
import pytest

from mpar_addon.errors import GeometryError
from mpar_addon.registration import Detections
from mpar_addon.sim.tag_scenes import LOOKS, Look, site_frame, tag_frame
from mpar_addon.tag_detect import (
    MAX_SIDE_PX,
    AprilTagBackend,
    CascadeDetector,
    apriltag_available,
    noise_sigma,
)

needs_apriltag = pytest.mark.skipif(not apriltag_available(), reason="pupil-apriltags is not installed")
CLEAN = Look(blur_px=0.6, noise=0.0, name="clean")
ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def _frame(seed=1, size=70, angle=25, look=CLEAN):
    return tag_frame(np.random.default_rng(seed), size, angle, look)


@needs_apriltag
def test_apriltag_corners_in_opencv_convention_and_order():
    # The binding's raw corners are +0.5 px (pixel centres at .5) and run the other way round
    # the tag; the backend returns OpenCV's pixels and corner order (TL, TR, BR, BL of the tag
    # image), within AprilTag's own accuracy (full resolution, noise-free).
    import pupil_apriltags

    f = _frame()
    backend = AprilTagBackend()
    try:
        ids, corners, ham, _ = backend.detect(f.gray, 1.0)
    finally:
        backend.close()
    truth = dict(zip(f.ids.tolist(), f.corners, strict=True))
    assert sorted(ids.tolist()) == sorted(truth) and np.all(ham == 0)
    err = np.stack([corners[k] - truth[int(i)] for k, i in enumerate(ids)])
    assert np.abs(err).max() < 0.6
    assert np.abs(err.reshape(-1, 2).mean(axis=0)).max() < 0.1  # no half-pixel bias left
    raw = pupil_apriltags.Detector(families="tag36h11", quad_decimate=1.0).detect(f.gray)
    r = raw[0]
    t = truth[r.tag_id]
    np.testing.assert_allclose(r.corners[[1, 0, 3, 2]] - t, 0.5, atol=0.6)  # what was converted
    assert np.abs(r.corners - t).max() > 3.0  # raw order differs from OpenCV's


@needs_apriltag
def test_cascade_refines_corners_to_a_small_fraction_of_a_pixel():
    f = _frame(seed=2)
    det = CascadeDetector()
    d = det.detect(f.gray)
    assert sorted(d.ids.tolist()) == sorted(f.ids.tolist())
    got = d.by_id()
    err = np.concatenate(
        [np.linalg.norm(got[int(i)] - c, axis=1) for i, c in zip(f.ids, f.corners, strict=True)]
    )
    assert np.median(err) < 0.08, err
    assert det.backend == "apriltag" and det.note == ""


@needs_apriltag
def test_expected_tags_missed_by_the_fast_pass_are_found_in_their_crops():
    rng = np.random.default_rng(4)
    f = tag_frame(rng, 18, 30, LOOKS["nominal"])  # too small for the half-resolution pass
    fast = CascadeDetector(lost_min_tags=0, near_budget=0.0).detect(f.gray)  # the fast pass alone
    hint = Detections(f.ids, f.corners + rng.uniform(-2, 2, f.corners.shape))
    det = CascadeDetector()
    d = det.detect(f.gray, expected=hint)
    assert len(fast) < len(f.ids) - 2
    assert set(d.ids.tolist()) == set(f.ids.tolist())
    assert det.stats.rois >= 1 and det.stats.roi_found == len(f.ids) - det.stats.fast
    assert not det.stats.full_thorough
    # without a hint, fewer tags than lost_min_tags from the fast pass -> one full-resolution pass
    det2 = CascadeDetector(lost_min_tags=len(f.ids))
    d2 = det2.detect(f.gray)
    assert det2.stats.full_thorough and set(d2.ids.tolist()) == set(f.ids.tolist())


@needs_apriltag
def test_two_tags_with_one_id_are_both_reported_and_one_found_twice_once():
    f = _frame(seed=6, size=60, angle=10)
    gray = f.gray.copy()
    # a copy of the first tag, 150 px to the right of the frame's tags (same id, other place)
    q = f.corners[0]
    x0, y0 = np.floor(q.min(axis=0) - 12).astype(int)
    x1, y1 = np.ceil(q.max(axis=0) + 12).astype(int)
    shift = int(f.corners[:, :, 0].max() - x0) + 40
    gray[y0:y1, x0 + shift : x1 + shift] = f.gray[y0:y1, x0:x1]
    det = CascadeDetector(everywhere=True)  # the fast pass and the whole frame both find them
    d = det.detect(gray)
    same = d.corners[d.ids == f.ids[0]]
    assert len(same) == 2
    np.testing.assert_allclose(np.sort(same[:, 0, 0]), np.sort([q[0, 0], q[0, 0] + shift]), atol=0.5)
    assert len(d) == len(f.ids) + 1


@needs_apriltag
def test_expected_tags_too_narrow_for_full_resolution_are_read_enlarged(monkeypatch):
    # 20 px tags turned 45 deg: about 14 px on their short side, under 2 px per cell
    import mpar_addon.tag_detect as td

    rng = np.random.default_rng(100)
    f = tag_frame(rng, 20, 45, LOOKS["nominal"])
    hint = Detections(f.ids, f.corners + rng.uniform(-1, 1, f.corners.shape))

    def within(d):
        got = d.by_id()
        return sum(
            1 for i, c in zip(f.ids, f.corners, strict=True) if i in got and np.abs(got[i] - c).max() < 1.0
        )

    det = CascadeDetector()
    enlarged = within(det.detect(f.gray, expected=hint))
    monkeypatch.setattr(td, "ENLARGE_BELOW_PX", 0.0)
    plain = within(det.detect(f.gray, expected=hint))
    assert enlarged == len(f.ids) and plain <= len(f.ids) - 2


def test_expected_hint_shape_is_checked():
    det = CascadeDetector(backend="aruco" if not apriltag_available() else "apriltag")
    f = _frame(seed=5, size=20)
    with pytest.raises(ValueError, match=r"expected corners must have shape \(N, 4, 2\)"):
        det.detect(f.gray, expected=Detections(np.array([1, 2]), np.zeros((2, 3, 2))))


def test_aruco_backend_finds_tags_and_reports_itself():
    f = _frame(seed=3, size=80, angle=10)
    det = CascadeDetector(backend="aruco")
    d = det.detect(f.gray)
    assert det.backend == "aruco"
    assert set(d.ids.tolist()) == set(f.ids.tolist())


def test_bad_backend_name():
    with pytest.raises(ValueError, match="backend must be"):
        CascadeDetector(backend="zbar")


@pytest.mark.parametrize(
    "frame, match",
    [
        (np.zeros((720, 1280), np.float32), "uint8"),
        (np.zeros((720, 1280, 3), np.uint8), r"\(H, W\) uint8"),
        (np.zeros((0, 1280), np.uint8), "non-empty"),
        ([[0, 1], [2, 3]], "list"),
        (np.zeros((10, MAX_SIDE_PX + 1), np.uint8), "larger than 8192"),
    ],
)
def test_wrong_frames_raise_one_clear_error(frame, match):
    with pytest.raises(GeometryError, match=match):
        CascadeDetector().detect(frame)


@pytest.mark.parametrize("shape", [(1, 1), (2, 2), (4, 4), (1, 500), (500, 3), (15, 15)])
def test_tiny_frames_give_no_tag_and_say_why(shape):
    # AprilTag's C code crashes on frames a few pixels wide: never handed one.
    det = CascadeDetector()
    img = np.random.default_rng(0).integers(0, 256, shape).astype(np.uint8)
    assert len(det.detect(img)) == 0
    assert "too small to hold a tag" in det.note


@pytest.mark.parametrize("value, word", [(0, "black"), (255, "white"), (128, "flat")])
def test_uniform_frames_give_no_tag_and_say_why(value, word):
    det = CascadeDetector()
    img = np.full((720, 1280), value, np.uint8)
    img[::7, ::5] = np.clip(value + 3, 0, 255)  # a little noise is still uniform
    assert len(det.detect(img)) == 0
    assert f"uniformly {word}" in det.note


def test_frames_full_of_other_families_give_no_tag():
    det = CascadeDetector()
    rng = np.random.default_rng(11)
    for kind in ("markers", "qr", "chessboard", "drawing", "brick", "concrete", "rebar"):
        for _ in range(6):
            gray = site_frame(rng, kind)
            d = det.detect(gray)
            assert len(d) == 0, (kind, d.ids)
            assert det.note  # says why nothing was found


def test_noise_estimate():
    rng = np.random.default_rng(0)
    for sigma in (0.0, 2.0, 8.0):
        img = np.clip(120 + rng.standard_normal((360, 640)) * sigma, 0, 255).round().astype(np.uint8)
        assert noise_sigma(img) == pytest.approx(sigma, abs=0.15 + 0.08 * sigma)


@needs_apriltag
def test_close_frees_detector_before_its_family_once():
    backend = AprilTagBackend()
    calls = []
    real = backend._det.libc

    class Spy:
        def __getattr__(self, name):
            fn = getattr(real, name)
            if name.endswith("_destroy"):

                def wrapped(*a):
                    calls.append(name)
                    return fn(*a)

                wrapped.restype = None
                return wrapped
            return fn

    backend._det.libc = Spy()
    det = backend._det
    backend.close()
    backend.close()
    assert calls == ["apriltag_detector_destroy", "tag36h11_destroy"]
    assert det.tag_detector_ptr is None  # the binding's own __del__ now frees nothing
    assert backend.closed
    with pytest.raises(GeometryError, match="closed"):
        backend.detect(np.zeros((64, 64), np.uint8), 2.0)


EXIT_SCRIPT = textwrap.dedent(
    """
    import gc, sys
    import numpy as np
    sys.path.insert(0, {root!r})
    from mpar_addon.sim.tag_scenes import tag_frame
    from mpar_addon import tag_detect
    f = tag_frame(np.random.default_rng(1), 40, 30)
    keep = tag_detect.CascadeDetector()          # alive at exit: closed by atexit
    assert len(keep.detect(f.gray)) == len(f.ids)
    for _ in range(5):                           # created and dropped: each frees itself
        d = tag_detect.CascadeDetector()
        d.detect(f.gray)
        del d
        gc.collect()
    other = tag_detect.CascadeDetector()
    other.close()                                # closed by hand, then again at exit
    cycle = [tag_detect.CascadeDetector()]
    cycle.append(cycle)                          # only the final collection would free it
    print("done")
    """
)


@needs_apriltag
def test_interpreter_exits_cleanly_with_detectors_alive(tmp_path):
    script = tmp_path / "exit_check.py"
    script.write_text(EXIT_SCRIPT.format(root=ROOT))
    env = dict(os.environ, MALLOC_CHECK_="3", MALLOC_PERTURB_="165", PYTHONFAULTHANDLER="1")
    for _ in range(2):
        r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, env=env, timeout=60)
        assert r.returncode == 0, r.stderr
        assert r.stdout.strip() == "done"
        assert r.stderr == ""
        assert "Segmentation fault" not in r.stdout + r.stderr


def test_site_frames_are_valid_frames():
    rng = np.random.default_rng(0)
    g = site_frame(rng, "brick")
    assert g.shape == (360, 640) and g.dtype == np.uint8 and int(g.max()) - int(g.min()) > 30
    with pytest.raises(ValueError, match="site texture kind"):
        site_frame(rng, "marble")
    # the rendered tags' corners are where aruco (which agrees with OpenCV) puts them
    f = _frame(seed=9, size=90, angle=0)
    corners, ids, _ = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    ).detectMarkers(f.gray)
    truth = dict(zip(f.ids.tolist(), f.corners, strict=True))
    for c, i in zip(corners, ids.reshape(-1), strict=True):
        assert np.abs(c.reshape(4, 2) - truth[int(i)]).max() < 1.5


def test_session_says_why_a_bad_frame_gave_nothing():
    from mpar_addon.session import ProjectionSession
    from mpar_addon.sim.rig import default_layout

    session = ProjectionSession(default_layout())
    for frame, why in (
        (np.zeros((720, 1280, 3), np.uint8), "uniformly black"),
        (np.full((720, 1280), 255, np.uint8), "uniformly white"),
        (np.zeros((8, 8), np.uint8), "too small to hold a tag"),
    ):
        r = session.step(frame, 0.0)
        assert r.diag.state == "blank" and why in r.diag.reason, r.diag.reason
    other = site_frame(np.random.default_rng(3), "markers", shape=(720, 1280))
    r = session.step(other, 0.1)
    assert r.diag.state == "blank" and r.diag.tags_used == 0
    assert "no tag36h11 tag" in r.diag.reason, r.diag.reason


def test_without_apriltag_aruco_steps_in_and_says_so(monkeypatch):
    from mpar_addon import tag_detect

    monkeypatch.setattr(tag_detect, "apriltag_available", lambda: False)
    with pytest.warns(
        RuntimeWarning, match="pupil-apriltags is not installed: tags are found by OpenCV's aruco"
    ):
        det = tag_detect.CascadeDetector()
    assert det.backend == "aruco"
    f = _frame(seed=6, size=60, angle=15)
    assert set(det.detect(f.gray).ids.tolist()) == set(f.ids.tolist())
