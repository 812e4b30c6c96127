import cv2
import numpy as np
import pytest

from mpar_addon.errors import GeometryError
from mpar_addon.geometry import (
    apply_homography,
    chain,
    compose,
    estimate_homography,
    normalize_homography,
    reprojection_rms,
    to_cv_points,
)


def random_homography(rng):
    h = np.eye(3) + rng.normal(0, 0.05, (3, 3))
    h[2, :2] = rng.normal(0, 2e-4, 2)
    h[:2, 2] = rng.uniform(-200, 200, 2)
    return normalize_homography(h)


def test_smoke_identity():
    pts = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    h = estimate_homography(pts, pts)
    assert h.shape == (3, 3) and h.dtype == np.float64
    assert np.allclose(h, np.eye(3), atol=1e-12)


@pytest.mark.parametrize("seed", range(5))
def test_round_trip_against_ground_truth(seed):
    rng = np.random.default_rng(seed)
    dst_from_src = random_homography(rng)
    src = rng.uniform(0, 1000, (30, 2))
    dst = apply_homography(dst_from_src, src)
    est = estimate_homography(src, dst)
    assert est[2, 2] == pytest.approx(1.0)
    assert np.allclose(est, dst_from_src, rtol=1e-7, atol=1e-9)
    noisy = dst + rng.normal(0, 0.5, dst.shape)
    est = estimate_homography(src, noisy)
    # sigma 0.5 per coordinate: about 0.7 px per point, a little less after fitting 8 parameters
    assert 0.4 < reprojection_rms(est, src, noisy) < 0.8
    grid = rng.uniform(0, 1000, (50, 2))
    assert np.abs(apply_homography(est, grid) - apply_homography(dst_from_src, grid)).max() < 1.0


def test_agrees_with_opencv_find_homography():
    rng = np.random.default_rng(1)
    dst_from_src = random_homography(rng)
    src = rng.uniform(0, 1000, (40, 2))
    dst = apply_homography(dst_from_src, src) + rng.normal(0, 1.0, (40, 2))
    ours = estimate_homography(src, dst)
    theirs, _ = cv2.findHomography(to_cv_points(src), to_cv_points(dst), 0)
    grid = rng.uniform(0, 1000, (100, 2))
    assert np.abs(apply_homography(ours, grid) - apply_homography(theirs, grid)).max() < 0.05


def test_weights_downweight_an_outlier():
    rng = np.random.default_rng(2)
    dst_from_src = random_homography(rng)
    src = rng.uniform(0, 1000, (20, 2))
    dst = apply_homography(dst_from_src, src)
    dst[0] += 50
    w = np.ones(20)
    w[0] = 0
    assert np.allclose(estimate_homography(src, dst, w), dst_from_src, atol=1e-6)


@pytest.mark.parametrize(
    "src, msg",
    [
        (np.zeros((3, 2)), "at least 4"),
        (np.array([[0, 0], [1, 1], [2, 2], [3, 3.0]]), "collinear"),
        (np.array([[0, 0], [1, 0], [1, np.nan], [0, 1.0]]), "NaN"),
        (np.zeros((4, 3)), r"shape \(N, 2\)"),
    ],
)
def test_degenerate_input_raises(src, msg):
    dst = np.array([[0, 0], [1, 0], [1, 1], [0, 1.0]])
    if src.shape == (3, 2):
        dst = dst[:3]
    if src.shape[1] == 3:
        dst = np.zeros((4, 2))
    with pytest.raises(GeometryError, match=msg):
        estimate_homography(src, dst)


def test_singular_and_infinite_results_raise():
    with pytest.raises(GeometryError, match="singular"):
        normalize_homography(np.array([[1, 0, 0], [0, 0, 0], [0, 0, 1.0]]))
    with pytest.raises(GeometryError, match="infinity"):
        normalize_homography(np.array([[1, 0, 0], [0, 1, 0], [0, 0, 0.0]]))
    with pytest.raises(GeometryError, match="NaN"):
        normalize_homography(np.full((3, 3), np.nan))


def test_compose_is_equation_2_and_chain_checks_frames():
    rng = np.random.default_rng(3)
    camera_from_wall, projector_from_camera = random_homography(rng), random_homography(rng)
    pts = rng.uniform(0, 500, (10, 2))
    direct = apply_homography(projector_from_camera, apply_homography(camera_from_wall, pts))
    composed = compose(projector_from_camera, camera_from_wall)
    assert np.allclose(apply_homography(composed, pts), direct)
    name, m = chain(
        [("projector_from_camera", projector_from_camera), ("camera_from_wall", camera_from_wall)]
    )
    assert name == "projector_from_wall" and np.allclose(m, composed)
    with pytest.raises(GeometryError, match="chain breaks"):
        chain([("camera_from_wall", camera_from_wall), ("projector_from_camera", projector_from_camera)])
    with pytest.raises(GeometryError, match="dst_from_src"):
        chain([("H", camera_from_wall)])


def test_apply_maps_points_at_infinity_to_nan():
    h = np.array([[1, 0, 0], [0, 1, 0], [1, 0, 0.0]])
    out = apply_homography(h, np.array([[0.0, 5.0], [1.0, 1.0]]))
    assert np.isnan(out[0]).all() and np.allclose(out[1], [1, 1])
