import numpy as np

from mpar_addon.geometry import apply_homography
from mpar_addon.rig import RigModel
from mpar_addon.sim.rig import (
    SimRig,
    SimSource,
    covered_tags,
    default_layout,
    footprint_mm,
    random_pose,
    trajectory,
)


def test_random_poses_respect_the_ranges():
    layout = default_layout()
    rig = RigModel.default()
    rng = np.random.default_rng(0)
    for _ in range(20):
        pose = random_pose(rng, layout, rig)
        assert 1400 < pose[2, 3] < 2600
        axis = pose[:3, 2]  # the projector's optical axis in the wall frame
        assert np.degrees(np.arccos(-axis[2])) < 20 * np.sqrt(2) + 1
        assert len(covered_tags(rig, layout, pose)) >= 2
        assert np.all(np.isfinite(footprint_mm(rig, pose)))


def test_render_truth_consistency_and_noise():
    layout = default_layout()
    sim = SimRig(layout, seed=1)
    pose = random_pose(np.random.default_rng(1), layout, sim.rig)
    frame = np.zeros((1080, 1920, 3), np.uint8)
    frame[500:580, 900:1020] = 255  # a white block at the picture's centre
    img = sim.render(pose, frame)
    assert img.shape == (720, 1280, 3) and img.dtype == np.uint8
    t = sim.truth(pose)
    c = apply_homography(t.camera_from_projector, np.array([[959.5, 539.5]]))[0]
    u, v = int(round(c[0])), int(round(c[1]))
    patch = img[v - 2 : v + 3, u - 2 : u + 3].astype(float).mean()
    assert patch > img.astype(float).mean() + 40  # the block is lit where the truth says
    # noise: two renders differ by about sqrt(2) * sigma
    d = sim.render(pose, frame).astype(float) - img.astype(float)
    assert 2.0 < d.std() < 3.5
    assert np.allclose(
        t.camera_from_projector
        @ t.projector_from_wall
        / (t.camera_from_projector @ t.projector_from_wall)[2, 2],
        t.camera_from_wall,
    )


def test_sim_source_is_a_closed_loop_source():
    layout = default_layout()
    src = SimSource(layout=layout, frames=3, seed=0)
    frames = list(src)
    assert len(frames) == 3 and src.ended and frames[1].timestamp_s > frames[0].timestamp_s
    assert src.truth() is not None and len(trajectory(5, layout)) == 5
