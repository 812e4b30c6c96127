import cv2
import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError
from mpar_addon.geometry import apply_homography
from mpar_addon.registration import (
    Detections,
    TagDetector,
    estimate_camera_from_wall,
    fit_homography_robust,
    refine_corners,
)
from mpar_addon.sim.rig import SimRig, default_layout, random_pose
from mpar_addon.sim.tag_scenes import LOOKS, Look, tag_frame
from mpar_addon.tags import Tag, TagLayout, load_layout, tag_image


def test_layout_validation():
    with pytest.raises(ConfigError, match="used twice"):
        TagLayout([Tag(1, 100, (0, 0)), Tag(1, 100, (500, 0))])
    with pytest.raises(ConfigError, match="reserved"):
        TagLayout([Tag(545, 100, (0, 0))])
    with pytest.raises(ConfigError, match="positive"):
        TagLayout([Tag(1, 0, (0, 0))])
    with pytest.raises(ConfigError, match="missing field"):
        TagLayout.from_dict({"tags": [{"id": 1}]})
    with pytest.raises(ConfigError, match="not supported"):
        TagLayout.from_dict({"family": "tag16h5", "tags": []})


def test_layout_file_errors(tmp_path):
    with pytest.raises(ConfigError, match="not found"):
        load_layout(tmp_path / "nope.json")
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    with pytest.raises(ConfigError, match="not valid JSON"):
        load_layout(bad)


def test_layout_bounds_centre_and_wall_extent():
    layout = TagLayout(
        [Tag(0, 100.0, (0.0, 0.0)), Tag(1, 60.0, (1000.0, 400.0)), Tag(2, 100.0, (200.0, 900.0))]
    )
    np.testing.assert_allclose(layout.bounds_mm(), [[-50.0, -50.0], [1030.0, 950.0]])
    np.testing.assert_allclose(layout.center_mm, [490.0, 450.0])  # the box's centre, not the corners' mean
    assert layout.center_mm.shape == (2,) and layout.bounds_mm().dtype == np.float64
    # grown by twice the largest tag on every side; no margin gives the bounds
    np.testing.assert_allclose(layout.wall_extent_mm(), [[-250.0, -250.0], [1230.0, 1150.0]])
    np.testing.assert_allclose(layout.wall_extent_mm(0.0), layout.bounds_mm())
    # a rotated tag's corners reach farther than its size
    turned = TagLayout([Tag(0, 100.0, (0.0, 0.0), 45.0)])
    np.testing.assert_allclose(turned.bounds_mm(), [[-50 * 2**0.5] * 2, [50 * 2**0.5] * 2])
    np.testing.assert_allclose(turned.center_mm, [0.0, 0.0], atol=1e-12)
    with pytest.raises(ConfigError, match="no tags, so it has no extent"):
        _ = TagLayout([]).center_mm
    with pytest.raises(ConfigError, match="no tags, so it has no extent"):
        TagLayout([]).wall_extent_mm()
    with pytest.raises(ConfigError, match="margin_sizes must be a finite number >= 0, got nan"):
        layout.wall_extent_mm(float("nan"))


def test_corner_order_matches_opencv_on_a_printed_tag():
    # A tag printed upright (image y down = wall y up): OpenCV's corner 0 is the image's top-left.
    img = tag_image(7, cell_px=20, quiet_cells=2)
    corners, ids, _ = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    ).detectMarkers(img)
    assert ids is not None and int(ids[0, 0]) == 7
    c = corners[0].reshape(4, 2)
    tag = Tag(7, 160.0, (0.0, 0.0))
    wall = tag.corners_mm()
    # image pixel centres: the black square spans pixels 40..199 -> edges at 39.5 and 199.5
    image_from_wall = np.array([[1.0, 0, 119.5], [0, -1.0, 119.5], [0, 0, 1]])
    assert np.abs(apply_homography(image_from_wall, wall) - c).max() < 1.0


@pytest.fixture(scope="module")
def rendered():
    layout = default_layout()
    sim = SimRig(layout, seed=3)
    rng = np.random.default_rng(3)
    out = []
    for _ in range(2):
        pose = random_pose(rng, layout, sim.rig)
        out.append((cv2.cvtColor(sim.render(pose), cv2.COLOR_BGR2GRAY), sim.truth(pose)))
    return layout, sim, out


def corner_errors(layout, dets, truth):
    errs = []
    for i, c in zip(dets.ids, dets.corners, strict=True):
        errs.append(
            np.linalg.norm(
                c - apply_homography(truth.camera_from_wall, layout.by_id[int(i)].corners_mm()), axis=1
            )
        )
    return np.concatenate(errs)


def test_edge_refinement_beats_subpix_on_simulated_frames(rendered):
    layout, _, frames = rendered
    ours, plain = [], []
    for gray, truth in frames:
        ours.append(corner_errors(layout, TagDetector(refine="edges").detect(gray), truth))
        plain.append(corner_errors(layout, TagDetector(refine="subpix").detect(gray), truth))
    ours, plain = np.concatenate(ours), np.concatenate(plain)
    assert np.median(ours) < 0.12, np.median(ours)
    assert np.median(ours) < 0.3 * np.median(plain)


def test_refine_corners_shapes_and_empty():
    lin = np.zeros((50, 50), np.float32)
    assert refine_corners(lin, np.zeros((0, 4, 2))).shape == (0, 4, 2)
    with pytest.raises(GeometryError, match=r"\(N, 4, 2\)"):
        refine_corners(lin, np.zeros((3, 2)))
    # no edge anywhere: corners are kept, flagged as not re-measured
    c = np.array([[[10, 10], [30, 10], [30, 30], [10, 30.0]]])
    out, ok = refine_corners(lin, c, return_ok=True)
    assert np.allclose(out, c) and not ok.any()


def _refined_errors(look, sizes_angles, seed, **kw):
    """Worst-corner error (px) per rendered tag, refined from the truth moved by up to 1 px."""
    rng = np.random.default_rng(seed)
    lut = TagDetector().lut
    errs = []
    for size, angle in sizes_angles:
        f = tag_frame(rng, size, angle, look)
        start = f.corners + rng.uniform(-1.0, 1.0, f.corners.shape)
        out = refine_corners(cv2.LUT(f.gray, lut), start, **kw)
        errs.append(np.linalg.norm(out - f.corners, axis=2).max(axis=1))
    return np.concatenate(errs)


# tags 40-90 px on a side, face-on to 45 deg: their black border is >= 4 px wide across each edge
_CLIPPED_CASES = [(40, 0), (60, 0), (60, 30), (90, 45), (60, 45)]


@pytest.mark.parametrize(
    "look, median_px, worst_px",
    [
        (LOOKS["overexposed"], 0.3, 1.0),  # paper at 2.1x full scale
        (Look(exposure=4.0, name="4x"), 0.3, 1.2),  # 3.4x
        (LOOKS["hot spot"], 0.3, 1.2),  # up to 3.4x, varying along the edges
        (Look(exposure=2.5, blur_px=1.2, name="blurred"), 0.5, 1.5),  # the shift grows with the blur
    ],
)
def test_clipped_edges_are_measured_where_the_unclipped_step_is(look, median_px, worst_px):
    # The white half of each blurred edge is cut off at full scale, and the area method alone
    # puts the corners 1-2 px inward.
    new = _refined_errors(look, _CLIPPED_CASES, seed=3)
    old = _refined_errors(look, _CLIPPED_CASES, seed=3, clipped=False)
    assert np.median(old) > 0.8, np.median(old)  # what the clipped fit is for
    assert np.median(new) < median_px, np.median(new)
    assert np.max(new) < worst_px, np.max(new)


def test_clipped_fit_uses_the_print_contrast_it_is_given(monkeypatch):
    # Tags printed at 10:1 (a grey-ish ink) instead of the simulator's 17:1: told so, the fit
    # measures them as well as the 17:1 ones; told 17:1, it misplaces the step's height.
    import mpar_addon.sim.tag_scenes as scenes

    monkeypatch.setattr(scenes, "INK", scenes.PAPER / 10.0)
    monkeypatch.setattr(scenes, "_TAG_PATTERNS", {})
    look = LOOKS["overexposed"]
    right = _refined_errors(look, _CLIPPED_CASES, seed=3, print_contrast=10.0)
    wrong = _refined_errors(look, _CLIPPED_CASES, seed=3)
    assert np.median(right) < 0.3, np.median(right)
    assert np.median(wrong) > np.median(right) + 0.15, (np.median(wrong), np.median(right))


def test_clipped_fit_applies_to_the_quads_its_mask_names_only():
    # Projected markers' contrast is the projector's, not the print's: the session refines
    # them with the area method alone, printed tags with the clipped fit, in one call.
    rng = np.random.default_rng(5)
    f = tag_frame(rng, 60, 20, LOOKS["overexposed"])
    lin = cv2.LUT(f.gray, TagDetector().lut)
    start = f.corners + rng.uniform(-1.0, 1.0, f.corners.shape)
    mask = np.arange(len(start)) % 2 == 0
    both = refine_corners(lin, start, clipped=mask)
    np.testing.assert_array_equal(both[mask], refine_corners(lin, start[mask]))
    np.testing.assert_array_equal(both[~mask], refine_corners(lin, start[~mask], clipped=False))
    assert not np.allclose(both[mask], refine_corners(lin, start[mask], clipped=False))


def test_unclipped_frames_are_refined_as_without_the_clipped_fit():
    # No white at full scale: the clipped fit must not touch a corner.
    for look in ("nominal", "noise 8", "underexposed", "blur 1.5 px"):
        new = _refined_errors(LOOKS[look], [(30, 0), (60, 45)], seed=5)
        old = _refined_errors(LOOKS[look], [(30, 0), (60, 45)], seed=5, clipped=False)
        assert np.array_equal(new, old), look


def test_clipped_small_tags_keep_the_area_method():
    # A 20 px tag's border is 2.5 px wide: no clean black inside a clipped edge to fit the step
    # to, so its corners stay where the area method puts them.
    look = LOOKS["overexposed"]
    new = _refined_errors(look, [(20, 0), (25, 30)], seed=4)
    old = _refined_errors(look, [(20, 0), (25, 30)], seed=4, clipped=False)
    assert np.array_equal(new, old)


def test_camera_from_wall_is_robust_to_a_misidentified_tag(rendered):
    layout, _, frames = rendered
    gray, truth = frames[0]
    dets = TagDetector().detect(gray)
    good = estimate_camera_from_wall(layout, dets)
    # swap two tags' ids: both now sit at the wrong place on the wall
    ids = dets.ids.copy()
    ids[0], ids[1] = ids[1], ids[0]
    bad = estimate_camera_from_wall(layout, Detections(ids, dets.corners))
    assert set(bad.ids_rejected) == {int(ids[0]), int(ids[1])}
    pts = np.vstack([layout.by_id[int(i)].corners_mm() for i in dets.ids])  # the visible area
    assert (
        np.abs(apply_homography(bad.dst_from_src, pts) - apply_homography(good.dst_from_src, pts)).max() < 0.5
    )
    assert good.rms_px < 0.3


def test_camera_from_wall_errors():
    layout = default_layout()
    with pytest.raises(GeometryError, match="no layout tag"):
        estimate_camera_from_wall(layout, Detections.empty())
    with pytest.raises(GeometryError):
        fit_homography_robust([], [], [])


def test_detector_rejects_bad_frames():
    det = TagDetector()
    for bad in (np.zeros((10, 10, 3), np.uint8), np.zeros((10, 10), np.float32), np.zeros((0, 0), np.uint8)):
        with pytest.raises(GeometryError, match="grey image"):
            det.detect(bad)


def test_verify_codes_tells_a_tag_from_its_neighbour(rendered):
    from mpar_addon.registration import verify_codes

    layout, _, frames = rendered
    gray, _ = frames[0]
    det = TagDetector()
    dets = det.detect(gray)
    lin = det.linearize(gray)
    assert verify_codes(lin, dets.ids, dets.corners).mean() > 0.9
    wrong = (dets.ids + 1) % 60  # each quad labelled as another tag of the grid
    assert verify_codes(lin, wrong, dets.corners).mean() < 0.1
    assert verify_codes(lin, np.zeros(0, int), np.zeros((0, 4, 2))).shape == (0,)


@pytest.mark.parametrize(
    "tag",
    [
        {"id": 1, "size_mm": 1e308, "center_mm": [0, 0]},
        {"id": 1, "size_mm": 100, "center_mm": [1e308, 0]},
        {"id": 1, "size_mm": 100, "center_mm": [0, 0], "rotation_deg": 1e300},
    ],
)
def test_huge_layout_values_are_refused(tag):
    from mpar_addon.errors import ConfigError
    from mpar_addon.tags import TagLayout

    with pytest.raises(ConfigError):
        TagLayout.from_dict({"family": "tag36h11", "tags": [tag]})


def test_edge_fit_keeps_to_the_tag_edge_when_another_edge_lies_past_the_quiet_zone():
    # A dark square (the tag's 8 cells of 5 px) on a grey quiet zone one cell wide, and past
    # it a brighter strip (a marker cube's edge, a frame): the fit must find the square's edge,
    # not the brighter one, from a detector's corners up to 1 px off.  Rendered at 8x and
    # area-averaged, in linear light, blur 0.8 px.
    import cv2

    from mpar_addon.registration import refine_corners

    s, cell, x0, y0, n = 8, 5.0, 40.0, 36.0, 120
    big = np.full((n * s, n * s), 0.9, np.float32)
    qz = np.array([[x0 - cell, y0 - cell], [x0 + 9 * cell, y0 + 9 * cell]]) * s
    big[int(qz[0, 1]) : int(qz[1, 1]), int(qz[0, 0]) : int(qz[1, 0])] = 0.35  # grey margin
    sq = np.array([[x0, y0], [x0 + 8 * cell, y0 + 8 * cell]]) * s
    big[int(sq[0, 1]) : int(sq[1, 1]), int(sq[0, 0]) : int(sq[1, 0])] = 0.03  # the dark square
    img = cv2.GaussianBlur(cv2.resize(big, (n, n), interpolation=cv2.INTER_AREA), (0, 0), 0.8)
    side = 8 * cell
    # OpenCV pixel centres at integers: pixel i covers [i - 0.5, i + 0.5)
    truth = np.array([[x0, y0], [x0 + side, y0], [x0 + side, y0 + side], [x0, y0 + side]]) - 0.5
    rng = np.random.default_rng(1)
    start = truth + rng.uniform(-1.0, 1.0, (10, 4, 2))
    got = refine_corners(img, start)
    assert np.abs(got - truth).max() < 0.1
