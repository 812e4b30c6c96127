import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError
from mpar_addon.evaluate import covered_tag_region, grid_in_polygon, wall_errors_mm
from mpar_addon.geometry import apply_homography
from mpar_addon.overlay import Overlay, Polyline
from mpar_addon.session import ProjectionSession, SessionConfig
from mpar_addon.sim.rig import SimRig, default_layout, random_pose, trajectory

SIZE = (1920, 1080)


@pytest.fixture(scope="module")
def rig():
    layout = default_layout()
    return layout, SimRig(layout, seed=11)


def line_overlay():
    return Overlay([Polyline(np.array([[0.0, 1000.0], [3600.0, 1000.0]]), (0, 255, 0), 30.0)])


def run_pose(session, sim, pose, n=2, t0=0.0):
    out = session.markers.template.copy()
    r = None
    for k in range(n):
        r = session.step(sim.render(pose, out), t0 + k / 60)
        out = r.projector_frame.copy()
    return r


def test_fresh_pose_draws_content_at_the_right_place(rig):
    layout, sim = rig
    pose = random_pose(np.random.default_rng(2), layout, sim.rig)
    truth = sim.truth(pose)
    centre = apply_homography(np.linalg.inv(truth.projector_from_wall), np.array([[960.0, 540.0]]))[0]
    y = 200.0 + 400.0 * round((centre[1] - 200.0) / 400.0)  # between two tag rows
    overlay = Overlay([Polyline(np.array([[-500.0, y], [4500.0, y]]), (0, 255, 0), 30.0)])
    s = ProjectionSession(layout, SIZE, sim.rig.camera, overlay)
    r = run_pose(s, sim, pose)
    d = r.diag
    assert d.state == "fresh" and d.tags_used >= 4 and d.markers_used >= 4
    assert r.projector_frame.shape == (1080, 1920, 3) and r.projector_frame.dtype == np.uint8
    pts = grid_in_polygon(covered_tag_region(layout, truth.projector_from_wall, SIZE), 20.0)
    assert wall_errors_mm(d.projector_from_wall, truth.projector_from_wall, pts).max() < 1.0
    # the green line's centre, where the true pose puts it, is lit green
    x = np.linspace(-500, 4500, 400)
    px = apply_homography(truth.projector_from_wall, np.column_stack([x, np.full_like(x, y)]))
    inside = (px[:, 0] > 200) & (px[:, 0] < 1700) & (px[:, 1] > 200) & (px[:, 1] < 880)
    assert inside.any()
    green = [r.projector_frame[int(round(v)), int(round(u))] for u, v in px[inside]]
    lit = np.mean([g[1] > 200 and g[0] < 50 for g in green])
    assert lit > 0.8  # the rest falls under tiles


def test_hold_then_blank_and_never_a_wrong_place(rig):
    layout, sim = rig
    pose = random_pose(np.random.default_rng(4), layout, sim.rig)
    s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay(), SessionConfig(hold_s=0.5))
    good = run_pose(s, sim, pose)
    assert good.diag.state == "fresh"
    empty = np.full((720, 1280, 3), 128, np.uint8)  # tags occluded: nothing to register
    held = s.step(empty, 1 / 60 + 0.2)
    assert held.diag.state == "held" and np.allclose(
        held.diag.projector_from_wall, good.diag.projector_from_wall
    )
    assert held.diag.reason
    content = held.projector_frame.copy()
    s.markers.stamp(content)
    blank = s.step(empty, 1 / 60 + 0.9)
    assert blank.diag.state == "blank" and blank.diag.projector_from_wall is None
    # only the markers remain
    assert np.array_equal(blank.projector_frame, np.ascontiguousarray(s.markers.template))
    assert (content[..., 1] > 200).sum() > (blank.projector_frame[..., 1] > 200).sum()


def test_wall_tags_without_projected_markers_is_not_fresh(rig):
    layout, sim = rig
    pose = random_pose(np.random.default_rng(6), layout, sim.rig)
    s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay())
    r = s.step(sim.render(pose, np.zeros((1080, 1920, 3), np.uint8)), 0.0)
    assert r.diag.state == "blank" and "projector markers" in r.diag.reason


def test_tracking_on_a_sweep_stays_accurate(rig):
    layout, sim = rig
    s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay())
    out = s.markers.template.copy()
    tracked, worst = 0, 0.0
    for k, pose in enumerate(trajectory(12, layout, seed=3)):
        r = s.step(sim.render(pose, out), k / 60)
        out = r.projector_frame.copy()
        if k == 0:
            continue
        assert r.diag.state == "fresh"
        tracked += r.diag.tracked
        truth = sim.truth(pose)
        pts = grid_in_polygon(covered_tag_region(layout, truth.projector_from_wall, SIZE), 50.0)
        worst = max(worst, wall_errors_mm(r.diag.projector_from_wall, truth.projector_from_wall, pts).max())
    assert tracked >= 8 and worst < 1.0


@pytest.mark.parametrize(
    "frame",
    [
        np.zeros((720, 1280, 3), np.float32),
        np.zeros((720, 1280, 4), np.uint8),
        np.zeros((0, 0, 3), np.uint8),
        "frame",
    ],
)
def test_bad_frames_raise(rig, frame):
    layout, _ = rig
    s = ProjectionSession(layout, SIZE)
    with pytest.raises(GeometryError):
        s.step(frame, 0.0)


def test_bad_config_and_layout():
    with pytest.raises(ConfigError, match="no tags"):
        from mpar_addon.tags import TagLayout

        ProjectionSession(TagLayout([]), SIZE)
    with pytest.raises(ConfigError, match="unknown session setting"):
        SessionConfig.from_dict({"hold": 1})
    with pytest.raises(ConfigError, match="hold_s"):
        SessionConfig(hold_s=-1)
    s = ProjectionSession(default_layout(), SIZE)
    with pytest.raises(GeometryError, match="NaN"):
        s.set_eye([0, np.nan, 1])
    with pytest.raises(GeometryError, match="finite"):
        s.step(np.zeros((720, 1280, 3), np.uint8), float("nan"))


def test_overlay_provider_follows_the_eye():
    calls = []

    class Provider:
        def overlay_for(self, eye_mm):
            calls.append(None if eye_mm is None else tuple(eye_mm))
            return line_overlay()

    s = ProjectionSession(default_layout(), SIZE, overlay=Provider())
    s.set_eye([100.0, 1600.0, 1500.0])
    s.set_eye([100.0, 1600.0, 1500.0])  # unchanged: cached
    s.set_eye(None)
    assert calls == [None, (100.0, 1600.0, 1500.0), None]


def test_a_jump_is_not_shown_until_confirmed(rig):
    layout, sim = rig
    rng = np.random.default_rng(8)
    a = random_pose(rng, layout, sim.rig)
    b = a.copy()
    b[0, 3] += 400.0  # the rig is knocked 40 cm sideways between two frames
    s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay())
    first = run_pose(s, sim, a)
    assert first.diag.state == "fresh"
    jumped = s.step(sim.render(b, first.projector_frame.copy()), 0.1)
    assert jumped.diag.state == "blank" and "jumped" in jumped.diag.reason
    assert jumped.diag.projector_from_wall is None
    confirmed = s.step(sim.render(b, jumped.projector_frame.copy()), 0.12)
    assert confirmed.diag.state == "fresh"
    truth = sim.truth(b)
    pts = grid_in_polygon(covered_tag_region(layout, truth.projector_from_wall, SIZE), 40.0)
    assert wall_errors_mm(confirmed.diag.projector_from_wall, truth.projector_from_wall, pts).max() < 1.0


def test_no_frame_holds_then_blanks(rig):
    layout, sim = rig
    pose = random_pose(np.random.default_rng(9), layout, sim.rig)
    s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay(), SessionConfig(hold_s=0.3))
    good = run_pose(s, sim, pose)
    assert s.no_frame(1 / 60 + 0.1).diag.state == "held"
    late = s.no_frame(1 / 60 + 0.5)
    assert late.diag.state == "blank" and np.array_equal(late.projector_frame, s.blank_frame())
    assert good.diag.state == "fresh"


SQUARE_MM = np.array([[-60.0, -60.0], [60.0, -60.0], [60.0, 60.0], [-60.0, 60.0]])


def lit_wall_session(rig):
    """A session lighting the whole wall red, at a random pose: (sim, pose, truth, the wall point
    at the picture's centre, session)."""
    from mpar_addon.overlay import Polygon

    layout, sim = rig
    pose = random_pose(np.random.default_rng(2), layout, sim.rig)
    truth = sim.truth(pose)
    wall = apply_homography(np.linalg.inv(truth.projector_from_wall), np.array([[960.0, 540.0]]))[0]
    big = np.array([[-2000.0, -2000.0], [6000.0, -2000.0], [6000.0, 5000.0], [-2000.0, 5000.0]])
    s = ProjectionSession(layout, SIZE, sim.rig.camera, Overlay([Polygon(big, (0, 0, 255))]))
    return sim, pose, truth, wall, s


def test_dark_regions_stay_dark_and_last_frame_is_shared(rig):
    sim, pose, truth, wall, s = lit_wall_session(rig)
    s.set_dark_regions([wall + SQUARE_MM])
    r = run_pose(s, sim, pose)
    assert r.diag.state == "fresh"
    assert s.last_gray is not None and s.last_linear is not None and s.last_detections is not None
    c = apply_homography(truth.projector_from_wall, wall[None])[0]
    assert r.projector_frame[int(c[1]), int(c[0])].max() == 0  # inside the dark region
    out = apply_homography(truth.projector_from_wall, (wall + [150.0, 0.0])[None])[0]
    assert r.projector_frame[int(out[1]), int(out[0]), 2] == 255  # content just beside it
    s.set_dark_regions([])
    r = run_pose(s, sim, pose, t0=1.0)
    assert r.projector_frame[int(c[1]), int(c[0]), 2] == 255
    with pytest.raises(GeometryError):
        s.set_dark_regions([np.array([[0.0, 0.0], [1.0, np.nan], [2.0, 0.0]])])


@pytest.mark.parametrize(
    "bad",
    [
        {"jump_mm": 0.0},
        {"jump_mm": 1e308},
        {"jump_ref_fps": float("nan")},
        {"max_rms_px": -1.0},
        {"max_track_tags": -3},
        {"min_marker_coverage": 1.5},
    ],
)
def test_bad_numeric_settings_are_refused(bad):
    with pytest.raises(ConfigError):
        SessionConfig.from_dict(bad)


def test_jump_allowance_grows_with_the_gap_between_frames(rig):
    layout, sim = rig
    pose = random_pose(np.random.default_rng(8), layout, sim.rig)
    s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay(), SessionConfig(jump_mm=60.0))
    r = run_pose(s, sim, pose)
    assert r.diag.state == "fresh"
    ref = r.diag.projector_from_wall
    shift = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    shift[0, 2] = 100.0  # the wall seen 100 mm to the side: more than one frame's 60 mm
    moved = ref @ shift
    s._last_good, s._last_good_t = ref, 10.0
    assert not s._confirmed(moved, 10.0 + 1 / 30)  # next frame: a jump
    s._last_good, s._last_good_t = ref, 10.0
    assert s._confirmed(moved, 10.0 + 3 / 30)  # three frames' time: 180 mm allowed


def test_overlapping_dark_regions_are_all_dark(rig):
    # OpenCV's fillPoly on several polygons fills their overlap by even-odd: it must not be lit
    sim, pose, truth, wall, s = lit_wall_session(rig)
    s.set_dark_regions([wall + SQUARE_MM, wall + SQUARE_MM + [30.0, 0.0]])  # overlapping
    r = run_pose(s, sim, pose)
    assert r.diag.state == "fresh"
    c = apply_homography(truth.projector_from_wall, (wall + [15.0, 0.0])[None])[0]  # in both
    assert r.projector_frame[int(c[1]), int(c[0])].max() == 0


def test_dashes_meeting_at_a_corner_leave_no_hole():
    from mpar_addon.overlay import draw_overlay

    m = np.array([[1.0, 0.0, 0.0], [0.0, -1.0, 300.0], [0.0, 0.0, 1.0]])
    line = Polyline(np.array([[50.0, 150.0], [98.0, 150.0], [98.0, 250.0]]), (0, 255, 0), 12.0, dashed=True)
    c = draw_overlay(Overlay([line]), m, np.zeros((300, 400, 3), np.uint8))
    assert c[147, 96, 1] == 255  # where the last dash of one segment meets the first of the next


DIST = [-0.25, 0.08, 0.0005, -0.0003, 0.0]  # a wide webcam's barrel distortion


@pytest.fixture(scope="module")
def distorted_rig():
    layout = default_layout()
    return layout, SimRig(layout, seed=5, camera_distortion=DIST)


def test_lens_distortion_is_undone_detected_and_tracked(distorted_rig):
    layout, sim = distorted_rig
    rng = np.random.default_rng(6)
    for _ in range(2):
        pose = random_pose(rng, layout, sim.rig)
        truth = sim.truth(pose)
        pts = grid_in_polygon(covered_tag_region(layout, truth.projector_from_wall, SIZE), 20.0)
        s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay(), camera_distortion=DIST)
        r = run_pose(s, sim, pose, n=4)
        assert r.diag.state == "fresh" and r.diag.tracked  # frames 2-4 tracked through the lens model
        assert wall_errors_mm(r.diag.projector_from_wall, truth.projector_from_wall, pts).max() < 1.0
        # the session's pixel maps are each other's inverse
        p = np.array([[5.0, 7.0], [640.0, 360.0], [1270.0, 700.0]])
        assert np.allclose(s.undistort_px(s.distort_px(p)), p, atol=1e-3)


def test_without_the_lens_model_a_distorted_camera_is_refused_not_misprojected(distorted_rig):
    layout, sim = distorted_rig
    pose = random_pose(np.random.default_rng(6), layout, sim.rig)
    s = ProjectionSession(layout, SIZE, sim.rig.camera, line_overlay(), SessionConfig(detect_every=1))
    r = run_pose(s, sim, pose, n=3)
    assert r.diag.state != "fresh" and "fit too poor" in r.diag.reason


def test_bad_distortion_is_refused():
    layout = default_layout()
    with pytest.raises(ConfigError):
        ProjectionSession(layout, SIZE, None, camera_distortion=DIST)  # needs intrinsics
    from mpar_addon.rig import RigModel

    cam = RigModel.default().camera
    for bad in ([0.1, 0.2], [np.nan, 0, 0, 0, 0], [1e9, 0, 0, 0, 0]):
        with pytest.raises(ConfigError):
            ProjectionSession(layout, SIZE, cam, camera_distortion=bad)


# -- display time: latency setting, prediction, latency self-measurement --------------------------


@pytest.mark.parametrize("bad", [0, 0.0, -0.05, 1.5, float("nan"), "fast", True])
def test_bad_display_latency_is_refused_naming_the_key(bad):
    with pytest.raises(ConfigError, match="display_latency_s") as e:
        SessionConfig(display_latency_s=bad)
    assert "Traceback" not in str(e.value)
    with pytest.raises(ConfigError, match="display_latency_s"):
        SessionConfig.from_dict({"display_latency_s": bad})


def test_good_display_latency_and_predictor_settings():
    assert SessionConfig(display_latency_s=0.067).display_latency_s == 0.067
    assert SessionConfig(display_latency_s=1.0).display_latency_s == 1.0
    assert SessionConfig().display_latency_s is None  # measured
    with pytest.raises(ConfigError, match="alpha"):
        SessionConfig(predict_alpha=1.5)
    with pytest.raises(ConfigError, match="camera_exposure_s"):
        SessionConfig(camera_exposure_s=-1)
    with pytest.raises(ConfigError, match="latency_probe_every"):
        SessionConfig(latency_probe_every=2)


def _square_rig_poses(rig, t_values, v_mm_s=(300.0, 80.0), roll_rad_s=0.3):
    """Projector poses whose camera faces the wall squarely and moves along it while turning
    about its own axis: the wall's depth and tilt seen from the rig stay constant, so
    camera_from_projector does too and the prediction must be exact."""
    from mpar_addon.motion.predict import matrix_from_rotvec
    from mpar_addon.rig import rigid

    base = np.array([[1.0, 0, 0], [0, -1.0, 0], [0, 0, -1.0]])
    out = []
    for t in t_values:
        cam = rigid(
            base @ matrix_from_rotvec([0, 0, roll_rad_s * t]),
            [1500 + v_mm_s[0] * t, 1000 + v_mm_s[1] * t, 2000],
        )
        out.append(cam @ np.linalg.inv(rig.projector_from_camera3d))
    return out


def test_prediction_composes_exactly_at_zero_noise(rig):
    layout, sim = rig
    s = ProjectionSession(
        layout, SIZE, sim.rig.camera, None, SessionConfig(display_latency_s=0.067, predict_still_mm=0.0)
    )
    ts = np.arange(0, 200) / 30
    poses = _square_rig_poses(sim.rig, list(ts) + [ts[-1] + 0.067])
    for t, pose in zip(ts, poses, strict=False):
        tr = sim.truth(pose)
        drawn = s._predicted(tr.camera_from_wall, tr.camera_from_projector, tr.projector_from_wall, t, 0.067)
    want = sim.truth(poses[-1]).projector_from_wall
    pts = grid_in_polygon(covered_tag_region(layout, want, SIZE), 40.0)
    assert wall_errors_mm(drawn, want, pts).max() < 1e-3
    assert wall_errors_mm(tr.projector_from_wall, want, pts).mean() > 15  # it did move ~20 mm


def _timed_run(traj_name, latency_s, frames, options=None, jitter_s=0.0):
    from mpar_addon.sim.timing import TimedSimSource, projector_from_wall_at
    from mpar_addon.sim.trajectories import make_trajectory

    layout = default_layout()
    traj = make_trajectory(traj_name, layout, seed=1)
    src = TimedSimSource(traj, frames=frames, latency_s=latency_s, jitter_s=jitter_s, seed=1)
    s = ProjectionSession(layout, SIZE, src.rig.camera, line_overlay(), SessionConfig(**(options or {})))
    diags = {}
    for f in src:
        r = s.step(f.image, f.timestamp_s)
        src.observe_output(r.projector_frame)
        diags[len(diags)] = r.diag
    errs = {"drawn": [], "measured": []}
    for k, start in src.displayed():
        d = diags[k]
        if k < 40 or d.state != "fresh":
            continue
        true_h = projector_from_wall_at(src.rig, traj.wall3d_from_projector3d(start))
        pts = grid_in_polygon(covered_tag_region(layout, true_h, SIZE), 60.0)
        errs["drawn"].append(wall_errors_mm(d.display_projector_from_wall, true_h, pts))
        errs["measured"].append(wall_errors_mm(d.projector_from_wall, true_h, pts))
    return s, diags, {k: np.sqrt(np.mean(np.concatenate(v) ** 2)) for k, v in errs.items()}


def test_moving_rig_measures_its_latency_and_predicts_to_display_time():
    s, diags, rms = _timed_run("handheld", 2 / 30, 70, jitter_s=0.003)
    last = diags[len(diags) - 1]
    assert last.latency_source == "measured" and abs(last.latency_s - 2 / 30) < 0.004
    assert last.as_dict()["latency_s"] == last.latency_s
    assert abs(last.display_time_s - (69 / 30 + last.latency_s)) < 1e-9
    assert rms["measured"] > 10 and rms["drawn"] < 0.5 * rms["measured"]


def test_still_rig_prediction_adds_no_jitter():
    s, diags, rms = _timed_run("still", 2 / 30, 50, {"display_latency_s": 2 / 30})
    fresh = [d for k, d in diags.items() if k >= 10 and d.state == "fresh"]
    assert len(fresh) > 30 and all(d.latency_source == "fixed" for d in fresh)
    pts = np.array([[1500.0, 800.0], [2500.0, 800.0], [2000.0, 1200.0]])
    moved = [wall_errors_mm(d.display_projector_from_wall, d.projector_from_wall, pts).max() for d in fresh]
    assert max(moved) < 0.2  # the drawn pose is the filtered measurement: noise is not extrapolated
    drawn = [d.display_projector_from_wall for d in fresh]
    measured = [d.projector_from_wall for d in fresh]

    def step(hs):  # content motion between consecutive fresh frames, mm RMS
        return np.sqrt(
            np.mean([np.mean(wall_errors_mm(a, b, pts) ** 2) for a, b in zip(hs[:-1], hs[1:], strict=True)])
        )

    assert step(drawn) <= step(measured)  # prediction adds no jitter (it removes some)
    assert rms["drawn"] < 0.3


def test_scene_file_with_a_bad_latency_names_the_file_and_the_key(tmp_path):
    import json

    from mpar_addon.scene import load_scene

    doc = {"mpar_scene": 1, "layout": default_layout().to_dict(), "session": {"display_latency_s": 1.5}}
    p = tmp_path / "wall.json"
    p.write_text(json.dumps(doc))
    with pytest.raises(
        ConfigError, match=r"wall\.json.*session\.display_latency_s must be in \(0, 1\], got 1\.5"
    ):
        load_scene(p)
    doc["session"]["display_latency_s"] = 0.08
    p.write_text(json.dumps(doc))
    assert load_scene(p).session_config().display_latency_s == 0.08


def test_first_frame_reads_far_tags_where_the_tags_found_place_the_layout():
    # 8 m from a 5 x 5 grid of 150 mm tags: the fast pass reads the nearer half; the layout,
    # placed by those, says where the others are, and the full-resolution crops read them,
    # on the very first frame (no earlier pose).
    import cv2

    from mpar_addon.rig import RigModel
    from mpar_addon.sim.rig import pose_facing_wall
    from mpar_addon.tag_detect import CascadeDetector, apriltag_available
    from mpar_addon.tags import TagLayout

    if not apriltag_available():
        pytest.skip("pupil-apriltags is not installed")
    layout = TagLayout.grid(cols=5, rows=5, pitch_mm=600.0, size_mm=150.0, origin_mm=(-1200.0, -1200.0))
    rig = RigModel.default()
    sim = SimRig(layout, rig, seed=3)
    frame = sim.render(pose_facing_wall([0.0, 0.0, 8000.0], 0.0, 0.0, 1.0))
    fast = CascadeDetector(near_budget=0.0).detect(cv2.cvtColor(frame, cv2.COLOR_BGR2GRAY))
    session = ProjectionSession(layout, (1920, 1080), rig.camera, None, SessionConfig())
    session.step(frame, timestamp_s=0.0)
    stats = session.detector.stats
    assert stats.hint == "this frame" and stats.rois >= 1 and not stats.full_thorough
    assert len(fast) <= 15 and len(session.last_detections) >= len(fast) + 8
