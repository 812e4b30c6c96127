import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError
from mpar_addon.geometry import apply_homography
from mpar_addon.projector_markers import MarkerTiles
from mpar_addon.registration import Detections, TagDetector
from mpar_addon.session import to_gray
from mpar_addon.sim.rig import SimRig, default_layout, random_pose
from mpar_addon.tags import PROJECTOR_ID_RANGE


def test_tiles_ids_and_template():
    m = MarkerTiles((1920, 1080))
    ids = [t.id for t in m.tiles]
    assert len(set(ids)) == len(ids) and all(i in PROJECTOR_ID_RANGE for i in ids)
    assert 4 <= len(m.tiles) <= m.max_active
    tpl = m.template
    assert tpl.shape == (1080, 1920, 3) and tpl.dtype == np.uint8 and not tpl.flags.writeable
    # corner convention: a black square over pixels x0..x0+n-1 has its edge at x0 - 0.5
    t = m.tiles[0]
    assert np.allclose(t.corners_px()[0], [t.x0 - 0.5, t.y0 - 0.5])
    assert tpl[t.y0, t.x0].max() == 0 and tpl[t.y0 - 1, t.x0 - 1].min() == 255


def test_bad_sizes():
    with pytest.raises(ConfigError):
        MarkerTiles((32, 32))
    with pytest.raises(ConfigError, match="mode"):
        MarkerTiles((1920, 1080), mode="flash")
    with pytest.raises(GeometryError, match="no projected marker"):
        MarkerTiles((1920, 1080)).estimate_camera_from_projector(Detections.empty())
    with pytest.raises(ConfigError, match="do not fit"):
        MarkerTiles((200, 200), cell_px=14)


def test_select_moves_tiles_off_printed_tags_and_keeps_corners():
    layout = default_layout()
    sim = SimRig(layout)
    rng = np.random.default_rng(5)
    m = MarkerTiles((1920, 1080))
    for _ in range(8):
        pose = random_pose(rng, layout, sim.rig)
        pfw = sim.truth(pose).projector_from_wall
        m.select(pfw, layout)
        for tag in layout.tags:
            p = apply_homography(pfw, tag.corners_mm())
            for x0, y0, x1, y1 in m.tile_boxes():
                assert not (
                    p[:, 0].max() > x0 and p[:, 0].min() < x1 and p[:, 1].max() > y0 and p[:, 1].min() < y1
                )
        centres = np.array([[t.x0 + t.size_px / 2, t.y0 + t.size_px / 2] for t in m.tiles])
        for corner in ([0, 0], [1920, 0], [1920, 1080], [0, 1080]):
            assert np.linalg.norm(centres - corner, axis=1).min() < 700  # a tile near every corner


def test_ids_keep_their_place_until_cooled_down():
    layout = default_layout()
    sim = SimRig(layout)
    m = MarkerTiles((1920, 1080), cooldown_frames=5)
    first = {t.id: (t.x0, t.y0) for t in m.tiles}
    pose = random_pose(np.random.default_rng(3), layout, sim.rig)
    m.select(sim.truth(pose).projector_from_wall, layout)
    frame = np.zeros((1080, 1920, 3), np.uint8)
    m.stamp(frame)
    for t in m.tiles:
        if t.id in first:
            assert first[t.id] == (t.x0, t.y0)  # a reused id was never moved while it could be seen
    # a retired id still maps to where it was drawn, for the camera frames still in flight
    gone = [i for i in first if i not in {t.id for t in m.tiles}]
    for i in gone:
        assert (m.tile_for(i).x0, m.tile_for(i).y0) == first[i]
    fixed = MarkerTiles((1920, 1080), adaptive=False)
    before = [(t.id, t.x0, t.y0) for t in fixed.tiles]
    assert not fixed.select(sim.truth(pose).projector_from_wall, layout) and not fixed.shuffle()
    assert [(t.id, t.x0, t.y0) for t in fixed.tiles] == before


def test_camera_from_projector_against_ground_truth():
    layout = default_layout()
    sim = SimRig(layout, seed=1)
    pose = random_pose(np.random.default_rng(1), layout, sim.rig)
    truth = sim.truth(pose)
    m = MarkerTiles((1920, 1080))
    m.select(truth.projector_from_wall, layout)
    dets = TagDetector().detect(to_gray(sim.render(pose, m.template.copy())))
    fit = m.estimate_camera_from_projector(dets)
    assert fit.count >= 4
    grid = np.stack(np.meshgrid(np.linspace(0, 1919, 9), np.linspace(0, 1079, 6)), -1).reshape(-1, 2)
    err = np.linalg.norm(
        apply_homography(fit.dst_from_src, grid) - apply_homography(truth.camera_from_projector, grid), axis=1
    )
    assert err.max() < 0.3, err.max()


def test_select_keeps_tiles_off_regions_to_avoid():
    layout = default_layout()
    sim = SimRig(layout)
    pose = random_pose(np.random.default_rng(5), layout, sim.rig)
    pfw = sim.truth(pose).projector_from_wall
    m = MarkerTiles((1920, 1080))
    m.select(pfw, layout)
    # a region (wall mm) over where the first tile is now shown
    t = m.tiles[0]
    box_px = np.array(
        [
            [t.x0, t.y0],
            [t.x0 + t.size_px, t.y0],
            [t.x0 + t.size_px, t.y0 + t.size_px],
            [t.x0, t.y0 + t.size_px],
        ],
        float,
    )
    region = apply_homography(np.linalg.inv(pfw), box_px)
    assert m.select(pfw, layout, avoid_mm=[region])  # moved
    q = apply_homography(pfw, region)
    for x0, y0, x1, y1 in m.tile_boxes():
        assert not (q[:, 0].max() > x0 and q[:, 0].min() < x1 and q[:, 1].max() > y0 and q[:, 1].min() < y1)
