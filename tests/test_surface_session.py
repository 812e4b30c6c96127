"""The multi-surface step: PnP on tags of several planes, drawing per surface, the loop."""

from __future__ import annotations

import math

import cv2
import numpy as np
import pytest

from mpar_addon.errors import ConfigError, GeometryError
from mpar_addon.overlay import Overlay, Polygon, Polyline
from mpar_addon.registration import Detections
from mpar_addon.rig import Intrinsics, RigModel, invert_rigid, look_at, rigid, rotation_xyz
from mpar_addon.sim.corner import CORNER_X_MM, SurfaceSimRig, corner_pose, corner_scene
from mpar_addon.surface_session import SurfaceRenderer, SurfaceSession, estimate_camera_pose
from mpar_addon.surfaces import (
    Surface,
    device_px_from_surface,
    grid_on_surface,
    landing_errors_mm,
    main_wall,
    tag_corners_room_mm,
)

RIG = RigModel.default()
ORANGE = (0, 128, 255)


def bisector_room3d_from_projector3d(distance_mm: float = 2000.0) -> np.ndarray:
    target = np.array([CORNER_X_MM - 100.0, 1100.0, 100.0])
    return look_at(target + distance_mm * np.array([-math.sqrt(0.5), 0.0, math.sqrt(0.5)]), target)


def project(corners: dict, camera3d_from_room3d: np.ndarray, k: np.ndarray, ids) -> Detections:
    out = []
    for i in ids:
        c = corners[i] @ camera3d_from_room3d[:3, :3].T + camera3d_from_room3d[:3, 3]
        out.append((c[:, :2] / c[:, 2:]) @ k[:2, :2].T + k[:2, 2])
    return Detections(np.array(ids), np.array(out))


def test_pnp_on_two_planes_recovers_the_pose_and_drops_a_bad_tag():
    layout, surfaces = corner_scene()
    corners = tag_corners_room_mm(layout, surfaces)
    truth = invert_rigid(bisector_room3d_from_projector3d() @ RIG.projector_from_camera3d)
    ids = [5, 6, 7, 10, 11, 25, 26, 30, 31]
    dets = project(corners, truth, RIG.camera.K, ids)
    rng = np.random.default_rng(0)
    dets.corners += rng.normal(0, 0.05, dets.corners.shape)
    dets.corners[2] += 15.0  # tag 7 misplaced by 15 px
    fit = estimate_camera_pose(corners, dets, RIG.camera)
    assert fit.ids_rejected == [7] and 7 not in fit.ids_used and fit.rms_px < 0.1
    assert np.abs(fit.camera3d_from_room3d[:3, 3] - truth[:3, 3]).max() < 1.0
    r = fit.camera3d_from_room3d[:3, :3] @ truth[:3, :3].T
    assert math.degrees(math.acos(min(1.0, (np.trace(r) - 1) / 2))) < 0.05
    # warm-started from a pose far off, it still ends at the truth
    far = rigid(rotation_xyz(10, -8, 3), [300, -200, 400]) @ truth
    again = estimate_camera_pose(corners, dets, RIG.camera, guess=far)
    assert np.abs(again.camera3d_from_room3d - fit.camera3d_from_room3d).max() < 1e-3
    with pytest.raises(GeometryError, match="no layout tag visible"):
        estimate_camera_pose(corners, Detections(np.array([577]), np.zeros((1, 4, 2))), RIG.camera)


def corner_content() -> dict[str, Overlay]:
    return {
        "wall": Overlay([Polyline([[CORNER_X_MM - 800, 1100], [CORNER_X_MM, 1100]], ORANGE, 30.0)]),
        "side": Overlay([Polyline([[0, 1100], [800, 1100]], ORANGE, 30.0)]),
    }


def test_content_crossing_the_corner_is_continuous():
    _, surfaces = corner_scene()
    pose = invert_rigid(bisector_room3d_from_projector3d())
    renderer = SurfaceRenderer(surfaces, RIG.projector.size)
    frame, ids = renderer.render(RIG.projector, pose, corner_content())
    # the corner point has one pixel whichever surface's homography maps it
    a = device_px_from_surface(RIG.projector, pose, surfaces[0]) @ [CORNER_X_MM, 1100, 1]
    b = device_px_from_surface(RIG.projector, pose, surfaces[1]) @ [0, 1100, 1]
    pa, pb = a[:2] / a[2], b[:2] / b[2]
    assert np.linalg.norm(pa - pb) < 1e-6
    # the line is drawn on both sides of the edge, right up to it: orange on every column
    # from 60 px left of the corner to 60 px right of it
    u0 = int(round(pa[0]))
    lit = (np.abs(frame.astype(int) - ORANGE).sum(axis=2) < 60).any(axis=0)
    assert lit[u0 - 60 : u0 + 61].all()
    assert set(np.unique(ids[:, u0 - 60 : u0 - 5])) >= {0} and set(np.unique(ids[:, u0 + 5 : u0 + 60])) >= {1}
    # each side's content is cut at the edge: the main wall's line continued past the corner
    # (on its plane, behind the side wall) is not drawn
    long = {"wall": Overlay([Polyline([[CORNER_X_MM - 800, 1100], [CORNER_X_MM + 800, 1100]], ORANGE, 30.0)])}
    frame2, _ = renderer.render(RIG.projector, pose, long)
    beyond = device_px_from_surface(RIG.projector, pose, surfaces[0]) @ [CORNER_X_MM + 400, 1100, 1]
    u, v = (beyond[:2] / beyond[2]).round().astype(int)
    if 0 <= u < 1920 and 0 <= v < 1080:
        assert frame2[v, u].max() == 0


def test_a_back_face_draws_nothing_and_a_nearer_surface_hides_the_wall():
    wall = main_wall("wall", [[0, 0], [4000, 0], [4000, 3000], [0, 3000]])
    panel = Surface.from_frame(
        "panel", [1500, 1000, 500], [1, 0, 0], [0, 0, 1], [[0, 0], [1000, 0], [1000, 1000], [0, 1000]]
    )
    back = Surface.from_frame(
        "back", [0, 0, 300], [-1, 0, 0], [0, 0, -1], [[-4000, 0], [0, 0], [0, 3000], [-4000, 3000]]
    )
    pose = invert_rigid(look_at([2000, 1500, 2500], [2000, 1500, 0]))
    everywhere = [[-9000, -9000], [9000, -9000], [9000, 9000], [-9000, 9000]]
    contents = {
        n: Overlay([Polygon(everywhere, c)])
        for n, c in (("wall", (255, 0, 0)), ("panel", (0, 255, 0)), ("back", (0, 0, 255)))
    }
    frame, ids = SurfaceRenderer([wall, panel, back], RIG.projector.size).render(
        RIG.projector, pose, contents
    )
    assert not (frame[..., 2] > 0).any()  # the back face's red is nowhere
    centre = device_px_from_surface(RIG.projector, pose, panel) @ [500, 500, 1]
    u, v = (centre[:2] / centre[2]).round().astype(int)
    assert tuple(frame[v, u]) == (0, 255, 0) and tuple(frame[5, 5]) == (255, 0, 0)
    assert np.array_equal(frame[..., 1] > 0, ids == 1)


def test_printed_tags_stay_dark_on_every_surface():
    layout, surfaces = corner_scene()
    corners = tag_corners_room_mm(layout, surfaces)
    pose = invert_rigid(bisector_room3d_from_projector3d())
    big = [[-100, -100], [5000, -100], [5000, 5000], [-100, 5000]]
    renderer = SurfaceRenderer(surfaces, RIG.projector.size, list(corners.values()))
    frame, _ = renderer.render(
        RIG.projector,
        pose,
        {"wall": Overlay([Polygon(big, (200, 200, 200))]), "side": Overlay([Polygon(big, (200, 200, 200))])},
    )
    dark_seen = 0
    for t in layout.tags:
        s = surfaces[1] if t.surface == "side" else surfaces[0]
        c = device_px_from_surface(RIG.projector, pose, s) @ [*t.center_mm, 1]
        u, v = (c[:2] / c[2]).round().astype(int)
        if 0 <= u < 1920 and 0 <= v < 1080:
            assert frame[v, u].max() == 0
            dark_seen += 1
    assert dark_seen >= 6


def test_the_session_places_content_on_both_walls_from_the_simulated_corner():
    layout, surfaces = corner_scene()
    sim = SurfaceSimRig(layout, surfaces, seed=3, supersample=2)
    session = SurfaceSession(layout, surfaces, corner_content(), sim.rig, sim.rig.camera)
    pose = corner_pose(np.random.default_rng(5))
    r = session.step(sim.render(pose, None), 0.0)
    assert r.diag.state == "fresh", r.diag.reason
    assert r.diag.surfaces_seen == ["side", "wall"] and r.diag.tags_used >= 8
    truth = invert_rigid(pose)
    for s in surfaces:
        e = landing_errors_mm(
            sim.rig.projector,
            r.diag.projector3d_from_room3d,
            sim.rig.projector,
            truth,
            surfaces,
            s,
            grid_on_surface(s, 100.0),
        )
        e = e[np.isfinite(e)]
        assert len(e) > 50 and np.sqrt(np.mean(e**2)) < 0.5, (s.name, np.sqrt(np.mean(e**2)))
    assert r.surface_map is not None and {0, 1} <= set(np.unique(r.surface_map))
    # no tag in view: the pose is held for hold_s, then blanked
    black = np.zeros((720, 1280, 3), np.uint8)
    assert session.step(black, 0.2).diag.state == "held"
    late = session.step(black, 1.0)
    assert (
        late.diag.state == "blank" and late.projector_frame.max() == 0 and "no layout tag" in late.diag.reason
    )


def test_bad_input_is_refused_with_one_line():
    layout, surfaces = corner_scene()
    with pytest.raises(ConfigError, match="content for surface 'ceiling', which is not in the surface list"):
        SurfaceSession(layout, surfaces, {"ceiling": Overlay()}, RIG, RIG.camera)
    with pytest.raises(ConfigError, match="tag 20 lies on surface 'side', which the scene does not list"):
        SurfaceSession(layout, surfaces[:1], {}, RIG, RIG.camera)
    with pytest.raises(ConfigError, match="needs the camera's intrinsics"):
        SurfaceSession(layout, surfaces, {}, RIG, None)
    session = SurfaceSession(layout, surfaces, {}, RIG, RIG.camera)
    other = RigModel(RIG.camera, Intrinsics(1000, 1000, 640, 360, 1280, 720), RIG.projector_from_camera3d)
    with pytest.raises(
        ConfigError, match="calibration is for a 1280x720 projector, the session draws 1920x1080"
    ):
        session.set_calibration(other)
    with pytest.raises(ConfigError, match="surface names must be unique"):
        SurfaceRenderer([surfaces[0], surfaces[0]], (1920, 1080))
    with pytest.raises(GeometryError, match="camera frame"):
        session.step(np.zeros((10, 10), np.float32), 0.0)


def test_swapping_the_calibration_moves_the_content():
    layout, surfaces = corner_scene()
    session = SurfaceSession(layout, surfaces, corner_content(), RIG, RIG.camera)
    sim = SurfaceSimRig(layout, surfaces, seed=1, supersample=2)
    pose = bisector_room3d_from_projector3d()
    frame = sim.render(pose, None)
    a = session.step(frame, 0.0).projector_frame.copy()
    shifted = RigModel(
        RIG.camera, RIG.projector, rigid(np.eye(3), [5.0, 0.0, 0.0]) @ RIG.projector_from_camera3d
    )
    session.set_calibration(shifted)
    b = session.step(frame, 0.01).projector_frame
    assert cv2.absdiff(a, b).max() > 0


def test_the_worker_loop_runs_the_session_on_the_corner_source():
    from types import SimpleNamespace

    from mpar_addon.io.sinks import NullSink
    from mpar_addon.sim.corner import CornerSimSource
    from mpar_addon.worker.loop import run_loop

    layout, surfaces = corner_scene()
    source = CornerSimSource(frames=5, seed=2, sim_options={"supersample": 2})
    session = SurfaceSession(layout, surfaces, corner_content(), source.sim.rig, source.sim.rig.camera)
    # the loop's ground-truth check on the main wall (its tags alone: the others are not on it)
    scene = SimpleNamespace(layout=layout.on_surface(""), projector_size=(1920, 1080))
    res = run_loop(
        source,
        NullSink(),
        session,
        virtual_clock=True,
        scene=scene,
        status_interval_s=0,
        handle_signals=False,
    )
    assert res.states["fresh"] == 5, res.states
    errors = np.concatenate(res.errors_mm)
    assert len(errors) > 50 and np.sqrt(np.mean(errors**2)) < 0.5


def test_the_sample_corner_scene_builds_a_session_that_registers():
    from pathlib import Path

    from mpar_addon.scene import load_scene
    from mpar_addon.sim.corner import CornerSimSource

    scene = load_scene(Path(__file__).resolve().parents[1] / "samples" / "corner_scene.json")
    session = SurfaceSession.from_scene(scene)
    assert [s.name for s in session.surfaces] == ["wall", "side"]
    assert len(session.contents["wall"].primitives) == len(
        scene.overlay.primitives
    )  # the scene overlay: the main wall's
    source = CornerSimSource(frames=1, seed=4, sim_options={"supersample": 2})
    r = session.step(source.read().image, 0.0)
    assert r.diag.state == "fresh" and r.diag.surfaces_seen == ["side", "wall"]
    assert r.diag.as_dict()["markers_used"] == 0
    scene.rig = None
    with pytest.raises(ConfigError, match="needs the projector's calibration"):
        SurfaceSession.from_scene(scene)


def test_the_single_wall_fit_leaves_tags_of_other_surfaces_out():
    from mpar_addon.registration import estimate_camera_from_wall

    layout, surfaces = corner_scene()
    corners = tag_corners_room_mm(layout, surfaces)
    truth = invert_rigid(bisector_room3d_from_projector3d() @ RIG.projector_from_camera3d)
    dets = project(corners, truth, RIG.camera.K, [5, 6, 10, 11, 25, 26, 30, 31])
    fit = estimate_camera_from_wall(layout, dets, RIG.camera)
    assert sorted(fit.ids_used) == [5, 6, 10, 11] and fit.rms_px < 1e-3
