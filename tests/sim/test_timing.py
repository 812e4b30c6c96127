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
    img = images[6].astype(float)  # the switch at t_6: top rows before it, bottom rows after
    assert img[60:120].mean() + 40 < img[600:660].mean()
    assert abs(images[7][60:120].astype(float).mean() - images[7][600:660].astype(float).mean()) < 40


def test_exposure_blurs_a_moving_rig_and_bad_settings():
    traj = make_trajectory("handheld", seed=0)

    def sharpness(exposure):
        src = TimedSimSource(traj, frames=1, exposure_s=exposure, sim_options={"noise_sigma": 0.0}, t0_s=1.0)
        img = src.read().image.astype(float)
        return np.abs(np.diff(img, axis=1)).mean()

    assert sharpness(0.03) < 0.8 * sharpness(0.0)
    with pytest.raises(ValueError, match="longer than the frame interval"):
        TimedSimSource(traj, exposure_s=0.05)
