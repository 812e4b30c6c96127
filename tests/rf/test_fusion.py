"""Tests of mpar_addon.rf.fusion: the global wall map, the paper's two-frame fusion, persistence."""

from __future__ import annotations

import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError, ScanError
from mpar_addon.geometry import apply_homography
from mpar_addon.rf.fusion import (
    MapGeometry,
    TwoFrameFusion,
    WallMap,
    colorize,
    interframe_homography,
    sensor_window,
)

SHAPE = (21, 21)


def _placement(x_mm, y_mm, px_mm=6.0):
    """wall_from_image: a 21 x 21 image with 6 mm pixels centred on (x, y), upright."""
    return np.array([[px_mm, 0, x_mm - 10 * px_mm], [0, -px_mm, y_mm + 10 * px_mm], [0, 0, 1.0]])


def _map(rule="mean", s=2.0):
    return WallMap(MapGeometry((0.0, 0.0, 400.0, 300.0), s), rule)


def test_geometry_whole_pixels_and_transforms():
    g = MapGeometry((0.0, 0.0, 401.0, 300.0), 4.0)
    assert g.shape == (75, 101)
    assert g.rect_mm[2] == pytest.approx(404.0)
    np.testing.assert_allclose(apply_homography(g.wall_from_map, np.array([[0.0, 0.0]])), [[2.0, 298.0]])
    np.testing.assert_allclose(g.map_from_wall @ g.wall_from_map, np.eye(3), atol=1e-12)
    with pytest.raises(ConfigError):
        MapGeometry((0, 0, -1, 10), 1.0)
    with pytest.raises(ConfigError):
        MapGeometry((0, 0, 10, 10), 0.0)


def test_sensor_window():
    w = sensor_window(SHAPE, 0.35)
    assert w.shape == SHAPE and w.dtype == np.float32
    assert w[10, 10] == pytest.approx(1.0, abs=1e-3)
    assert w[0, 0] < 0.5 and w.min() >= 0.35


def test_constant_image_lands_where_placed():
    m = _map()
    assert m.observed_bbox() is None
    assert m.add(np.full(SHAPE, 2.0, np.float32), _placement(200, 150), np.ones(SHAPE, np.float32), None, 0.5)
    v, w = m.value(), m.weight()
    ij = np.round(
        apply_homography(m.geometry.map_from_wall, np.array([[200.0, 150.0], [150.0, 150.0], [20.0, 20.0]]))
    ).astype(int)
    assert v[ij[0, 1], ij[0, 0]] == pytest.approx(2.0, abs=1e-4)
    assert v[ij[1, 1], ij[1, 0]] == pytest.approx(2.0, abs=1e-4)
    assert w[ij[2, 1], ij[2, 0]] == 0 and v[ij[2, 1], ij[2, 0]] == 0
    x0, y0, x1, y1 = m.observed_bbox()
    assert (x1 - x0) * 2.0 == pytest.approx(126, abs=6)
    assert m.last_roi == m.observed_bbox() and m.n_frames == 1 and m.last_timestamp_s == 0.5
    assert not m.has_depth()


@pytest.mark.parametrize("rule,expected", [("mean", 2.0), ("max", 3.0), ("latest", 1.0)])
def test_rules(rule, expected):
    m = _map(rule)
    ones = np.ones(SHAPE, np.float32)
    for v in (3.0, 2.0, 1.0):
        m.add(np.full(SHAPE, v, np.float32), _placement(200, 150), ones)
    c = np.round(apply_homography(m.geometry.map_from_wall, np.array([[200.0, 150.0]]))).astype(int)[0]
    assert m.value()[c[1], c[0]] == pytest.approx(expected, abs=1e-4)


def test_mean_is_confidence_weighted():
    m = _map()
    m.add(np.full(SHAPE, 4.0, np.float32), _placement(200, 150), np.full(SHAPE, 3.0, np.float32))
    m.add(np.full(SHAPE, 0.0, np.float32), _placement(200, 150), np.full(SHAPE, 1.0, np.float32))
    c = np.round(apply_homography(m.geometry.map_from_wall, np.array([[200.0, 150.0]]))).astype(int)[0]
    assert m.value()[c[1], c[0]] == pytest.approx(3.0, abs=1e-4)


def test_depth_channel_is_response_weighted():
    m = _map()
    ones = np.ones(SHAPE, np.float32)
    m.add(np.full(SHAPE, 1.0, np.float32), _placement(200, 150), ones, np.full(SHAPE, 40.0, np.float32))
    m.add(np.full(SHAPE, 3.0, np.float32), _placement(200, 150), ones, np.full(SHAPE, 80.0, np.float32))
    c = np.round(apply_homography(m.geometry.map_from_wall, np.array([[200.0, 150.0]]))).astype(int)[0]
    assert m.depth_mm()[c[1], c[0]] == pytest.approx(70.0, abs=1e-3)
    assert np.isnan(m.depth_mm()[0, 0])


def test_outside_map_writes_nothing():
    m = _map()
    before = m.accumulators.copy()
    assert not m.add(np.ones(SHAPE, np.float32), _placement(5000, 5000), np.ones(SHAPE, np.float32))
    behind = np.array([[1.0, 0, 0], [0, 1.0, 0], [0, -1.0, -5.0]])  # w <= 0 over the image
    assert not m.add(np.ones(SHAPE, np.float32), behind, np.ones(SHAPE, np.float32))
    np.testing.assert_array_equal(m.accumulators, before)
    assert m.n_frames == 0
    with pytest.raises(ValueError):
        m.accumulators[0, 0, 0] = 1.0  # read-only view


def test_bad_rule():
    with pytest.raises(ConfigError):
        _map("median")


def test_save_load_round_trip(tmp_path):
    m = _map("max")
    rng = np.random.default_rng(0)
    m.add(
        rng.random(SHAPE).astype(np.float32),
        _placement(100, 100),
        np.ones(SHAPE, np.float32),
        rng.random(SHAPE).astype(np.float32) * 50,
        1.25,
    )
    path = m.save(tmp_path / "scan.rfmap.npz", {"note": "x"})
    back, extra = WallMap.load(path)
    np.testing.assert_array_equal(back.accumulators, m.accumulators)
    assert back.rule == "max" and back.geometry == m.geometry and extra == {"note": "x"}
    assert back.n_frames == 1 and back.last_timestamp_s == 1.25 and back.observed_bbox() == m.observed_bbox()
    assert not list(tmp_path.glob(".*.tmp*"))


def test_load_refuses_corrupt_maps(tmp_path):
    m = _map()
    m.add(np.ones(SHAPE, np.float32), _placement(100, 100), np.ones(SHAPE, np.float32))
    good = m.save(tmp_path / "good.npz")
    with pytest.raises(ScanError, match="not found"):
        WallMap.load(tmp_path / "nope.npz")
    (tmp_path / "trunc.npz").write_bytes(good.read_bytes()[:200])
    with pytest.raises(ScanError, match="corrupt"):
        WallMap.load(tmp_path / "trunc.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ScanError, match="corrupt"):
        WallMap.load(tmp_path / "text.npz")
    acc = m.accumulators.copy()
    acc[3, 3, 0] = np.nan
    import json

    meta = {"format": "mpar-rf-map", "version": 1, "geometry": m.geometry.to_dict(), "rule": "mean"}
    np.savez(tmp_path / "nan.npz", acc=acc, meta=np.array(json.dumps(meta)))
    with pytest.raises(ScanError, match="NaN"):
        WallMap.load(tmp_path / "nan.npz")
    np.savez(tmp_path / "shape.npz", acc=acc[:10], meta=np.array(json.dumps(meta)))
    with pytest.raises(ScanError, match="accumulators"):
        WallMap.load(tmp_path / "shape.npz")
    np.savez(tmp_path / "fmt.npz", acc=m.accumulators, meta=np.array(json.dumps({**meta, "format": "other"})))
    with pytest.raises(ScanError, match="not an"):
        WallMap.load(tmp_path / "fmt.npz")
    np.savez(tmp_path / "rule.npz", acc=m.accumulators, meta=np.array(json.dumps({**meta, "rule": "median"})))
    with pytest.raises(ScanError):
        WallMap.load(tmp_path / "rule.npz")
    neg = m.accumulators.copy()
    neg[0, 0, 1] = -1
    np.savez(tmp_path / "neg.npz", acc=neg, meta=np.array(json.dumps(meta)))
    with pytest.raises(ScanError, match="negative"):
        WallMap.load(tmp_path / "neg.npz")


def test_failed_save_keeps_previous_file(tmp_path, monkeypatch):
    m = _map()
    m.add(np.ones(SHAPE, np.float32), _placement(100, 100), np.ones(SHAPE, np.float32))
    path = m.save(tmp_path / "scan.npz")
    before = path.read_bytes()

    def boom(*a, **k):
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    m.add(np.ones(SHAPE, np.float32), _placement(200, 200), np.ones(SHAPE, np.float32))
    with pytest.raises(OSError):
        m.save(path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["scan.npz"]


def test_two_frame_identity_and_translation():
    f = TwoFrameFusion((400, 200), "mean", scale=1.0, margin=0.0)
    projector_from_image = np.array([[2.0, 0, 100.0], [0, 2.0, 50.0], [0, 0, 1.0]])
    f.add(np.full(SHAPE, 1.0, np.float32), projector_from_image, np.ones(SHAPE, np.float32))
    v0 = f.value().copy()
    f.advance(np.eye(3))
    np.testing.assert_allclose(f.value(), v0, atol=1e-5)
    f.advance(np.array([[1.0, 0, 30.0], [0, 1.0, -10.0], [0, 0, 1.0]]))
    ys, xs = np.nonzero(f.value() > 0.5)
    assert xs.min() == pytest.approx(130, abs=1) and ys.min() == pytest.approx(40, abs=1)
    assert f.n_advances == 2 and f.last_advance[0, 2] == pytest.approx(30.0)
    img = f.projector_image()
    assert img.shape == (200, 400, 3) and img.dtype == np.uint8


def test_two_frame_to_wall_map_and_seed():
    geom = MapGeometry((0.0, 0.0, 400.0, 300.0), 4.0)
    projector_from_wall = np.array([[3.0, 0.0, 10.0], [0.0, -3.0, 950.0], [0.0, 0.0, 1.0]])
    f = TwoFrameFusion((1920, 1080), "mean")
    f.add(
        np.full(SHAPE, 1.0, np.float32),
        projector_from_wall @ _placement(200, 150),
        np.ones(SHAPE, np.float32),
    )
    m = f.to_wall_map(geom, np.linalg.inv(projector_from_wall))
    c = np.round(apply_homography(geom.map_from_wall, np.array([[200.0, 150.0]]))).astype(int)[0]
    assert m.value()[c[1], c[0]] == pytest.approx(1.0, abs=0.05)
    g2 = TwoFrameFusion((1920, 1080), "mean")
    g2.seed_from_map(m, projector_from_wall)
    assert g2.value().max() == pytest.approx(1.0, abs=0.05)
    with pytest.raises(ConfigError):
        TwoFrameFusion((1920, 1080), "max").seed_from_map(m, projector_from_wall)


def test_interframe_homography():
    rng = np.random.default_rng(0)
    truth = np.array([[1.01, 0.02, 5.0], [-0.01, 0.99, -3.0], [1e-5, -2e-5, 1.0]])
    prev = {i: rng.uniform(0, 1000, (4, 2)) for i in range(5)}
    now = {i: apply_homography(truth, c) for i, c in prev.items()}
    now[99] = rng.uniform(0, 100, (4, 2))  # only in one frame: ignored
    np.testing.assert_allclose(interframe_homography(prev, now), truth, atol=1e-8)
    with pytest.raises(GeometryError):
        interframe_homography({0: prev[0]}, {0: now[0]})


def test_colorize():
    v = np.zeros((10, 10), np.float32)
    v[5, 5] = 1.0
    w = np.zeros_like(v)
    w[2:8, 2:8] = 1.0
    img = colorize(v, w)
    assert img.shape == (10, 10, 3) and img.dtype == np.uint8
    assert img[0, 0].sum() == 0 and img[5, 5].sum() > 0
    with pytest.raises(GeometryError):
        colorize(v, w[:5])


def test_add_to_maps_equals_one_add_per_map():
    from mpar_addon.rf.fusion import add_to_maps

    rng = np.random.default_rng(3)
    fine, coarse = (
        MapGeometry((-200.0, -150.0, 200.0, 150.0), 4.0),
        MapGeometry((-200.0, -150.0, 200.0, 150.0), 8.0),
    )
    for rule in ("mean", "max"):
        geoms = [fine, fine, coarse, fine, coarse]
        one = [WallMap(g, rule) for g in geoms]
        many = [WallMap(g, rule) for g in geoms]
        for t in range(6):
            a = rng.uniform(-0.5, 0.5)
            wall_from_image = np.array(
                [
                    [4 * np.cos(a), -4 * np.sin(a), rng.uniform(-120, 80)],
                    [4 * np.sin(a), 4 * np.cos(a), rng.uniform(-90, 50)],
                    [0, 0, 1],
                ]
            )
            imgs = rng.random((5, 21, 21)).astype(np.float32)
            depths = rng.uniform(10, 90, (5, 21, 21)).astype(np.float32)
            w = rng.uniform(0.2, 1.0, (21, 21)).astype(np.float32)
            oks = [m.add(imgs[k], wall_from_image, w, depths[k], float(t)) for k, m in enumerate(one)]
            assert add_to_maps(many, imgs, wall_from_image, w, depths, float(t)) == all(oks)
        for m1, m2 in zip(one, many, strict=True):
            assert np.array_equal(m1.accumulators, m2.accumulators)
            assert m1._grid.last_roi == m2._grid.last_roi and m1._grid.bbox == m2._grid.bbox
            assert m1.n_frames == m2.n_frames == 6 and m1.last_timestamp_s == m2.last_timestamp_s


def test_add_to_maps_refuses_images_not_one_per_map():
    from mpar_addon.rf.fusion import add_to_maps

    maps = [WallMap(MapGeometry((0.0, 0.0, 100.0, 100.0), 4.0)) for _ in range(2)]
    with pytest.raises(GeometryError, match=r"images \(3, 21, 21\) must be \(2, H, W\), one per map"):
        add_to_maps(maps, np.zeros((3, 21, 21), np.float32), np.eye(3), np.ones((21, 21), np.float32))
