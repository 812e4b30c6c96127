"""Tests of mpar_addon.rf.sensor: scanner spec, sensor_from_image, tag pose, equation 5."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError, ScanError
from mpar_addon.geometry import apply_homography
from mpar_addon.rf.sensor import (
    ScannerSpec,
    ScannerTagDetector,
    camera3d_from_tag3d,
    image_from_sensor,
    rigid2d_fit,
    scan_geometry,
    sensor3d_from_tag3d,
    sensor_from_image,
    tag_object_points,
    validate_sensor_image,
)
from mpar_addon.rf.sim_scanner import render_scanner_view, wall3d_from_sensor3d_rigid
from mpar_addon.rig import Intrinsics, invert_rigid, look_at, plane_homography, rigid, rotation_xyz

CAM = Intrinsics.from_hfov(1280, 720, 75.0)


def _scene(distance=1400.0, angle=17.0, spec=None, lift_mm=0.0, tilt_deg=0.0):
    """Camera looking at the wall; scanner placed on it.  Returns truth and projected tag corners."""
    spec = spec or ScannerSpec()
    wall3d_from_cam3d = look_at([300.0, 200.0, distance], [250.0, 150.0, 0.0])
    cam3d_from_wall3d = invert_rigid(wall3d_from_cam3d)
    camera_from_wall = plane_homography(CAM, cam3d_from_wall3d)
    wall3d_from_sensor3d = rigid(rotation_xyz(tilt_deg, 0.0, angle), [280.0, 120.0, lift_mm])
    cam3d_from_tag3d = cam3d_from_wall3d @ wall3d_from_sensor3d @ sensor3d_from_tag3d(spec)
    corners = apply_homography(
        plane_homography(CAM, cam3d_from_tag3d), tag_object_points(spec.tag_size_mm)[:, :2]
    )
    return spec, camera_from_wall, wall3d_from_sensor3d, corners, cam3d_from_wall3d


def test_spec_defaults_and_round_trip():
    spec = ScannerSpec()
    assert spec.shape == (21, 21) and spec.image_size == (21, 21)
    assert spec.pixel_mm == pytest.approx((6.0, 6.0))
    again = ScannerSpec.from_dict(spec.to_dict())
    assert again == spec


@pytest.mark.parametrize(
    "kw",
    [
        {"image_size": (2, 21)},
        {"arena_x_mm": (10.0, -10.0)},
        {"thickness_mm": -1.0},
        {"tag_id": 545},  # reserved for projector markers
        {"tag_id": 999},
        {"tag_size_mm": 0.0},
    ],
)
def test_spec_rejects_bad_values(kw):
    with pytest.raises(ConfigError):
        ScannerSpec(**kw)


def test_spec_from_dict_errors():
    with pytest.raises(ConfigError, match="unknown"):
        ScannerSpec.from_dict({"bogus": 1})
    with pytest.raises(ConfigError):
        ScannerSpec.from_dict({"thickness_mm": "thick"})
    with pytest.raises(ConfigError):
        ScannerSpec.from_dict([1, 2])


def test_sensor_from_image_corners_and_inverse():
    spec = ScannerSpec(image_size=(21, 11), arena_x_mm=(-60, 60), arena_y_mm=(-30, 30))
    m = sensor_from_image(spec)
    px = np.array([[0, 0], [20, 0], [20, 10], [0, 10], [10, 5]], float)
    mm = apply_homography(m, px)
    np.testing.assert_allclose(mm, [[-60, 30], [60, 30], [60, -30], [-60, -30], [0, 0]], atol=1e-9)
    np.testing.assert_allclose(apply_homography(image_from_sensor(spec), mm), px, atol=1e-9)
    fp = spec.footprint_mm()
    np.testing.assert_allclose(fp[0], [-63, 33])  # half a pixel past the first sample


def test_validate_sensor_image():
    spec = ScannerSpec()
    assert validate_sensor_image(np.zeros((21, 21)), spec).dtype == np.float32
    with pytest.raises(ScanError, match=r"\(20, 21\)"):
        validate_sensor_image(np.zeros((20, 21)), spec)
    bad = np.zeros((21, 21))
    bad[3, 4] = np.nan
    with pytest.raises(ScanError, match="NaN"):
        validate_sensor_image(bad, spec)
    with pytest.raises(ScanError):
        validate_sensor_image("not an image", spec)


@pytest.mark.parametrize("method", ["ippe", "homography"])
def test_tag_pose_round_trip(method):
    rng = np.random.default_rng(3)
    obj = tag_object_points(88.0)
    for _ in range(10):
        pose = rigid(
            rotation_xyz(180 + rng.uniform(-30, 30), rng.uniform(-30, 30), rng.uniform(-90, 90)),
            [rng.uniform(-200, 200), rng.uniform(-100, 100), rng.uniform(600, 1500)],
        )
        corners = apply_homography(plane_homography(CAM, pose), obj[:, :2])
        est, rms = camera3d_from_tag3d(CAM, corners, 88.0, prefer_normal_camera3d=pose[:3, 2], method=method)
        assert rms < 1e-6
        np.testing.assert_allclose(est[:3, :3], pose[:3, :3], atol=1e-6)
        np.testing.assert_allclose(est[:3, 3], pose[:3, 3], atol=1e-3)


def test_tag_pose_bad_input():
    with pytest.raises(GeometryError):
        camera3d_from_tag3d(CAM, np.full((4, 2), np.nan), 88.0)
    with pytest.raises(GeometryError):
        camera3d_from_tag3d(CAM, np.zeros((3, 2)), 88.0)
    with pytest.raises(ConfigError):
        camera3d_from_tag3d(CAM, np.array([[0, 0], [10, 0], [10, 10], [0, 10.0]]), 88.0, method="magic")


def test_rigid2d_fit():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(6, 2)) * 40
    a = math.radians(33)
    r = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
    dst = 1.1 * src @ r.T + [5.0, -7.0]
    m, scale, _ = rigid2d_fit(src, dst)
    assert scale == pytest.approx(1.1)
    np.testing.assert_allclose(m[:2, :2], r, atol=1e-9)
    with pytest.raises(GeometryError):
        rigid2d_fit(np.zeros((4, 2)), np.zeros((4, 2)))


@pytest.mark.parametrize("method,tol_mm", [("on_wall", 0.6), ("free", 8.0)])
def test_scan_geometry_places_the_sensor(method, tol_mm):
    spec, camera_from_wall, wall3d_from_sensor3d, corners, _ = _scene()
    rng = np.random.default_rng(1)
    probe = np.array([[0.0, 0.0], [60.0, 60.0], [-60.0, 60.0]])
    truth = probe @ wall3d_from_sensor3d[:2, :2].T + wall3d_from_sensor3d[:2, 3]
    errs = []
    for _ in range(50):
        g = scan_geometry(CAM, spec, corners + rng.normal(0, 0.1, (4, 2)), camera_from_wall, method=method)
        errs.append(np.linalg.norm(apply_homography(g.wall_from_sensor, probe) - truth, axis=1).mean())
    assert np.mean(errs) < tol_mm
    exact = scan_geometry(CAM, spec, corners, camera_from_wall, method=method)
    np.testing.assert_allclose(apply_homography(exact.wall_from_sensor, probe), truth, atol=1e-6)


def test_on_wall_is_more_accurate_than_free_pose():
    spec, camera_from_wall, w3s, corners, _ = _scene(distance=2000.0)
    rng = np.random.default_rng(2)
    e = {"on_wall": [], "free": []}
    for _ in range(40):
        noisy = corners + rng.normal(0, 0.1, (4, 2))
        for m in e:
            g = scan_geometry(
                CAM,
                spec,
                noisy,
                camera_from_wall,
                method=m,
                gate_min_tag_px=1e9,
                max_tilt_deg=90,
                max_gap_mm=1e9,
            )
            e[m].append(np.linalg.norm(g.wall_from_sensor[:2, 2] - w3s[:2, 3]))
    assert np.mean(e["on_wall"]) * 3 < np.mean(e["free"])


def test_equation_5_chain():
    spec, camera_from_wall, w3s, corners, _ = _scene()
    projector_from_camera = np.array([[1.2, 0.05, 40.0], [-0.02, 1.15, -25.0], [1e-5, 2e-5, 1.0]])
    g = scan_geometry(CAM, spec, corners, camera_from_wall, projector_from_camera)
    expected = projector_from_camera @ g.camera_from_sensor @ sensor_from_image(spec)
    np.testing.assert_allclose(g.projector_from_image, expected / expected[2, 2], atol=1e-9)
    # the sensed image's centre pixel lands where the sensor's centre is seen, mapped to the projector
    cam_px = apply_homography(camera_from_wall, w3s[None, :2, 3])
    np.testing.assert_allclose(
        apply_homography(g.projector_from_image, np.array([[10.0, 10.0]])),
        apply_homography(projector_from_camera, cam_px),
        atol=1e-6,
    )
    assert g.projector_from_image[2, 2] == pytest.approx(1.0)


def test_scan_geometry_refuses_lifted_or_tilted_scanner():
    # lifted 40 mm: the tag appears too large at the tag plane
    spec, camera_from_wall, _, corners, _ = _scene(distance=800.0, lift_mm=120.0)
    with pytest.raises(ScanError, match="size|off the wall"):
        scan_geometry(CAM, spec, corners, camera_from_wall)
    # a near, large tag tilted 35 degrees: the free pose's gate sees it
    spec, camera_from_wall, _, corners, _ = _scene(distance=600.0, tilt_deg=35.0)
    with pytest.raises(ScanError):
        scan_geometry(CAM, spec, corners, camera_from_wall)
    with pytest.raises(GeometryError):
        scan_geometry(CAM, spec, np.full((4, 2), np.nan), camera_from_wall)
    with pytest.raises(ConfigError):
        scan_geometry(CAM, spec, corners, camera_from_wall, method="guess")


def test_tag_detector_on_rendered_view():
    spec, camera_from_wall, w3s, corners, cam3d_from_wall3d = _scene(distance=1600.0)
    frame = render_scanner_view(
        CAM, cam3d_from_wall3d @ wall3d_from_sensor3d_rigid(_rigid2(w3s)), spec, np.random.default_rng(0)
    )
    det = ScannerTagDetector(spec.tag_id)
    found = det.detect(frame)
    assert found is not None
    assert np.linalg.norm(found - corners, axis=1).max() < 0.2
    # tracked window, BGR input
    again = det.detect(np.dstack([frame] * 3))
    assert np.linalg.norm(again - corners, axis=1).max() < 0.2
    assert det.detect(np.full((720, 1280), 160, np.uint8)) is None
    other = ScannerTagDetector(531)
    assert other.detect(frame) is None
    with pytest.raises(ScanError):
        det.detect(np.zeros((720, 1280), np.float32))


def test_tag_detector_small_tag_upscaled_window():
    spec = ScannerSpec()
    _, _, w3s, corners, cam3d_from_wall3d = _scene(distance=2400.0, spec=spec)
    frame = render_scanner_view(
        CAM, cam3d_from_wall3d @ wall3d_from_sensor3d_rigid(_rigid2(w3s)), spec, np.random.default_rng(4)
    )
    det = ScannerTagDetector(spec.tag_id)
    det._last = corners.copy()  # as if tracked: the small tag is searched for in an enlarged window
    found = det.detect(frame)
    assert found is not None and np.linalg.norm(found - corners, axis=1).max() < 0.3


def _rigid2(w3s: np.ndarray) -> np.ndarray:
    m = np.eye(3)
    m[:2, :2] = w3s[:2, :2]
    m[:2, 2] = w3s[:2, 3]
    return m
