import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError
from mpar_addon.geometry import apply_homography
from mpar_addon.projector_markers import MarkerTiles
from mpar_addon.registration import Detections, TagDetector
from mpar_addon.session import to_gray
from mpar_addon.sim import SimRig, default_layout, random_pose
from mpar_addon.tags import PROJECTOR_ID_RANGE


def test_slots_ids_and_template():
    m = MarkerTiles((1920, 1080))
    ids = [t.id for t in m.slots]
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


def test_select_moves_tiles_off_printed_tags_and_keeps_corners():
    layout = default_layout()
    sim = SimRig(layout)
    rng = np.random.default_rng(5)
    m = MarkerTiles((1920, 1080))
    for _ in range(5):
        pose = random_pose(rng, layout, sim.rig)
        pfw = sim.truth(pose).projector_from_wall
        m.select(pfw, layout)
        boxes = m.tile_boxes()
        covered = 0
        for tag in layout.tags:
            p = apply_homography(pfw, tag.corners_mm())
            for x0, y0, x1, y1 in boxes:
                if p[:, 0].max() > x0 and p[:, 0].min() < x1 and p[:, 1].max() > y0 and p[:, 1].min() < y1:
                    covered += 1
        assert covered <= 2  # only forced corner tiles may cover a tag
        # one tile in each corner cluster
        clusters = {
            (t.id - PROJECTOR_ID_RANGE.start) // 9 for t in m.tiles if t.id - PROJECTOR_ID_RANGE.start < 36
        }
        assert clusters == {0, 1, 2, 3}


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
