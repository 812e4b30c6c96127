import numpy as np
import pytest

from mpar_addon.geometry import apply_homography
from mpar_addon.sim.timing import TimedSimSource
from mpar_addon.sim.trajectories import make_trajectory

BLACK = np.zeros((1080, 1920, 3), np.uint8)
WHITE_BLOCK = BLACK.copy()
WHITE_BLOCK[440:640, 860:1060] = 255


def block_level(src, image):
    c = apply_homography(src.truth().camera_from_projector, np.array([[959.5, 539.5]]))[0]
    u, v = (int(round(x)) for x in c)
    return float(image[v - 3 : v + 4, u - 3 : u + 4].mean())


def run(latency_s, exposure_s=0.012, show=(3,), frames=9, **kw):
    src = TimedSimSource(
        make_trajectory("still"), frames=frames, latency_s=latency_s, exposure_s=exposure_s,
        sim_options={"noise_sigma": 0.0}, **kw,
    )  # fmt: skip
    levels = []
    for k, f in enumerate(src):
        levels.append(block_level(src, f.image))
        src.observe_output(WHITE_BLOCK if k in show else BLACK)
    return src, np.array(levels)


def test_display_latency_delays_what_the_camera_sees():
    # frame 3's output is shown from t_3 + 90 ms = 0.19 s: inside frame 6's exposure only
    src, lv = run(0.09)
    lit = lv > lv.min() + 30
    assert list(np.flatnonzero(lit)) == [6]
    assert abs(src.display_start_s(3) - 0.19) < 1e-9
    # without latency (shown at once) the next frame sees it
    _, lv0 = run(0.0)
    assert list(np.flatnonzero(lv0 > lv0.min() + 30)) == [4]


def test_a_switch_inside_the_exposure_is_seen_in_part():
    _, full = run(0.09, show=(3, 4))  # frame 6 sees the block for its whole exposure
    _, half = run(0.1)  # shown from t_6 exactly: half of frame 6's and of frame 7's exposure
    g = 2.2
    lin = lambda x: (x / 255.0) ** g  # noqa: E731
    share6 = (lin(half[6]) - lin(half[0])) / (lin(full[6]) - lin(full[0]))
    share7 = (lin(half[7]) - lin(half[0])) / (lin(full[6]) - lin(full[0]))
    assert share6 == pytest.approx(0.5, abs=0.08) and share7 == pytest.approx(0.5, abs=0.08)


def test_jitter_keeps_frames_in_order_and_within_bounds():
    src, _ = run(0.05, frames=20, jitter_s=0.003, show=())
    starts = [s for _, s in src.displayed()]
    assert np.all(np.diff(starts) > 0)
    late = np.array([s - src.timestamp_s(k) for k, s in src.displayed()])
    assert np.all(np.abs(late - 0.05) <= 0.003 + 1e-9) and late.std() > 0.0005


def test_rolling_shutter_splits_a_switch_between_rows():
    src = TimedSimSource(
        make_trajectory("still"), frames=8, latency_s=0.1, exposure_s=0.004, rolling_shutter_s=0.03,
        sim_options={"noise_sigma": 0.0},
    )  # fmt: skip
    white = np.full((1080, 1920, 3), 255, np.uint8)
    images = []
    for k, f in enumerate(src):
        images.append(f.image)
        src.observe_output(white if k >= 3 else BLACK)
    # the picture's top and bottom in the camera (the projector lights only part of its view)
    top, bottom = (
        np.rint(apply_homography(src.truth().camera_from_projector, np.array([[p, q]]))[0]).astype(int)
        for p, q in ((960.0, 120.0), (960.0, 960.0))
    )

    def level(img, c):
        return float(img[c[1] - 4 : c[1] + 5, c[0] - 4 : c[0] + 5].astype(float).mean())

    # the switch at t_6: the top rows are read before it, the bottom rows after
    assert level(images[6], top) + 40 < level(images[6], bottom)
    assert abs(level(images[7], top) - level(images[7], bottom)) < 15  # both after it


def test_exposure_blurs_a_moving_rig_only_and_bad_settings():
    def frame(traj, exposure):
        src = TimedSimSource(traj, frames=1, exposure_s=exposure, sim_options={"noise_sigma": 0.0}, t0_s=1.0)
        return src.read().image.astype(float)

    moving, still = make_trajectory("handheld", seed=0), make_trajectory("still")
    # integrating over the exposure changes the picture where the rig moves (~10 mm in 30 ms)...
    assert np.abs(frame(moving, 0.03) - frame(moving, 0.0)).mean() > 0.2  # at tag edges only
    # ...and not where it stands still (rounding at most)
    d_still = np.abs(frame(still, 0.03) - frame(still, 0.0))
    assert d_still.max() <= 1.0 and d_still.mean() < 0.01
    traj = moving
    with pytest.raises(ValueError, match="longer than the frame interval"):
        TimedSimSource(traj, exposure_s=0.05)


def test_a_rig_change_mid_run_changes_the_truth_and_the_picture():
    from mpar_addon.rig import RigModel, rotation_xyz

    rig = RigModel.default()
    e = rig.projector_from_camera3d.copy()
    e[:3, :3] = rotation_xyz(0.0, 1.0, 0.0) @ e[:3, :3]
    bumped = RigModel(rig.camera, rig.projector, e)
    src = TimedSimSource(
        make_trajectory("still"),
        frames=4,
        rig=rig,
        rig_changes=[(0.05, bumped)],
        sim_options={"noise_sigma": 0.0},
    )
    assert src.rig_at(0.0) is rig and src.rig_at(0.06) is bumped
    before, after = src.truth_at(0.0), src.truth_at(0.1)
    # the projector stays where it is; the camera on it turned: its view of the wall moved
    assert np.allclose(before.projector_from_wall, after.projector_from_wall)
    moved = apply_homography(after.camera_from_wall, np.array([[1800.0, 1000.0]])) - apply_homography(
        before.camera_from_wall, np.array([[1800.0, 1000.0]])
    )
    assert np.linalg.norm(moved) > 10.0  # ~1 deg at ~830 px focal: ~14 px
    frames = [f.image for f in src]
    assert np.abs(frames[0].astype(int) - frames[3].astype(int)).mean() > 1.0
