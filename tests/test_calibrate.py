"""Tests of mpar_addon.calibrate: camera calibration from tag-board views, saved with the rig."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from mpar_addon.calibrate import (
    board_correspondences,
    calibrate_camera,
    calibrate_images,
    load_camera_calibration,
    main,
    render_board,
    save_to_rig,
)
from mpar_addon.errors import ConfigError
from mpar_addon.registration import TagDetector
from mpar_addon.rig import Intrinsics, RigModel, invert_rigid, look_at, plane_homography
from mpar_addon.tags import TagLayout

BOARD = TagLayout.grid(7, 5, 50.0, 36.0)
K_TRUE = Intrinsics(910.0, 905.0, 652.0, 355.0, 1280, 720)


def _view(board_img, board_from_px, eye, target, roll, rng):
    up = (np.sin(roll), np.cos(roll), 0.0)
    camera_from_board = plane_homography(K_TRUE, invert_rigid(look_at(eye, target, up=up)))
    lin = (board_img.astype(np.float32) / 255.0) ** 2.2
    f = cv2.warpPerspective(
        lin, camera_from_board @ board_from_px, K_TRUE.size, flags=cv2.INTER_LINEAR, borderValue=0.3
    )
    f = cv2.GaussianBlur(f, (0, 0), 0.7)
    return np.clip(f ** (1 / 2.2) * 255 + rng.normal(0, 2.0, f.shape), 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def views():
    img, board_from_px = render_board(BOARD, 4.0)
    rng = np.random.default_rng(0)
    c = BOARD.all_corners_mm().mean(axis=0)
    out = []
    for _ in range(8):
        eye = [c[0] + rng.uniform(-250, 250), c[1] + rng.uniform(-200, 200), rng.uniform(450, 650)]
        target = [c[0] + rng.uniform(-50, 50), c[1] + rng.uniform(-50, 50), 0.0]
        out.append(_view(img, board_from_px, eye, target, rng.uniform(-0.3, 0.3), rng))
    return out


def _corr(views_):
    det = TagDetector(refine="edges")
    out = []
    for i, v in enumerate(views_):
        d = det.detect(v)
        out.append(board_correspondences(BOARD, d.ids, d.corners, f"v{i}"))
    return out


def test_render_board():
    img, board_from_px = render_board(BOARD, 4.0)
    assert img.dtype == np.uint8 and img.ndim == 2
    d = TagDetector(refine="edges", gamma=1.0).detect(img)
    assert sorted(d.ids.tolist()) == BOARD.ids()
    corr = board_correspondences(BOARD, d.ids, d.corners)
    # the detected corners sit where board_from_px says the tag corners are
    px_from_board = np.linalg.inv(board_from_px)
    expect = corr.object_mm[:, :2] @ px_from_board[:2, :2].T + px_from_board[:2, 2]
    assert np.abs(corr.image_px - expect).max() < 0.3
    with pytest.raises(ConfigError):
        render_board(TagLayout([]))


def test_calibration_recovers_known_intrinsics(views):
    res = calibrate_camera(_corr(views), K_TRUE.size)
    k = res.intrinsics
    assert k.fx == pytest.approx(K_TRUE.fx, rel=0.01) and k.fy == pytest.approx(K_TRUE.fy, rel=0.01)
    assert k.cx == pytest.approx(K_TRUE.cx, abs=4.0) and k.cy == pytest.approx(K_TRUE.cy, abs=4.0)
    assert res.rms_px < 1.0 and len(res.views_used) == 8
    assert np.all(np.abs(res.distortion[:2]) < 0.05) and res.distortion[4] == 0.0
    rep = res.report()
    assert rep["views"] == 8 and set(rep["std"]) == {"fx", "fy", "cx", "cy"}


def test_too_few_or_too_alike_views(views):
    corr = _corr(views)
    with pytest.raises(ConfigError, match="at least 3 views"):
        calibrate_camera(corr[:2], K_TRUE.size)
    few = [board_correspondences(BOARD, np.array([0]), np.zeros((1, 4, 2)), "one-tag")] + corr[:2]
    with pytest.raises(ConfigError):
        calibrate_camera(few, K_TRUE.size)
    # three nearly identical frontal views: the focal length is not observable
    img, board_from_px = render_board(BOARD, 4.0)
    c = BOARD.all_corners_mm().mean(axis=0)
    rng = np.random.default_rng(1)
    frontal = [
        _view(img, board_from_px, [c[0] + 1 * i, c[1], 600.0], [c[0] + 1 * i, c[1], 0.0], 0.0, rng)
        for i in range(3)
    ]
    with pytest.raises(ConfigError, match="too alike"):
        calibrate_camera(_corr(frontal), K_TRUE.size)
    with pytest.raises(ConfigError):
        calibrate_camera(corr, K_TRUE.size, model="fisheye")


def test_save_to_rig_and_load(views, tmp_path):
    res = calibrate_camera(_corr(views), K_TRUE.size)
    rig = tmp_path / "rig.json"
    d = RigModel.default().to_dict()
    d["note"] = "keep me"
    rig.write_text(json.dumps(d))
    save_to_rig(res, rig)
    data = json.loads(rig.read_text())
    assert data["note"] == "keep me" and data["projector"] == d["projector"]
    assert data["camera"]["fx"] == pytest.approx(res.intrinsics.fx) and len(data["camera_distortion"]) == 5
    k, dist = load_camera_calibration(rig)
    assert k == res.intrinsics and np.allclose(dist, res.distortion)
    RigModel.from_dict(data)  # still a rig
    fresh = save_to_rig(res, tmp_path / "new" / "rig.json")
    assert RigModel.from_dict(json.loads(fresh.read_text())).camera == res.intrinsics
    (tmp_path / "bad.json").write_text("{ nope")
    with pytest.raises(ConfigError):
        save_to_rig(res, tmp_path / "bad.json")
    with pytest.raises(ConfigError):
        load_camera_calibration(tmp_path / "missing.json")


def test_cli(views, tmp_path, capsys):
    for i, v in enumerate(views):
        cv2.imwrite(str(tmp_path / f"shot{i}.png"), v)
    (tmp_path / "notes.png").write_text("not an image")
    rig = tmp_path / "rig.json"
    code = main(
        [str(tmp_path / "*.png"), "--grid", "7x5", "--pitch-mm", "50", "--size-mm", "36", "--rig", str(rig)]
    )
    out = capsys.readouterr().out
    assert code == 0 and "fx" in out and "saved into" in out and "left out notes.png" in out
    k, _ = load_camera_calibration(rig)
    assert k.fx == pytest.approx(K_TRUE.fx, rel=0.01)
    assert main([str(tmp_path / "shot0.png"), "--grid", "7x5", "--pitch-mm", "50", "--size-mm", "36"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("calibrate: ") and err.count("\n") == 1
    assert main(["--grid", "bad"]) == 2
    board_png = tmp_path / "board.png"
    assert main(["--grid", "3x2", "--pitch-mm", "50", "--size-mm", "36", "--make-board", str(board_png)]) == 0
    assert cv2.imread(str(board_png)) is not None


def test_calibrate_images_mixed_sizes(views, tmp_path):
    cv2.imwrite(str(tmp_path / "a.png"), views[0])
    cv2.imwrite(str(tmp_path / "b.png"), views[1][:600])
    with pytest.raises(ConfigError, match="one camera mode"):
        calibrate_images([tmp_path / "a.png", tmp_path / "b.png"], BOARD)


def test_a_tag_found_twice_in_one_view_is_left_out_of_it():
    img, _ = render_board(BOARD, 4.0)
    d = TagDetector(refine="edges", gamma=1.0).detect(img)
    ids = np.concatenate([d.ids, d.ids[:1]])
    corners = np.concatenate([d.corners, d.corners[:1] + 200.0])
    corr = board_correspondences(BOARD, ids, corners)
    assert int(d.ids[0]) not in corr.tag_ids and len(corr.tag_ids) == len(d.ids) - 1
    assert len(corr.image_px) == 4 * (len(d.ids) - 1)
